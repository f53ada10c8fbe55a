import json
import signal
import subprocess
import sys
import time
from collections import Counter

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from occgen import formats
from occgen.core import imageio
from occgen.inputs.coco import CocoFormatError, count_blobs, load_coco, trim_to_coverage
from occgen.stages.extract import EXTRACT_PLAN, ExtractConfig, extract

from conftest import COCO_TINY, ROOT, run_cli, shard_bytes

TRAIN = COCO_TINY / "source_splits" / "instances_train2017.json"
VAL = COCO_TINY / "source_splits" / "instances_val2017.json"
IMAGES = COCO_TINY / "images"


def _objects(folder):
    return formats.read_table(folder).to_pylist()


def _check_kept(rows, min_size=50, min_coverage=0.7):
    for r in rows:
        rgba = imageio.decode_any(r["image"]["bytes"])
        assert rgba.ndim == 3 and rgba.shape[2] == 4
        assert rgba.shape[:2] == (r["height"], r["width"])
        alpha = rgba[..., 3] >= 128
        # coverage measured independently from the stored alpha
        assert alpha.mean() >= min_coverage - 1e-9, r["object_id"]
        assert abs(alpha.mean() - r["coverage"]) < 1e-6
        n_labels, _ = cv2.connectedComponents(alpha.astype(np.uint8), connectivity=8)
        assert n_labels - 1 == 1, f"{r['object_id']} alpha has {n_labels - 1} blobs"
        assert r["bbox"][2] >= min_size and r["bbox"][3] >= min_size


@pytest.mark.parametrize("ann_file,split", [(TRAIN, "train"), (VAL, "val")])
def test_real_coco_tiny(tmp_path, ann_file, split):
    out = tmp_path / "objects"
    manifest = extract(ExtractConfig(annotations=str(ann_file), images=str(IMAGES), split=split), str(out))
    rows = _objects(out)
    assert rows, "coco-tiny yields kept objects"
    _check_kept(rows)
    assert {r["split"] for r in rows} == {split}
    c = manifest["counters"]
    n_instances = len(json.loads(ann_file.read_text())["annotations"])
    assert c["instances"] == n_instances
    parts = ["kept", "crowd", "too_small", "bad_mask", "multi_blob", "coverage_not_reached", "bad_image",
             "excluded_category", "malformed_record", "unknown_image", "unknown_category", "bad_box"]
    assert sum(c[p] for p in parts) == n_instances
    assert c["kept"] == len(rows) == manifest["rows"]
    assert sum(c["kept_per_category"].values()) == c["kept"]
    crowd = sum(a.get("iscrowd", 0) for a in json.loads(ann_file.read_text())["annotations"])
    assert c["crowd"] == crowd
    assert not formats.verify(out)


def test_known_answers(tmp_path, known_coco):
    ann, images, expect = known_coco
    out = tmp_path / "objects"
    manifest = extract(ExtractConfig(annotations=str(ann), images=str(images)), str(out))
    c = manifest["counters"]
    want = Counter(expect.values())
    for reason in ["kept", "crowd", "too_small", "bad_mask", "multi_blob", "coverage_not_reached", "bad_image",
                   "unknown_image"]:
        assert c[reason] == want.get(reason, 0), (reason, c)
    rows = _objects(out)
    assert sorted(r["ann_id"] for r in rows) == sorted(k for k, v in expect.items() if v == "kept")
    _check_kept(rows)
    by_id = {r["ann_id"]: r for r in rows}
    assert by_id[1]["coverage"] == 1.0 and by_id[1]["kept_fraction"] == 1.0
    assert by_id[5]["kept_fraction"] == 1.0  # a disk covers pi/4 > 0.7 of its box: no trimming
    assert by_id[10]["kept_fraction"] < 1.0  # the triangle needed trimming
    reasons = " ".join(c["reasons"])
    assert "missing" in reasons and "escapes" in reasons and "RLE size" in reasons
    assert "not among the file's images" in reasons and "not an image" in reasons


