import base64
import json

import cv2
import numpy as np
import pytest

from occgen import formats
from occgen.core import imageio
from occgen.inputs.faces import BadFace, open_faces
from occgen.inputs.faces.recordio import IRHeader, RecordIOFaces, pack_record, read_record, write_recordio
from occgen.inputs.faces.tsv import TsvFaces
from occgen.sim import template

from conftest import LFW, ROOT, SAMPLE, compose_sample, run_cli, shard_bytes


@pytest.fixture(scope="module")
def scenes_dir(sample_objects, tmp_path_factory):
    # the face region's measure, which these tests measure independently (the crop's has its own test)
    return compose_sample(sample_objects, tmp_path_factory.mktemp("scenes"), 300, 3, 100, occlusion_of="region")


def _mask(row):
    return imageio.decode_any(row["mask"]["bytes"])


def test_occlusion_within_two_points(scenes_dir):
    rows = formats.read_table(scenes_dir).to_pylist()
    # measured independently: the template's polygon rasterised here, and the stored mask
    spec = json.loads((ROOT / "occgen" / "schemas" / "face_template.json").read_text())
    region = np.zeros((112, 112), np.uint8)
    cv2.fillPoly(region, [np.asarray(spec["face_region"]["polygon"], np.int32)], 1)
    region = region.astype(bool)
    occluded = [r for r in rows if r["label"] != 0]
    ok = 0
    for r in occluded:
        occ = np.count_nonzero((_mask(r) >= 128) & region) / region.sum()
        assert abs(occ - r["occlusion"]) < 1e-6
        ok += abs(occ - r["occlusion_target"]) <= 0.02
    assert ok >= 0.99 * len(occluded)
    for r in rows:
        if r["label"] == 0:
            assert np.count_nonzero((_mask(r) >= 128) & region) == 0
    beside = [r for r in rows if r["label"] == 0 and r["object_id"]]
    assert beside, "some none samples show an object beside the face"


def test_labels_agree_with_the_side_the_occluder_comes_from(scenes_dir):
    """The label is the shortest of the four ways out; it is the move away from the side the object
    came from except where another way is strictly shorter (a thin occluder on the face's axis)."""
    rows = formats.read_table(scenes_dir).to_pylist()
    labels = {r["label"] for r in rows}
    assert labels == {0, 1, 2, 3, 4}
    relabelled = 0
    for r in rows:
        if r["label"] == 0:
            assert r["needed_distances"] == [0.0] * 4
            continue
        d = r["needed_distances"]
        drawn = {"left": 2, "right": 1, "top": 4, "bottom": 3}[r["side"]]
        assert all(np.isfinite(d)) and min(d) > 0
        assert d[r["label"] - 1] == min(d)
        if r["label"] != drawn:
            assert d[r["label"] - 1] < d[drawn - 1]  # ties go to the side it came from
            relabelled += 1
            continue
        m = _mask(r) >= 128
        ys, xs = np.nonzero(m)
        cx, cy = xs.mean(), ys.mean()
        # the occluder's mass lies on the side it comes from, relative to the region's centre (56, 68)
        expect = {2: cx < 66, 1: cx > 46, 4: cy < 78, 3: cy > 58}[r["label"]]
        assert expect, (r["sample_id"], r["label"], cx, cy)
        side = r["side"]
        # and the occluder's box centre is on that side of the face region's centre
        bx = r["object_x"] + r["object_width"] / 2
        by = r["object_y"] + r["object_height"] / 2
        ys_r, xs_r = np.nonzero(template.face_region())
        cxr, cyr = (xs_r.min() + xs_r.max() + 1) / 2, (ys_r.min() + ys_r.max() + 1) / 2
        assert {"left": bx <= cxr, "right": bx >= cxr, "top": by <= cyr, "bottom": by >= cyr}[side]
    assert relabelled == formats.read_manifest(scenes_dir)["counters"]["relabelled"]


