"""A corpus of bad input, each kind run through the stage that reads it: a clear reason, counted,
skipped, and the rest of the run intact."""

import base64
import io
import json

import cv2
import numpy as np
import pytest
from PIL import Image

from conftest import SAMPLE, run_cli

from occgen import imageio, store
from occgen.faces.recordio import IRHeader, RecordIOFaces, write_recordio

W, H = 240, 200


def _photo(seed, shape=(H, W, 3)):
    return cv2.GaussianBlur(np.random.default_rng(seed).integers(0, 255, shape, dtype=np.uint8), (7, 7), 2)


def _jpeg(img):
    return cv2.imencode(".jpg", img)[1].tobytes()


def _huge_header_jpeg():
    data = bytearray(_jpeg(_photo(9)))
    sof = data.index(b"\xff\xc0")
    data[sof + 5:sof + 9] = (30000).to_bytes(2, "big") * 2  # height, width
    return bytes(data)


def _cmyk_jpeg():
    buf = io.BytesIO()
    Image.fromarray(_photo(5)).convert("CMYK").save(buf, "JPEG")
    return buf.getvalue()


SQUARE = [[20, 20, 120, 20, 120, 120, 20, 120]]
# file name -> (bytes or None for no file, segmentation, expected reason key fragment or None to keep)
PHOTOS = {
    "good.jpg": (lambda: _jpeg(_photo(1)), SQUARE, None),
    "truncated.jpg": (lambda: _jpeg(_photo(2))[:3000], SQUARE, "bad_image: truncated JPEG"),
    "webp.jpg": (lambda: cv2.imencode(".webp", _photo(3))[1].tobytes(), SQUARE, "bad_image: WEBP bytes under a .jpg name"),
    "png.jpg": (lambda: cv2.imencode(".png", _photo(4))[1].tobytes(), SQUARE, "bad_image: PNG bytes under a .jpg name"),
    "gray.jpg": (lambda: _jpeg(cv2.cvtColor(_photo(6), cv2.COLOR_RGB2GRAY)), SQUARE, None),
    "cmyk.jpg": (_cmyk_jpeg, SQUARE, None),
    "deep.png": (lambda: cv2.imencode(".png", _photo(7).astype(np.uint16) * 257)[1].tobytes(), SQUARE, None),
    "one_pixel.jpg": (lambda: _jpeg(_photo(8, (1, 1, 3))), SQUARE, "bad_image: photo is 1x1, annotation says 240x200"),
    "huge.jpg": (_huge_header_jpeg, SQUARE, "refused before decoding"),
    "empty_polygon.jpg": (lambda: _jpeg(_photo(10)), [[]], "bad_mask: empty polygon"),
    "bowtie.jpg": (lambda: _jpeg(_photo(11)), [[20, 20, 120, 120, 120, 20, 20, 120]], "bad_mask: self-intersecting polygon"),
    "rle_size.jpg": (lambda: _jpeg(_photo(12)), {"size": [H + 7, W], "counts": [(H + 7) * W]}, "bad_mask: RLE size"),
    "missing.jpg": (None, SQUARE, "bad_image: photo file is missing"),
    "../escape.jpg": (None, SQUARE, "bad_image"),
}