def test_trim_rule_keeps_most_of_an_l_shape():
    mask = np.zeros((100, 100), np.uint8)
    mask[:, :20] = 1  # a tall bar
    mask[80:, :] = 1  # and a foot: the L covers 36% of its box
    box = trim_to_coverage(mask, 0.7)
    x0, y0, x1, y1 = box
    sub = mask[y0:y1, x0:x1]
    assert sub.mean() >= 0.7
    # the rule peels the emptiest edge line first, so one arm survives whole
    assert sub.sum() >= 0.5 * mask.sum()
    assert trim_to_coverage(np.pad(np.ones((10, 10), np.uint8), 5), 0.7) == (5, 5, 15, 15)


def test_trim_gives_up_on_a_thin_ring():
    ring = np.zeros((120, 120), np.uint8)
    cv2.circle(ring, (60, 60), 50, 1, thickness=2)
    assert trim_to_coverage(ring, 0.7, min_kept=0.5) is None
    assert count_blobs(ring) == 1


def test_not_coco_stops_with_one_line(tmp_path):
    bad = tmp_path / "captions.json"
    bad.write_text(json.dumps({"images": [{"id": 1}], "annotations": []}))
    with pytest.raises(CocoFormatError, match="categories"):
        load_coco(bad)
    proc = run_cli("extract", "--annotations", bad, "--images", IMAGES, "--out", tmp_path / "o", check=False)
    assert proc.returncode != 0
    err = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith("Error:") and "categories" in err[0]
    notjson = tmp_path / "x.json"
    notjson.write_text("[1, 2")
    proc = run_cli("extract", "--annotations", notjson, "--images", IMAGES, "--out", tmp_path / "o", check=False)
    assert proc.returncode != 0 and "not valid JSON" in proc.stderr


def test_workers_give_identical_bytes(tmp_path):
    a, b = tmp_path / "w1", tmp_path / "w2"
    run_cli("extract", "--annotations", TRAIN, "--images", IMAGES, "--out", a, "--photos-per-shard", 4)
    run_cli("extract", "--annotations", TRAIN, "--images", IMAGES, "--out", b, "--photos-per-shard", 4,
            "--workers", 2)
    sa, sb = shard_bytes(a), shard_bytes(b)
    assert len(sa) == 8 and sa == sb
    ma, mb = formats.read_manifest(a), formats.read_manifest(b)
    assert ma["counters"] == mb["counters"]
    assert not (b / EXTRACT_PLAN).exists()  # removed once the run is complete


def test_a_worker_gets_the_plan_files_name_not_the_plan(tmp_path):
    import pickle

    from occgen.stages.extract import prepare

    out = tmp_path / "objects"
    out.mkdir()
    task = prepare(ExtractConfig(annotations=str(TRAIN), images=str(IMAGES), photos_per_shard=4), str(out))
    whole = len(pickle.dumps(task))
    counts = [task.photos_in(i) for i in range(task.num_shards)]
    in_process = [task._photos_of(i) for i in range(task.num_shards)]
    task.write_plan()
    shipped = pickle.dumps(task)
    assert task.photos is None and len(shipped) < whole / 5
    worker = pickle.loads(shipped)
    assert [worker._photos_of(i) for i in range(worker.num_shards)] == in_process
    assert [worker.photos_in(i) for i in range(worker.num_shards)] == counts


