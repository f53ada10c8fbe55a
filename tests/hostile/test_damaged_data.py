"""Bad and damaged input, each kind run through the stage that reads it: a clear reason in one line,
counted and skipped where the run can go on, and the rest of the run intact."""

import base64
import io
import json
import shutil

import cv2
import numpy as np
import pytest
from PIL import Image

from occgen import formats, storage
from occgen.core import imageio
from occgen.inputs.faces.recordio import IRHeader, RecordIOFaces, write_recordio

from conftest import SAMPLE, run_cli
from support.hostile import IMAGES, TRAIN, objects_copy, one_line

# --------------------------------------------------------------------- damaged data gives one line

def _truncated(small_pairs, tmp_path):
    pairs = tmp_path / "pairs"
    shutil.copytree(small_pairs, pairs)
    shard = pairs / "part-00000.parquet"
    shard.write_bytes(shard.read_bytes()[:1000])
    return pairs, shard


def test_preview_of_a_truncated_shard_names_it(small_pairs, tmp_path):
    pairs, shard = _truncated(small_pairs, tmp_path)
    line = one_line(run_cli("preview", pairs, "--out", tmp_path / "sheet", check=False))
    assert shard.name in line


def test_shard_dataset_on_a_truncated_shard_names_it(small_pairs, tmp_path):
    pytest.importorskip("torch")
    from occgen.formats.dataset import ShardDataset

    pairs, shard = _truncated(small_pairs, tmp_path)
    with pytest.raises(storage.NotReadable, match=f"{shard.name}: .*truncated or replaced"):
        ShardDataset(str(pairs))