def test_every_needed_distance_clears_the_face_by_an_independent_shift(scenes_dir):
    """Each of the four stored distances, the wrong ways included, checked without the camera
    module: the occluder's binary alpha shifted by whole pixels with NumPy against the template's
    face region.  Just past the distance it is clear; two pixels short of it, it still overlaps."""
    region = template.face_region().astype(bool)
    H, W = region.shape
    rows = [r for r in formats.read_table(scenes_dir).to_pylist() if r["label"]][:40]

    def overlaps(binary, x, y):
        h, w = binary.shape
        x0, y0, x1, y1 = max(0, x), max(0, y), min(W, x + w), min(H, y + h)
        if x1 <= x0 or y1 <= y0:
            return False
        return bool((binary[y0 - y:y1 - y, x0 - x:x1 - x] & region[y0:y1, x0:x1]).any())

    checked = 0
    for r in rows:
        alpha = imageio.decode_any(r["occluder"]["bytes"])[..., 3]
        binary = alpha >= 128
        g, x, y = r["parallax_gain"], int(r["object_x"]), int(r["object_y"])
        assert overlaps(binary, x, y)
        for label, d in zip((1, 2, 3, 4), r["needed_distances"]):
            # the camera moves one way, the occluder the other: left -> +x, right -> -x, up -> +y, down -> -y
            ux, uy = {1: (1, 0), 2: (-1, 0), 3: (0, 1), 4: (0, -1)}[label]
            past, short = int(np.ceil(g * d)) + 1, int(np.floor(g * d)) - 2
            assert not overlaps(binary, x + ux * past, y + uy * past), (r["sample_id"], label, d)
            if short > 0:
                assert overlaps(binary, x + ux * short, y + uy * short), (r["sample_id"], label, d)
            checked += 1
    assert checked == 4 * len(rows) > 100


def test_same_bytes_for_workers_and_reruns(sample_objects, tmp_path):
    args = ["compose", "--faces", SAMPLE / "faces", "--objects", sample_objects, "--num", 80, "--seed", 5,
            "--samples-per-shard", 20]
    run_cli(*args, "--out", tmp_path / "a")
    run_cli(*args, "--out", tmp_path / "b", "--workers", 2)
    run_cli(*args, "--out", tmp_path / "c")
    a = shard_bytes(tmp_path / "a")
    assert len(a) == 4 and a == shard_bytes(tmp_path / "b") == shard_bytes(tmp_path / "c")
    run_cli(*args[:-4], "--seed", 6, "--samples-per-shard", 20, "--out", tmp_path / "d")
    assert shard_bytes(tmp_path / "d") != a


def test_object_variants_draw_each_object_mirrored_and_turned(sample_objects, tmp_path):
    from occgen.stages.compose import VARIANT_SUFFIX, variant

    rgba = np.random.default_rng(0).integers(0, 256, (30, 20, 4), dtype=np.uint8)
    shapes = [variant(rgba, k).shape for k in range(8)]
    assert shapes[:4] == [(30, 20, 4)] * 4 and shapes[4:] == [(20, 30, 4)] * 4
    assert np.array_equal(variant(rgba, 1), rgba[:, ::-1]) and np.array_equal(variant(rgba, 2), rgba[::-1, ::-1])
    assert len({variant(rgba, k).tobytes() for k in range(8)}) == 8  # eight different occluders
    compose_sample(sample_objects, tmp_path / "plain", 60, 3, 60)
    compose_sample(sample_objects, tmp_path / "one", 60, 3, 60, object_variants=1)
    assert shard_bytes(tmp_path / "plain") == shard_bytes(tmp_path / "one")  # the default draws as before
    compose_sample(sample_objects, tmp_path / "eight", 120, 3, 120, object_variants=8)
    ids = [i for i in formats.read_table(tmp_path / "eight", columns=["object_id"]).column("object_id").to_pylist() if i]
    suffixes = {i.partition("#")[2] for i in ids}
    assert len(suffixes) >= 5 and suffixes <= {s.lstrip("#") for s in VARIANT_SUFFIX}
    bank = set(formats.read_table(sample_objects, columns=["object_id"]).column("object_id").to_pylist())
    assert {i.partition("#")[0] for i in ids} <= bank  # each names the object it was made from
    proc = run_cli("compose", "--faces", SAMPLE / "faces", "--objects", sample_objects, "--num", 5,
                   "--object-variants", 3, "--out", tmp_path / "bad", check=False)
    assert proc.returncode != 0 and "1, 2, 4 or 8" in proc.stderr + proc.stdout