def test_the_plan_is_data_and_a_changed_plan_is_refused_never_loaded(tmp_path):
    """The plan lies in the output folder, which others may write while a run goes on: it is JSON
    (data only), and each shard's line is checked against the sha256 the planner sent the workers."""
    import json
    import pickle

    from occgen.core.errors import NotReadable
    from occgen.stages.extract import prepare

    out = tmp_path / "objects"
    out.mkdir()
    task = prepare(ExtractConfig(annotations=str(TRAIN), images=str(IMAGES), photos_per_shard=4), str(out))
    task.write_plan()
    lines = (out / EXTRACT_PLAN).read_bytes().splitlines(keepends=True)
    assert len(lines) == task.num_shards and all(isinstance(json.loads(line), list) for line in lines)
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    lines[1] = pickle.dumps([Payload()]) + b"\n"  # code, where shard 1's photos were
    lines[2] = lines[2].replace(b'"width":', b'"width": ')  # the same data, other bytes
    (out / EXTRACT_PLAN).write_bytes(b"".join(lines))
    worker = pickle.loads(pickle.dumps(task))
    assert worker._photos_of(0) == json.loads(lines[0])
    for shard in (1, 2):
        with pytest.raises(NotReadable, match="changed while the run read it"):
            worker._photos_of(shard)
    assert not marker.exists()


def test_kill_and_resume_gives_same_bytes(tmp_path):
    ref = tmp_path / "ref"
    run_cli("extract", "--annotations", TRAIN, "--images", IMAGES, "--out", ref, "--photos-per-shard", 1)
    out = tmp_path / "killed"
    args = [sys.executable, "-m", "occgen.cli.main", "extract", "--annotations", str(TRAIN), "--images", str(IMAGES),
            "--out", str(out), "--photos-per-shard", "1"]
    killed_mid_run = False
    for _attempt in range(5):
        proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.time() + 60
        while time.time() < deadline and proc.poll() is None:
            try:
                m = json.loads((out / "_manifest.json").read_text())
            except (OSError, ValueError):
                m = None
            if m and 2 <= len(m["shards"]) < m["num_shards"]:
                proc.send_signal(signal.SIGKILL)
                killed_mid_run = True
                break
            time.sleep(0.002)
        proc.wait()
        if killed_mid_run:
            break
        for p in out.iterdir():  # the run finished before the kill: start again from nothing
            p.unlink()
    assert killed_mid_run
    partial = formats.read_manifest(out)
    assert not partial["complete"]
    # no partial shard is visible: every visible shard is whole Parquet
    for p in out.glob("part-*.parquet"):
        pq.read_metadata(p)
    run_cli("extract", "--annotations", TRAIN, "--images", IMAGES, "--out", out, "--photos-per-shard", 1)
    assert shard_bytes(out) == shard_bytes(ref)
    assert formats.read_manifest(out)["counters"] == formats.read_manifest(ref)["counters"]
    assert not list(out.glob("*.tmp-*"))


def test_different_config_is_refused_unless_overwrite(tmp_path):
    out = tmp_path / "o"
    run_cli("extract", "--annotations", TRAIN, "--images", IMAGES, "--out", out)
    before = shard_bytes(out)
    proc = run_cli("extract", "--annotations", TRAIN, "--images", IMAGES, "--out", out, "--min-size", 60,
                   check=False)
    assert proc.returncode != 0 and "--overwrite" in proc.stderr and "min_size" in proc.stderr
    assert shard_bytes(out) == before
    run_cli("extract", "--annotations", TRAIN, "--images", IMAGES, "--out", out, "--min-size", 60, "--overwrite")
    assert formats.read_manifest(out)["config"]["min_size"] == 60
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    proc = run_cli("extract", "--annotations", TRAIN, "--images", IMAGES, "--out", foreign, check=False)
    assert proc.returncode != 0 and "no occgen manifest" in proc.stderr


def test_exclude_category(tmp_path):
    out = tmp_path / "o"
    m = extract(ExtractConfig(annotations=str(TRAIN), images=str(IMAGES), exclude_categories=("person",)), str(out))
    assert "person" not in {r["category"] for r in _objects(out)}
    assert m["counters"]["excluded_category"] > 0
    with pytest.raises(CocoFormatError, match="no category"):
        extract(ExtractConfig(annotations=str(TRAIN), images=str(IMAGES), exclude_categories=("unicorn",)),
                str(tmp_path / "o2"))