def test_shard_dataset_on_a_folder_of_another_table_gives_one_line(sample_objects, tmp_path):
    pytest.importorskip("torch")
    from occgen.formats.dataset import ShardDataset

    out, _ = objects_copy(sample_objects, tmp_path)
    manifest = json.loads((out / formats.MANIFEST).read_text())
    manifest["table"] = "spreadsheet"
    (out / formats.MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(storage.NotReadable, match="table 'spreadsheet' is not one occgen writes"):
        ShardDataset(str(out))


def test_shard_dataset_on_shards_of_another_table_names_the_shard(sample_objects, tmp_path):
    pytest.importorskip("torch")
    from occgen.formats.dataset import ShardDataset

    out, _ = objects_copy(sample_objects, tmp_path)
    manifest = json.loads((out / formats.MANIFEST).read_text())
    manifest["table"] = "scenes"  # the manifest of one table over the shards of another
    (out / formats.MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(storage.NotReadable, match="part-00000.parquet: not a scenes shard"):
        ShardDataset(str(out))
    line = one_line(run_cli("preview", out, "--out", tmp_path / "sheet", check=False))
    assert str(out) in line


def test_collate_of_rows_that_do_not_belong_together_gives_one_line():
    pytest.importorskip("torch")
    from occgen.core.errors import InputError
    from occgen.formats.dataset import collate

    with pytest.raises(InputError, match="non-empty list of rows"):
        collate([])
    with pytest.raises(InputError, match="row 1 has other columns than row 0"):
        collate([{"a": 1}, {"b": 2}])


def test_inspect_of_a_manifest_pointing_outside_its_folder_reads_nothing_there(sample_objects, tmp_path):
    out, _ = objects_copy(sample_objects, tmp_path)
    manifest = json.loads((out / formats.MANIFEST).read_text())
    manifest["shards"][0]["file"] = "../../../../../../etc/hostname"
    (out / formats.MANIFEST).write_text(json.dumps(manifest))
    proc = run_cli("inspect", out, "--verify", check=False)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert "not a shard of the folder; it was not read" in proc.stdout


@pytest.mark.parametrize("out", [None, 3, ""])
def test_the_python_api_refuses_an_output_that_is_not_a_path(out):
    import occgen
    from occgen.core.errors import InputError
    from occgen.stages.extract import ExtractConfig

    cfg = ExtractConfig(annotations=str(TRAIN), images=str(IMAGES))
    with pytest.raises(InputError, match="the output must be a folder path"):
        occgen.run(cfg, out)


# ----------------------------------------------------------------------- outputs apart from inputs

def test_verify_lists_every_problem_of_a_damaged_folder_and_never_crashes(sample_objects, small_pairs, tmp_path):
    out = tmp_path / "damaged"
    shutil.copytree(sample_objects, out)
    shards = sorted(out.glob("part-*.parquet"))
    assert len(shards) >= 1
    truncated = shards[0].read_bytes()
    shards[0].write_bytes(truncated[: len(truncated) // 2])
    foreign = formats.shard_paths(small_pairs)[0]
    manifest = json.loads((out / formats.MANIFEST).read_text())
    # a foreign shard under a listed name, its size and sha256 made to match the manifest
    manifest["shards"].append({"index": 99, "file": "part-00099.parquet", "rows": 3,
                               "bytes": foreign.stat().st_size, "sha256": storage.file_sha256(foreign)})
    shutil.copy(foreign, out / "part-00099.parquet")
    manifest["shards"].append({"index": 98, "file": "part-00098.parquet", "rows": 1, "bytes": 1, "sha256": "0"})
    manifest["shards"].append({"file": "part-00097.parquet"})
    (out / formats.MANIFEST).write_text(json.dumps(manifest))
    proc = run_cli("inspect", out, "--verify", check=False)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    text = proc.stdout
    assert f"{shards[0].name}: {len(truncated) // 2} bytes, manifest says {len(truncated)}" in text
    assert "part-00099.parquet: schema mismatch" in text
    assert "part-00098.parquet: missing" in text
    assert "shard entry" in text and "is malformed" in text

    empty = tmp_path / "no-shards"
    empty.mkdir()
    (empty / formats.MANIFEST).write_text(json.dumps({"table": "objects", "shards": [], "num_shards": 3,
                                                    "complete": False}))
    proc = run_cli("inspect", empty, "--verify", check=False)
    assert proc.returncode == 1 and "run incomplete: 3 of 3 shards not written" in proc.stdout
    (empty / formats.MANIFEST).write_text("{not json")
    proc = run_cli("inspect", empty, "--verify", check=False)
    assert proc.returncode == 1 and "is not valid JSON" in proc.stderr and "Traceback" not in proc.stderr


def test_text_inputs_in_a_wrong_encoding_name_the_file(sample_objects, tmp_path):
    names = tmp_path / "people.txt"
    names.write_bytes("Jos\xe9_Mar\xeda\n".encode("latin-1"))
    proc = run_cli("compose", "--faces", SAMPLE / "faces", "--objects", sample_objects, "--out", tmp_path / "s",
                   "--num", 5, "--exclude-identities", names, check=False)
    assert proc.returncode == 2 and str(names) in proc.stderr and "is not UTF-8 text" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "s").exists()


def test_faces_with_alpha_are_flattened_onto_black(tmp_path):
    from occgen.core import imageio

    rgba = np.zeros((112, 112, 4), np.uint8)
    rgba[:, :, :3] = (10, 200, 30)  # a colour under the transparent half that must not show
    rgba[:, :56, 3] = 255
    rgba[:, :56, :3] = (120, 80, 40)
    ok, png = cv2.imencode(".png", cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
    rgb = imageio.decode_rgb(png.tobytes())
    assert rgb.shape == (112, 112, 3)
    assert (rgb[:, :56] == (120, 80, 40)).all() and (rgb[:, 56:] == imageio.ALPHA_BACKGROUND).all()


# --------------------------------------------------------------------------- a corpus of bad input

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
    c = formats.read_manifest(out)["counters"]
    reasons = " | ".join(c["reasons"])
    for name, (_, _, reason) in PHOTOS.items():
        if reason:
            assert reason in reasons, (name, reasons)
    assert c["bad_image"] + c["bad_mask"] == sum(1 for v in PHOTOS.values() if v[2])
    kept = sorted(formats.read_table(out, ["object_id"]).column("object_id").to_pylist())
    keep_ids = [k for k, v in enumerate(PHOTOS.values(), start=1) if v[2] is None]
    assert kept == sorted(f"train-{k}" for k in keep_ids)  # the good photos, converted ones included
    assert c["converted"] == {"grayscale": 1, "CMYK": 1, "16-bit": 1}
    assert "kept 4" in proc.stdout
    for row in formats.read_table(out, ["image"]).column("image").to_pylist():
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
    c = formats.read_manifest(out)["counters"]
    reasons = " | ".join(c["face_rejection_reasons"])
    assert "bad magic" in reasons and "truncated" in reasons and "past the end" in reasons, reasons
    assert c["samples"] == 60 and c["face_rejections"] >= 3
    used = set(formats.read_table(out, ["face_index"]).column("face_index").to_pylist())
    assert used and not used & {2, 7, 8}  # only readable faces made it into scenes

    lines = []
    for i, face in enumerate(faces[:4]):
        rect = base64.b64encode(np.array([0, 0, 112, 112], np.float32).tobytes()).decode()
        lines.append(f"m.0p{i % 2}\t{i}\thttp://x/{i}.jpg\thttp://x/{i}\tFaceId-{i}\t{rect}\t{base64.b64encode(face).decode()}")
    lines.insert(2, "m.0bad\t9\tu\tp\tFaceId-9\tAAAA\tnot*base64!")
    tsv = tmp_path / "FaceImageCroppedWithAlignment.tsv"
    tsv.write_text("\n".join(lines) + "\n")
    run_cli("compose", "--faces", tsv, "--objects", sample_objects, "--out", tmp_path / "tsv_scenes", "--num", 30)
    c = formats.read_manifest(tmp_path / "tsv_scenes")["counters"]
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


# ------------------------------------------------------------------------------- every COCO record

def _coco_with(tmp_path, images=None, annotations=None, categories=None):
    """A one-photo COCO file (a good square instance, id 1) with records added or replaced."""
    (tmp_path / "images").mkdir(exist_ok=True)
    (tmp_path / "images" / "a.jpg").write_bytes(_jpeg(_photo(1)))
    coco = {"images": [{"id": 1, "file_name": "a.jpg", "width": W, "height": H}],
            "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "segmentation": SQUARE,
                             "bbox": [20, 20, 100, 100], "area": 1e4, "iscrowd": 0}],
            "categories": [{"id": 1, "name": "thing"}]}
    coco["images"] += images or []
    coco["annotations"] += annotations or []
    coco["categories"] = categories if categories is not None else coco["categories"]
    path = tmp_path / "instances.json"
    path.write_text(json.dumps(coco))  # NaN is written as JSON's common NaN extension
    return path


def _ann(i, **fields):
    return {"id": i, "image_id": 1, "category_id": 1, "segmentation": SQUARE, "bbox": [20, 20, 100, 100],
            "iscrowd": 0, **fields}


BIG_POLYGON = [list(np.stack([60 + 50 * np.cos(t), 60 + 50 * np.sin(t)], 1).ravel())
               for t in [np.linspace(0, 2 * np.pi, 25_000, endpoint=False)]]

# (annotation, counter, reason fragment): each counted and skipped, the good instance kept
RECORD_CASES = [
    ({k: v for k, v in _ann(2).items() if k != "image_id"}, "malformed_record", "'image_id' is missing or not"),
    (_ann(3, category_id="1"), "malformed_record", "'category_id' is missing or not an integer"),
    ({k: v for k, v in _ann(4).items() if k != "segmentation"}, "malformed_record", "'segmentation' is missing"),
    (_ann(5, bbox=[1, 2, 3]), "malformed_record", "'bbox' is not four numbers"),
    (_ann(6, category_id=7), "unknown_category", "category_id not among the file's categories"),
    (_ann(7, image_id=42), "unknown_image", "image_id not among the file's images"),
    (_ann(8, bbox=[20, 20, float("nan"), 100]), "bad_box", "non-finite box"),
    (_ann(9, bbox=[-5, 20, 100, 100]), "bad_box", "negative box"),
    (_ann(10, segmentation={"size": ["200", "240"], "counts": [1]}), "bad_mask", "RLE without an integer 'size'"),
    (_ann(11, segmentation=BIG_POLYGON), "bad_mask", "polygon of 25000 vertices, over the 20000 vertex limit"),
]


def test_every_annotation_record_is_checked_counted_and_skipped(tmp_path):
    ann = _coco_with(tmp_path, annotations=[case[0] for case in RECORD_CASES])
    out = tmp_path / "objects"
    run_cli("extract", "--annotations", ann, "--images", tmp_path / "images", "--out", out)
    c = formats.read_manifest(out)["counters"]
    for record, counter, reason in RECORD_CASES:
        assert any(key.startswith(f"{counter}: ") and reason in key for key in c["reasons"]), (record["id"], c["reasons"])
    assert c["kept"] == 1 and c["instances"] == 1 + len(RECORD_CASES)
    assert formats.read_table(out, ["object_id"]).column("object_id").to_pylist() == ["train-1"]


# (records to add, the line's fragment): the file is refused, naming the record and the field
FILE_CASES = [
    (dict(images=[{"id": 1, "file_name": "b.jpg", "width": W, "height": H}]),
     "images[1] (id 1): 'id' repeats an earlier image's id"),
    (dict(annotations=[_ann(1)]), "annotations[1] (id 1): 'id' repeats an earlier annotation's id"),
    (dict(images=[{"id": 2, "file_name": "b.jpg", "height": H}]), "images[1] (id 2): 'width' is missing"),
    (dict(images=[{"id": 3, "file_name": "b.jpg", "width": "240", "height": H}]),
     "images[1] (id 3): 'width' is missing or not an integer from 1 to 65535"),
    (dict(images=[{"id": 4, "file_name": "", "width": W, "height": H}]), "images[1] (id 4): 'file_name'"),
    (dict(annotations=[{k: v for k, v in _ann(0).items() if k != "id"}]), "annotations[1] (id None): 'id'"),
    (dict(categories=[{"id": 1}]), "categories[0] (id 1): 'name' is missing"),
    (dict(categories=[{"id": 1, "name": "a"}, {"id": 1, "name": "b"}]), "categories[1] (id 1): 'id' repeats"),
]


@pytest.mark.parametrize("records,line", FILE_CASES, ids=[c[1][:28] for c in FILE_CASES])
def test_a_file_level_problem_stops_the_run_naming_the_record(records, line, tmp_path):
    ann = _coco_with(tmp_path, **records)
    proc = run_cli("extract", "--annotations", ann, "--images", tmp_path / "images", "--out", tmp_path / "o",
                   check=False)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert line in proc.stderr.strip().splitlines()[-1]
    assert not list((tmp_path / "o").glob("*.parquet")) if (tmp_path / "o").exists() else True


def test_self_intersection_test_memory_does_not_grow_with_the_polygon():
    import tracemalloc

    from occgen.inputs.coco import self_intersects

    t = np.linspace(0, 2 * np.pi, 12_000, endpoint=False)
    ring = np.stack([100 + 90 * np.cos(t), 100 + 90 * np.sin(t)], 1)
    tracemalloc.start()
    assert not self_intersects(ring)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 64 * 2**20  # an n x n matrix would take 12,000^2 bytes and more
    bowtie = ring.copy()
    bowtie[[10, 5000]] = bowtie[[5000, 10]]
    assert self_intersects(bowtie)


# ------------------------------------------------------------------- folders and lists, each stage

def test_bad_folders_and_lists_through_each_stage(tmp_path, sample_objects, small_pairs):
    scenes = small_pairs.parent / "scenes"
    incomplete = tmp_path / "incomplete"
    import shutil
    shutil.copytree(scenes, incomplete)
    m = json.loads((incomplete / formats.MANIFEST).read_text())
    m["complete"], m["shards"] = False, m["shards"][:1]
    (incomplete / formats.MANIFEST).write_text(json.dumps(m))
    latin = tmp_path / "pairs_latin1.txt"
    latin.write_bytes("10\t300\nJos\xe9\t1\t2\n".encode("latin-1"))
    cases = [
        (["render", "--scenes", incomplete, "--out", tmp_path / "r1"], "is an incomplete scenes run; finish it first"),
        (["render", "--scenes", sample_objects, "--out", tmp_path / "r2"], "holds table 'objects', not scenes"),
        (["embed", "--pairs", sample_objects, "--out", tmp_path / "e"], "holds table 'objects', not pairs or scenes"),
        (["compose", "--faces", SAMPLE / "faces", "--objects", sample_objects, "--out", tmp_path / "c",
          "--num", 5, "--split", "val"], "holds no objects of split 'val'"),
        (["compose", "--faces", SAMPLE / "faces", "--objects", scenes, "--out", tmp_path / "c2", "--num", 5],
         "holds table 'scenes', not objects"),
        (["train", "apdc", "--pairs", small_pairs, "--features", scenes, "--out", tmp_path / "m"],
         "holds table 'scenes', not features"),
        (["eval", "--protocol", "lfw", "--pairs", latin, "--images", SAMPLE / "faces", "--objects", sample_objects,
          "--out", tmp_path / "ev"], "pairs_latin1.txt is not UTF-8 text"),
        (["inspect", tmp_path], "holds no _manifest.json and none of README.md, _export.json, apdc.pt, mr.pt"),
    ]
    for args, line in cases:
        proc = run_cli(*args, check=False)
        assert proc.returncode == 1 and "Traceback" not in proc.stderr, (args[0], proc.stderr)
        assert line in proc.stderr.strip().splitlines()[-1], (args[0], proc.stderr)


def test_identity_lists_naming_unknown_people_warn_or_under_strict_refuse(tmp_path, sample_objects):
    names = tmp_path / "people.txt"
    names.write_text("George_W_Bush\nNobody_Here\nAlso_Missing\n")
    args = ["compose", "--faces", SAMPLE / "faces", "--objects", sample_objects, "--num", 10,
            "--exclude-identities", names]
    proc = run_cli(*args, "--out", tmp_path / "s")
    assert "warning: exclude_identities: 2 of the people named are not in" in proc.stderr
    assert "Also_Missing, Nobody_Here" in proc.stderr
    strict = run_cli(*args, "--out", tmp_path / "s2", "--strict", check=False)
    assert strict.returncode == 1 and "strict refuses the run" in strict.stderr
    assert not list((tmp_path / "s2").glob("*.parquet")) if (tmp_path / "s2").exists() else True