def test_exclude_identities(sample_objects, tmp_path):
    names = tmp_path / "eval_people.txt"
    names.write_text("George_W_Bush\nTony_Blair\n")
    run_cli("compose", "--faces", SAMPLE / "faces", "--objects", sample_objects, "--num", 60, "--out", tmp_path / "s",
            "--exclude-identities", names)
    ids = set(formats.read_table(tmp_path / "s", columns=["identity"]).column("identity").to_pylist())
    assert ids and not ids & {"George_W_Bush", "Tony_Blair"}


def test_hf_loads_scenes_with_class_labels(scenes_dir):
    datasets = pytest.importorskip("datasets")
    ds = datasets.load_dataset("parquet", data_files=str(scenes_dir / "*.parquet"), split="train")
    assert ds.features["label"].names == ["none", "left", "right", "up", "down"]
    assert ds[0]["image"].size == (112, 112) and ds[0]["mask"].mode == "L"


def test_lfw_photos_align_to_the_template():
    pytest.importorskip("dlib")
    from occgen.inputs.faces import align

    errors = []
    for photo in sorted(LFW.glob("*/*.jpg")):
        rgb = imageio.decode_rgb(photo.read_bytes())
        pts = align.five_points(align.detect_landmarks(rgb))
        m = align.similarity_transform(pts, template.landmarks())
        warped = pts @ m[:, :2].T + m[:, 2]
        errors.append(np.linalg.norm(warped[:2] - template.landmarks()[:2], axis=1))
    errors = np.concatenate(errors)
    assert len(errors) == 200
    assert np.median(errors) < 2.5 and np.percentile(errors, 90) < 4.5
    face = align.align(imageio.decode_rgb(sorted(LFW.glob("*/*.jpg"))[0].read_bytes()))
    assert face.shape == (112, 112, 3)


def test_folder_counts_photos_without_a_face(tmp_path):
    pytest.importorskip("dlib")
    person = tmp_path / "faces" / "Nobody"
    person.mkdir(parents=True)
    blank = np.full((200, 200, 3), 128, np.uint8)
    (person / "Nobody_0001.jpg").write_bytes(imageio.encode_jpeg(blank))
    (person / "Nobody_0002.jpg").write_bytes(b"\xff\xd8\xff\xe0 truncated")
    src = open_faces(tmp_path / "faces")
    results = list(src)
    assert all(isinstance(r, BadFace) for r in results)
    assert "no face found" in str(results[0]) and "truncated" in str(results[1])


def _face_jpeg(seed):
    rng = np.random.default_rng(seed)
    return imageio.encode_jpeg(rng.integers(0, 255, (112, 112, 3), dtype=np.uint8))