def test_bad_photos_and_masks_through_extract(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    coco = {"images": [], "annotations": [], "categories": [{"id": 1, "name": "thing"}]}
    for k, (name, (make, seg, _)) in enumerate(PHOTOS.items(), start=1):
        if make is not None:
            (images / name).write_bytes(make())
        coco["images"].append({"id": k, "file_name": name, "width": W, "height": H})
        coco["annotations"].append({"id": k, "image_id": k, "category_id": 1, "segmentation": seg,
                                    "bbox": [20, 20, 100, 100], "area": 1e4, "iscrowd": 0})
    (tmp_path / "escape.jpg").write_bytes(_jpeg(_photo(13)))
    ann = tmp_path / "instances.json"
    ann.write_text(json.dumps(coco))
    out = tmp_path / "objects"
    proc = run_cli("extract", "--annotations", ann, "--images", images, "--out", out)
    c = store.read_manifest(out)["counters"]
    reasons = " | ".join(c["reasons"])
    for name, (_, _, reason) in PHOTOS.items():
        if reason:
            assert reason in reasons, (name, reasons)
    assert c["bad_image"] + c["bad_mask"] == sum(1 for v in PHOTOS.values() if v[2])
    kept = sorted(store.read_table(out, ["object_id"]).column("object_id").to_pylist())
    keep_ids = [k for k, v in enumerate(PHOTOS.values(), start=1) if v[2] is None]
    assert kept == sorted(f"train-{k}" for k in keep_ids)  # the good photos, converted ones included
    assert c["converted"] == {"grayscale": 1, "CMYK": 1, "16-bit": 1}
    assert "kept 4" in proc.stdout
    for row in store.read_table(out, ["image"]).column("image").to_pylist():
        assert imageio.decode_any(row["bytes"]).shape[2] == 4


def _sample_face_jpegs(n):
    paths = sorted((SAMPLE / "faces").glob("*/*.jpg"))[:n]
    return [p.read_bytes() for p in paths]


def test_bad_recordio_and_tsv_faces_through_compose(tmp_path, sample_objects):
    faces = _sample_face_jpegs(8)
    rec_dir = tmp_path / "rec"
    rec_dir.mkdir()
    items = [(IRHeader(0, float(i % 3), i, 0), faces[i]) for i in range(8)]
    write_recordio(rec_dir / "train.rec", items)
    src = RecordIOFaces(rec_dir)
    raw = bytearray((rec_dir / "train.rec").read_bytes())
    raw[src.offsets[2]:src.offsets[2] + 4] = b"\0\0\0\0"  # record of face 2: bad magic word
    (rec_dir / "train.rec").write_bytes(bytes(raw[: src.offsets[7] + 30]))  # face 7: truncated record
    with open(rec_dir / "train.idx", "a") as f:
        f.write("8\t99999999\n")  # an index entry past the end of the file
    out = tmp_path / "scenes"
    run_cli("compose", "--faces", rec_dir, "--objects", sample_objects, "--out", out, "--num", 60)
    c = store.read_manifest(out)["counters"]
    reasons = " | ".join(c["face_rejection_reasons"])
    assert "bad magic" in reasons and "truncated" in reasons and "past the end" in reasons, reasons
    assert c["samples"] == 60 and c["face_rejections"] >= 3
    used = set(store.read_table(out, ["face_index"]).column("face_index").to_pylist())
    assert used and not used & {2, 7, 8}  # only readable faces made it into scenes

    lines = []
    for i, face in enumerate(faces[:4]):
        rect = base64.b64encode(np.array([0, 0, 112, 112], np.float32).tobytes()).decode()
        lines.append(f"m.0p{i % 2}\t{i}\thttp://x/{i}.jpg\thttp://x/{i}\tFaceId-{i}\t{rect}\t{base64.b64encode(face).decode()}")
    lines.insert(2, "m.0bad\t9\tu\tp\tFaceId-9\tAAAA\tnot*base64!")
    tsv = tmp_path / "FaceImageCroppedWithAlignment.tsv"
    tsv.write_text("\n".join(lines) + "\n")
    run_cli("compose", "--faces", tsv, "--objects", sample_objects, "--out", tmp_path / "tsv_scenes", "--num", 30)
    c = store.read_manifest(tmp_path / "tsv_scenes")["counters"]
    assert c["samples"] == 30 and any("base64" in r for r in c["face_rejection_reasons"])


def test_malformed_pairs_line_through_eval(tmp_path, sample_objects):
    pytest.importorskip("torch")
    from occgen.evaluation.protocols import write_lfw_pairs

    pairs = tmp_path / "pairs.txt"
    write_lfw_pairs(str(pairs), str(SAMPLE / "faces"), ["George_W_Bush", "Tony_Blair"])
    lines = pairs.read_text().splitlines()[:41]  # 40 pairs, 4 per fold
    lines.insert(3, "George_W_Bush\tone\t2")
    pairs.write_text("\n".join(lines) + "\n")
    out = tmp_path / "report"
    proc = run_cli("eval", "--protocol", "lfw", "--pairs", pairs, "--images", SAMPLE / "faces", "--objects",
                   sample_objects, "--object-split", "train", "--out", out, "--levels", "0")
    assert "skipped: line 4" in proc.stdout
    report = json.loads((out / "report.json").read_text())
    assert report["pairs"] == 40 and report["lines_skipped"] == 2  # the line, and the header's count
    assert "line 4" in report["skipped"][0]