def test_recordio_reader_reads_the_format_byte_for_byte(tmp_path):
    faces = [_face_jpeg(i) for i in range(4)]
    # header record 0: images are records 1..4, identities records 5..6
    items = [(IRHeader(2, np.array([5, 7], np.float32), 0, 0), b"")]
    items += [(IRHeader(0, float(i // 2), i + 1, 0), faces[i]) for i in range(3)]
    items += [(IRHeader(2, np.array([7.0, 0.5], np.float32), 4, 0), faces[3])]  # flagged multi-label
    items += [(IRHeader(2, np.array([1, 3], np.float32), 5, 0), b""), (IRHeader(2, np.array([3, 5], np.float32), 6, 0), b"")]
    rec = tmp_path / "train.rec"
    write_recordio(rec, items)
    raw = rec.read_bytes()
    assert raw[:4] == bytes.fromhex("0a23d7ce")  # 0xced7230a little-endian
    lrec = int.from_bytes(raw[4:8], "little")
    assert lrec >> 29 == 0 and lrec & ((1 << 29) - 1) == 24 + 8  # IRHeader + two float labels
    src = open_faces(tmp_path)
    assert isinstance(src, RecordIOFaces) and len(src) == 4 and src.header0 == (5, 7)
    got = [src.get(i) for i in range(4)]
    assert [g.identity for g in got] == ["0", "0", "1", "7"]
    assert np.array_equal(got[2].image, imageio.decode_rgb(faces[2]))
    streamed = list(src)
    assert [s.face_id for s in streamed] == [g.face_id for g in got]

    # a record whose data holds the magic word is split into parts and joined back
    data = b"abcd" + bytes.fromhex("0a23d7ce") + b"efgh123"
    framed = pack_record(data)
    assert int.from_bytes(framed[4:8], "little") >> 29 == 1
    import io
    assert read_record(io.BytesIO(framed)) == data

    # corruption: a bad magic word and a truncated record are reported, not fatal
    broken = bytearray(raw)
    off = src.offsets[2]
    broken[off:off + 4] = b"\x00\x00\x00\x00"
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "train.rec").write_bytes(bytes(broken[: src.offsets[4] + 20]))
    (tmp_path / "bad" / "train.idx").write_text((tmp_path / "train.idx").read_text() + "99\t999999\n")
    bad = RecordIOFaces(tmp_path / "bad")
    assert bad.get(0).identity == "0"
    with pytest.raises(BadFace, match="bad magic"):
        bad.get(1)
    with pytest.raises(BadFace, match="truncated"):
        bad.get(3)
    with pytest.raises(Exception, match="past the end"):
        bad.read_key(99)


def test_tsv_reader(tmp_path):
    lines = []
    for i in range(3):
        rect = base64.b64encode(np.array([0, 0, 112, 112], np.float32).tobytes()).decode()
        data = base64.b64encode(_face_jpeg(i)).decode()
        lines.append(f"m.0abc{i % 2}\t{i}\thttp://x/{i}.jpg\thttp://x/{i}\tFaceId-{i}\t{rect}\t{data}")
    lines.append("m.0bad\t9\tu\tp\tFaceId-9\tAAAA\tnot*base64!")
    path = tmp_path / "FaceImageCroppedWithAlignment.tsv"
    path.write_text("\n".join(lines) + "\n")
    src = open_faces(path)
    assert isinstance(src, TsvFaces) and len(src) == 4
    assert src.get(2).identity == "m.0abc0" and src.get(1).face_id == "m.0abc1/1-FaceId-1"
    results = list(src)
    assert [type(r).__name__ for r in results] == ["FaceRecord"] * 3 + ["BadFace"]
    assert "base64" in str(results[3])
    with pytest.raises(BadFace):
        src.get(3)


def test_aligned_jpeg_faces_are_stored_as_they_came(sample_objects, tmp_path):
    """A source face that already is the aligned crop as a JPEG keeps its bytes in the scenes; one
    in another format (PNG here) is encoded once, and the views are composed on what is stored."""
    from occgen.stages.compose import ComposeConfig, compose

    person = tmp_path / "faces" / "Someone"
    person.mkdir(parents=True)
    jpeg = _face_jpeg(7)
    png = imageio.encode_png(np.random.default_rng(8).integers(0, 255, (112, 112, 3), dtype=np.uint8))
    (person / "Someone_0001.jpg").write_bytes(jpeg)
    (person / "Someone_0002.png").write_bytes(png)
    src = open_faces(tmp_path / "faces")
    assert src.get(0).jpeg == jpeg and src.get(1).jpeg is None
    compose(ComposeConfig(faces=str(tmp_path / "faces"), objects=str(sample_objects), num=40, seed=1,
                          none_fraction=0.5), str(tmp_path / "scenes"))
    rows = formats.read_table(tmp_path / "scenes").to_pylist()
    by_file = {r["face_id"]: r for r in rows}
    assert set(by_file) == {"Someone/Someone_0001.jpg", "Someone/Someone_0002.png"}
    assert by_file["Someone/Someone_0001.jpg"]["face"]["bytes"] == jpeg
    encoded = by_file["Someone/Someone_0002.png"]["face"]["bytes"]
    assert imageio.sniff_format(encoded) == "jpeg"
    for r in rows:
        if r["occluder"] is None:  # no object: the view is the stored face's pixels
            assert np.array_equal(imageio.decode_rgb(r["image"]["bytes"]), imageio.decode_rgb(
                imageio.encode_jpeg(imageio.decode_rgb(r["face"]["bytes"]))))


def test_preview_writes_a_sheet(scenes_dir, tmp_path):
    run_cli("preview", scenes_dir, "--out", tmp_path, "--n", 16)
    out = tmp_path / "preview.png"
    sheet = cv2.imread(str(out))
    assert sheet is not None and sheet.shape[0] > 112 * 2 and sheet.shape[1] > 112 * 7


def test_unplaceable_targets_are_redrawn_deterministically(sample_objects, tmp_path):
    """A target that no drawn object reaches is drawn again from the sample's own stream: the run
    completes, counts the redraws, and gives the same bytes on any number of workers."""
    from occgen.core.errors import OccgenError
    from occgen.stages.compose import ComposeConfig, compose

    cfg = ComposeConfig(faces=str(SAMPLE / "faces"), objects=str(sample_objects), num=40, none_fraction=0.0,
                        scale=(0.5, 0.7), occlusion=(0.4, 0.6), max_redraws=1, max_rescales=0, samples_per_shard=10,
                        occlusion_of="region")  # targets sized for the face region's measure
    one = compose(cfg, str(tmp_path / "one"))
    compose(cfg, str(tmp_path / "two"), workers=2)
    assert one["counters"]["target_redraws"] > 0 and one["counters"]["samples"] == 40
    assert shard_bytes(tmp_path / "one") == shard_bytes(tmp_path / "two")
    achieved = formats.read_table(tmp_path / "one", ["occlusion", "occlusion_target"]).to_pylist()
    assert all(abs(r["occlusion"] - r["occlusion_target"]) <= 0.02 + 1e-9 for r in achieved)
    # objects too small for any target: one clear line naming what to change, no shard left
    with pytest.raises(OccgenError, match="widen occlusion or scale"):
        compose(cfg.replace(scale=(0.3, 0.5), occlusion=(0.5, 0.6)), str(tmp_path / "never"))
    assert not list((tmp_path / "never").glob("*.parquet"))


def test_a_face_folder_is_read_through_its_symlinks_and_its_fingerprint_follows_their_targets(tmp_path):
    """A user's face folder is read as it looks: a linked identity folder and a linked face are
    faces, and replacing a link's target changes the fingerprint (a resumed compose sees it)."""
    import os
    import shutil

    from occgen.inputs.faces import open_faces

    photos = sorted((SAMPLE / "faces").glob("*/*.jpg"))[:3]
    (tmp_path / "elsewhere" / "Bob").mkdir(parents=True)
    shutil.copy(photos[0], tmp_path / "elsewhere" / "Bob" / "Bob_0001.jpg")
    shutil.copy(photos[1], tmp_path / "target.jpg")
    (tmp_path / "faces" / "Ann").mkdir(parents=True)
    shutil.copy(photos[2], tmp_path / "faces" / "Ann" / "Ann_0001.jpg")
    os.symlink(tmp_path / "target.jpg", tmp_path / "faces" / "Ann" / "Ann_0002.jpg")
    os.symlink(tmp_path / "elsewhere" / "Bob", tmp_path / "faces" / "Bob")
    src = open_faces(tmp_path / "faces")
    assert [src.face_id(i) for i in range(len(src))] == ["Ann/Ann_0001.jpg", "Ann/Ann_0002.jpg", "Bob/Bob_0001.jpg"]
    assert src.get(1).jpeg == photos[1].read_bytes() and src.get(2).identity == "Bob"
    before = src.fingerprint()
    shutil.copy(photos[0], tmp_path / "target.jpg")  # the link's target rewritten: another size
    assert open_faces(tmp_path / "faces").fingerprint() != before


def test_a_large_recordio_index_is_shared_by_name_not_copied_to_workers(tmp_path, monkeypatch):
    import pickle
    import tempfile

    from occgen.inputs.faces import recordio

    monkeypatch.setattr(recordio, "SHARED_INDEX_KEYS", 4)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    faces = [_face_jpeg(i) for i in range(40)]
    # no header record: every key is an image, and the .idx lists them out of order
    write_recordio(tmp_path / "train.rec", [(IRHeader(0, float(i % 7), i, 0), f) for i, f in enumerate(faces)])
    lines = (tmp_path / "train.idx").read_text().splitlines()
    (tmp_path / "train.idx").write_text("\n".join(lines[::-1]) + "\n")
    src = open_faces(tmp_path)
    assert isinstance(src.offsets.keys, np.memmap) and list(src.keys) == list(range(40))
    (index_file,) = (tmp_path / "tmp").iterdir()
    state = pickle.dumps(src)
    assert len(state) < 2000 and str(index_file).encode() in state  # the file's name, not its arrays
    worker = pickle.loads(state)
    for i in (0, 17, 39):
        assert worker.get(i).identity == str(i % 7) and worker.get(i).jpeg == src.get(i).jpeg
    # a second source of the same .idx reuses the array file
    stamp = index_file.stat().st_mtime_ns
    open_faces(tmp_path)
    assert index_file.stat().st_mtime_ns == stamp
    # a malformed line is still named
    (tmp_path / "train.idx").write_text("0\t0\n1 x\n")
    with pytest.raises(Exception, match=r"train.idx:2: not 'key<TAB>offset'"):
        open_faces(tmp_path)


def test_under_the_image_measure_only_the_counted_fraction_differs(sample_objects, tmp_path):
    """--occlusion-of image: each scene's occlusion is the covered share of the whole crop, checked
    here on the stored mask; it meets its target; the label and every needed distance still clear
    the face region; the scale range is the measure's own and the folder records the measure."""
    from occgen.stages.compose import SCALES, ComposeConfig, compose

    cfg = ComposeConfig(faces=str(SAMPLE / "faces"), objects=str(sample_objects), num=120, seed=4,
                        samples_per_shard=60, occlusion_of="image")
    assert cfg.scale == SCALES["image"] and ComposeConfig(faces="f", objects="o", num=1).scale == SCALES["image"]
    assert ComposeConfig(faces="f", objects="o", num=1, occlusion_of="region").scale == SCALES["region"]
    assert ComposeConfig(faces="f", objects="o", num=1).occlusion_of == "image"  # every stage's default
    compose(cfg, str(tmp_path / "img"))
    manifest = formats.read_manifest(tmp_path / "img")
    assert manifest["config"]["occlusion_of"] == "image" and manifest["config"]["scale"] == list(SCALES["image"])
    rows = formats.read_table(tmp_path / "img").to_pylist()
    region = template.face_region().astype(bool)
    occluded = [r for r in rows if r["label"]]
    assert len(occluded) > 60
    for r in occluded:
        m = _mask(r) >= 128
        assert abs(m.sum() / m.size - r["occlusion"]) < 1e-6  # of the whole crop
        assert abs(r["occlusion"] - r["occlusion_target"]) <= 0.02
        assert (m & region).any() and r["needed_distances"][r["label"] - 1] == min(r["needed_distances"])
    for r in rows:
        if r["label"] == 0:
            assert not ((_mask(r) >= 128) & region).any()


def test_older_folders_read_as_the_region_measure(monkeypatch):
    from occgen import train

    config = {k: 1 for k in train.OCCLUDER_SETTINGS if k != "occlusion_of"}  # a compose config of before

    def manifest(folder):
        return {"config": {"scenes": "scenes/"} if folder == "pairs/" else config}

    monkeypatch.setattr(formats, "read_manifest", manifest)
    assert train.scene_distribution("pairs/")["occlusion_of"] == "region"


def test_the_template_measures():
    mask = np.zeros((112, 112), np.uint8)
    assert template.occlusion(mask, "image") == 0.0 == template.occlusion(mask)
    mask[:, :56] = 255  # the left half of the crop
    assert template.occlusion(mask, "image") == 0.5
    region = template.face_region().astype(bool)
    assert template.occlusion(mask) == region[:, :56].sum() / region.sum()
    with pytest.raises(ValueError, match="not 'face'"):
        template.occlusion(mask, "face")
