"""Careless and hostile hands, round two: occgen deletes only what it provably wrote, its lock cannot
be turned against the user, fingerprints see the files, special files and native code are fenced
off, no number goes wrong silently, every ending signal is Ctrl-C, inputs are never written, and
damaged data gives one line."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, SAMPLE, run_cli, shard_bytes

from occgen.runtime import output
from occgen import formats, storage
from occgen.core import errors

TRAIN = SAMPLE / "coco" / "instances_train2017.json"
IMAGES = SAMPLE / "coco" / "images"


def _state(folder: Path) -> dict:
    """Every entry of ``folder`` (not followed), with what identifies its content; occgen's lock
    file, which every run writes its owner into, aside."""
    out = {}
    for p in sorted(folder.iterdir()):
        if p.name == storage.LOCK and p.is_file() and not p.is_symlink() and p.stat().st_nlink == 1:
            continue
        if p.is_symlink():
            out[p.name] = ("link", os.readlink(p))
        elif p.is_dir():
            out[p.name] = ("dir", tuple(sorted((q.name, q.read_bytes()) for q in p.iterdir())))
        elif p.is_file():
            out[p.name] = ("file", p.read_bytes())
        else:
            out[p.name] = ("special",)
    return out


def _objects_copy(sample_objects, tmp_path, name="objects"):
    out = tmp_path / name
    shutil.copytree(sample_objects, out)
    return out, formats.read_manifest(out)["config"]


def _extract(cfg, out, *extra, check=False, **kwargs):
    return run_cli("extract", "--annotations", cfg["annotations"], "--images", cfg["images"], "--out", out, *extra,
                   check=check, **kwargs)


def _one_line(proc):
    assert "Traceback" not in proc.stderr, proc.stderr
    return proc.stderr.strip().splitlines()[-1]


# ------------------------------------------------------------------- 1. deletion of occgen's own only

def test_overwrite_decides_before_touching_anything(sample_objects, tmp_path):
    out, cfg = _objects_copy(sample_objects, tmp_path)
    (out / "notes.txt").write_text("mine")
    before = _state(out)
    proc = _extract(cfg, out, "--min-size", "60", "--overwrite")
    assert proc.returncode == 1 and "notes.txt" in _one_line(proc) and "removed nothing" in proc.stderr
    assert _state(out) == before  # the manifest and shards too: nothing was removed, then refused


def test_a_folder_named_like_a_shard_is_never_removed(sample_objects, tmp_path):
    out, cfg = _objects_copy(sample_objects, tmp_path)
    (out / "part-00000.parquet").unlink()
    (out / "part-00000.parquet").mkdir()
    (out / "part-00000.parquet" / "thesis.tex").write_text("years of work")
    before = _state(out)
    for extra in ([], ["--overwrite"], ["--min-size", "60", "--overwrite"]):
        proc = _extract(cfg, out, *extra)
        assert proc.returncode == 1 and "part-00000.parquet (a folder)" in _one_line(proc)
        assert _state(out) == before


def test_a_symlink_named_like_a_shard_is_neither_followed_nor_removed(sample_objects, tmp_path):
    out, cfg = _objects_copy(sample_objects, tmp_path)
    victim = tmp_path / "victim.parquet"
    shutil.copy(out / "part-00000.parquet", victim)  # a valid shard: resume would have kept it
    (out / "part-00000.parquet").unlink()
    (out / "part-00000.parquet").symlink_to(victim)
    before, victim_bytes = _state(out), victim.read_bytes()
    for extra in ([], ["--min-size", "60", "--overwrite"]):
        proc = _extract(cfg, out, *extra)
        assert proc.returncode == 1 and "part-00000.parquet (a symlink)" in _one_line(proc)
        assert _state(out) == before and victim.read_bytes() == victim_bytes


def test_a_manifest_entry_naming_a_user_file_is_damage_and_removes_nothing(sample_objects, tmp_path):
    out, cfg = _objects_copy(sample_objects, tmp_path)
    (out / "notes.txt").write_text("mine")
    (tmp_path / "outside.txt").write_text("also mine")
    manifest = json.loads((out / formats.MANIFEST).read_text())
    for k, name in enumerate(["notes.txt", "../outside.txt"]):
        manifest["shards"].append({"index": 50 + k, "file": name, "rows": 1, "bytes": 9, "sha256": "0" * 64})
    (out / formats.MANIFEST).write_text(json.dumps(manifest))
    before = _state(out)
    for extra in ([], ["--overwrite"], ["--min-size", "60", "--overwrite"]):
        proc = _extract(cfg, out, *extra)
        assert proc.returncode == 1 and "manifest" in _one_line(proc) and "damaged" in proc.stderr
        assert _state(out) == before and (tmp_path / "outside.txt").read_text() == "also mine"
    problems = formats.verify(out)
    assert any("notes.txt" in p and "not a shard of the folder" in p for p in problems)
    with pytest.raises(storage.NotReadable, match="outside the folder's shards"):
        formats.read_table(out)


def _random_folder_state(folder: Path, rng, outside: Path) -> None:
    """Foreign files, symlinks (to files outside, to folders), folders under occgen's names,
    FIFOs, and now and then a damaged manifest."""
    kinds = rng.choice(["foreign", "link", "shard_dir", "fifo", "link_shard", "manifest", "tmp_dir"],
                       size=int(rng.integers(1, 4)), replace=False)
    for kind in kinds:
        k = int(rng.integers(0, 3))
        if kind == "foreign":
            (folder / f"user-{k}.txt").write_text(f"user {k}")
        elif kind == "link":
            (folder / f"link-{k}").symlink_to(outside)
        elif kind == "shard_dir" and not (folder / formats.shard_name(k + 1)).exists():
            (folder / formats.shard_name(k + 1)).mkdir()
            (folder / formats.shard_name(k + 1) / "inside.txt").write_text("keep")
        elif kind == "fifo":
            os.mkfifo(folder / f"pipe-{k}")
        elif kind == "link_shard":
            target = folder / formats.shard_name(k + 3)
            if not target.exists() and not target.is_symlink():
                target.symlink_to(outside)
        elif kind == "tmp_dir":
            (folder / f".{formats.shard_name(k)}.tmp-123").mkdir(exist_ok=True)
        elif kind == "manifest" and (folder / formats.MANIFEST).is_file():
            m = json.loads((folder / formats.MANIFEST).read_text())
            m["shards"].append({"index": 7, "file": str(rng.choice(["user-0.txt", "../x", "/etc/passwd"])),
                                "rows": 1, "bytes": 1, "sha256": "0" * 64})
            (folder / formats.MANIFEST).write_text(json.dumps(m))


def test_random_folder_states_never_lose_a_file_that_is_not_occgens(tmp_path):
    """The invariant, over random folder states and random runs: no entry outside occgen's own
    pattern is removed or modified, nothing outside the folder is touched, and a folder with a
    folder or symlink under occgen's names is refused whole."""
    from occgen.runtime.output import _our_files, _ShardNames
    from occgen.stages.extract import STAGE as EXTRACT

    rng = np.random.default_rng(20)
    outside = tmp_path / "outside.txt"
    for round_ in range(40):
        outside.write_text("outside")
        folder = tmp_path / f"f{round_}"
        if rng.random() < 0.7:  # an earlier occgen run's folder
            out = output.open_output(folder, EXTRACT, {"n": 1}, 2)
            out.record(formats.write_shard(folder, 0, "objects", []), {})
            out.close()
        else:
            folder.mkdir()
        _random_folder_state(folder, rng, outside)
        before = _state(folder)
        manifest = output._manifest_of(folder) or {}
        names = _ShardNames(int(rng.integers(1, 6)), {e.get("file") for e in manifest.get("shards", [])
                                                      if isinstance(e, dict)})
        config = {"n": int(rng.integers(1, 3))}
        try:
            out = output.open_output(folder, EXTRACT, config, names.num_shards, overwrite=bool(rng.random() < 0.6))
            out.close()
        except errors.OccgenError:
            pass
        after = _state(folder)
        for name, what in before.items():
            if not _our_files([name], names, EXTRACT) or what[0] != "file":
                assert after.get(name) == what, (round_, name)
        assert outside.read_text() == "outside"


# ------------------------------------------------------------------------------------- 2. the lock

@pytest.mark.parametrize("plant,refusal", [("symlink", "is a symlink"), ("hard link", "not a lock file occgen made")])
def test_a_lock_planted_as_a_link_to_a_user_file_is_never_followed_nor_truncated(sample_objects, tmp_path,
                                                                                   plant, refusal):
    out, cfg = _objects_copy(sample_objects, tmp_path)
    victim = tmp_path / "thesis.txt"
    victim.write_text("years of work")
    (out / storage.LOCK).unlink(missing_ok=True)
    if plant == "symlink":
        (out / storage.LOCK).symlink_to(victim)
    else:
        os.link(victim, out / storage.LOCK)
    proc = _extract(cfg, out)
    assert proc.returncode == 1 and refusal in _one_line(proc)
    assert victim.read_text() == "years of work"


def test_a_refused_run_leaves_no_lock_and_no_folder(tmp_path):
    target = tmp_path / "new" / "report"
    with pytest.raises(RuntimeError):
        with storage.FolderLock(target):
            raise RuntimeError("refused")
    assert not target.parent.exists()  # the folders the lock made, removed again
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("1\t2\nA\t1\t2\nB\t1\tC\t1\n")
    (tmp_path / "img").mkdir()
    proc = run_cli("eval", "--protocol", "lfw", "--pairs", pairs, "--images", tmp_path / "img", "--objects",
                   tmp_path / "img", "--out", target, check=False)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert not target.exists()
    # a folder that existed, without a lock file: the refused run leaves none behind
    out = tmp_path / "existing"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    proc = run_cli("extract", "--annotations", TRAIN, "--images", IMAGES, "--out", out, check=False)
    assert proc.returncode == 1 and "holds no occgen manifest" in _one_line(proc)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_a_lock_left_by_a_dead_run_does_not_block_and_says_whose_it_was(sample_objects, tmp_path):
    out, cfg = _objects_copy(sample_objects, tmp_path)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    record = json.dumps({"state": "held", "pid": dead.pid, "host": "node7", "started": "2026-01-01T00:00:00Z",
                         "command": "occgen extract (killed)"})
    (out / storage.LOCK).write_text(record.ljust(storage.FolderLock.RECORD - 1) + "\n")
    proc = _extract(cfg, out, check=True)
    assert f"(pid {dead.pid}) on node7 since 2026-01-01T00:00:00Z" in proc.stderr
    assert "ended without releasing it" in proc.stderr
    assert json.loads((out / storage.LOCK).read_text())["state"] == "free"
    assert _extract(cfg, out, check=True).stderr.count("without releasing") == 0  # released cleanly this time


# --------------------------------------------------------------------------------- 3. fingerprints

def _scenes(objects, out, seed, num=60):
    run_cli("compose", "--faces", SAMPLE / "faces", "--objects", objects, "--out", out, "--num", num,
            "--seed", seed, "--samples-per-shard", 30)
    return out


def test_a_shard_replaced_by_another_valid_shard_is_caught(sample_objects, tmp_path):
    scenes = _scenes(sample_objects, tmp_path / "scenes", 1)
    other = _scenes(sample_objects, tmp_path / "other", 2)
    run_cli("render", "--scenes", scenes, "--out", tmp_path / "pairs")
    same_size = (other / "part-00000.parquet").stat().st_size == (scenes / "part-00000.parquet").stat().st_size
    shutil.copy(other / "part-00000.parquet", scenes / "part-00000.parquet")  # a valid shard, another run's
    proc = run_cli("render", "--scenes", scenes, "--out", tmp_path / "pairs", check=False)
    # of another size, the shard is named; of the same size, its modification time changes the fingerprint
    line = _one_line(proc)
    assert proc.returncode == 1
    if same_size:
        assert "the scenes folder's shards changed since" in line
    else:
        assert "part-00000.parquet: " in line and "its writer recorded" in line


def test_a_shard_whose_content_changed_in_place_is_caught_on_read(sample_objects, tmp_path):
    scenes = _scenes(sample_objects, tmp_path / "scenes", 1)
    shard = scenes / "part-00001.parquet"
    st = shard.stat()
    data = bytearray(shard.read_bytes())
    data[len(data) // 3] ^= 0x01  # one bit, same size, same modification time
    shard.write_bytes(bytes(data))
    os.utime(shard, ns=(st.st_atime_ns, st.st_mtime_ns))
    proc = run_cli("render", "--scenes", scenes, "--out", tmp_path / "pairs", check=False)
    assert proc.returncode == 1
    line = _one_line(proc)
    assert "part-00001.parquet" in line and "sha256 its writer recorded" in line


@pytest.mark.parametrize("spelling", ["slash", "relative", "symlink"])
def test_an_input_spelled_another_way_is_the_same_input(sample_objects, tmp_path, spelling):
    objects, _ = _objects_copy(sample_objects, tmp_path)
    out = tmp_path / "scenes"
    args = ["--faces", SAMPLE / "faces", "--out", out, "--num", 20, "--seed", 3]
    run_cli("compose", "--objects", objects, *args)
    if spelling == "symlink":
        (tmp_path / "link").symlink_to(objects)
        given = tmp_path / "link"
    elif spelling == "relative":
        given = os.path.relpath(objects, ROOT)
    else:
        given = f"{objects}/"
    before = shard_bytes(out)
    proc = run_cli("compose", "--objects", given, *args)  # a resume, not "a different run"
    assert proc.returncode == 0 and shard_bytes(out) == before


def test_a_resume_refused_for_changed_inputs_says_what_changed(sample_objects, tmp_path):
    faces = tmp_path / "faces"
    shutil.copytree(SAMPLE / "faces", faces)
    args = ["compose", "--faces", faces, "--objects", sample_objects, "--out", tmp_path / "s", "--num", 10]
    run_cli(*args)
    photo = sorted(faces.glob("*/*.jpg"))[0]
    os.utime(photo, ns=(photo.stat().st_atime_ns, photo.stat().st_mtime_ns + 10**9))
    line = _one_line(run_cli(*args, check=False))
    assert "the face files (added, removed or modified) changed" in line
    assert "config differs" not in line and "inputs: {" not in line


def test_verify_checks_the_manifests_claims_against_the_folder(sample_objects, tmp_path):
    out, _ = _objects_copy(sample_objects, tmp_path)
    manifest = json.loads((out / formats.MANIFEST).read_text())
    manifest["rows"] += 5
    manifest["num_shards"] += 1
    (out / formats.MANIFEST).write_text(json.dumps(manifest))
    problems = formats.verify(out)
    assert any("its shard entries add up to" in p for p in problems)
    assert any("says complete with" in p for p in problems)


def test_train_sees_a_replaced_pairs_shard(small_pairs, small_features, tmp_path):
    pairs = tmp_path / "pairs"
    shutil.copytree(small_pairs, pairs)
    proc = run_cli("train", "apdc", "--pairs", pairs, "--features", small_features, "--out", tmp_path / "m",
                   "--epochs", "1", check=False)
    assert proc.returncode == 0, proc.stderr  # a faithful copy (times kept) is the same folder
    shard = pairs / "part-00000.parquet"
    shard.write_bytes(shard.read_bytes())  # rewritten: the folder the features came from is not this one
    proc = run_cli("train", "apdc", "--pairs", pairs, "--features", small_features, "--out", tmp_path / "m2",
                   "--epochs", "1", check=False)
    assert proc.returncode == 1 and "was embedded from another pairs folder" in _one_line(proc)


# ---------------------------------------------------------------------- 4. special files and bounds

def _fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


def _refused_quickly(*args):
    """Run the CLI; it must answer in one line, fast (a FIFO opened for reading would hang)."""
    start = time.perf_counter()
    proc = run_cli(*args, check=False, timeout=60)
    assert proc.returncode != 0 and time.perf_counter() - start < 60
    return _one_line(proc)


def test_a_fifo_as_the_annotation_file_is_refused_not_waited_on(tmp_path):
    line = _refused_quickly("extract", "--annotations", _fifo(tmp_path / "ann.json"), "--images", IMAGES,
                            "--out", tmp_path / "o")
    assert "is a FIFO, not a regular file" in line and "ann.json" in line


def test_a_fifo_among_the_faces_is_refused(sample_objects, tmp_path):
    faces = tmp_path / "faces"
    shutil.copytree(SAMPLE / "faces", faces)
    person = sorted(p for p in faces.iterdir() if p.is_dir())[0]
    _fifo(person / f"{person.name}_9999.jpg")
    line = _refused_quickly("compose", "--faces", faces, "--objects", sample_objects, "--out", tmp_path / "s",
                            "--num", 5)
    assert "is a FIFO" in line and f"{person.name}_9999.jpg" in line


def test_a_character_device_as_a_pair_list_is_refused(tmp_path):
    (tmp_path / "pairs.txt").symlink_to("/dev/zero")  # a link to an endless device: stat the target
    (tmp_path / "img").mkdir()
    line = _refused_quickly("eval", "--protocol", "lfw", "--pairs", tmp_path / "pairs.txt", "--images",
                            tmp_path / "img", "--objects", tmp_path / "img", "--out", tmp_path / "r")
    assert "is a character device, not a regular file" in line


def test_a_fifo_as_a_checkpoint_is_refused(small_pairs, small_features, tmp_path):
    pytest.importorskip("torch")
    from occgen.train import CheckpointError, load_checkpoint

    with pytest.raises(CheckpointError, match="is a FIFO"):
        load_checkpoint(str(_fifo(tmp_path / "apdc.pt")), "apdc")
    line = _refused_quickly("render", "--scenes", small_pairs.parent / "scenes", "--apdc", tmp_path / "apdc.pt",
                            "--features", small_features, "--out", tmp_path / "p")
    assert "is a FIFO" in line


def test_a_fifo_in_place_of_an_input_shard_is_refused(sample_objects, tmp_path):
    scenes = _scenes(sample_objects, tmp_path / "scenes", 1)
    (scenes / "part-00001.parquet").unlink()
    _fifo(scenes / "part-00001.parquet")
    line = _refused_quickly("render", "--scenes", scenes, "--out", tmp_path / "pairs")
    assert "part-00001.parquet" in line


def test_a_fifo_as_an_identity_list_is_refused(sample_objects, tmp_path):
    line = _refused_quickly("compose", "--faces", SAMPLE / "faces", "--objects", sample_objects, "--out",
                            tmp_path / "s", "--num", 5, "--exclude-identities", _fifo(tmp_path / "people.txt"))
    assert "is a FIFO" in line


def test_every_read_of_a_user_file_has_a_bound_for_its_kind(tmp_path, monkeypatch):
    from occgen.inputs import userfiles

    big = tmp_path / "big.txt"
    big.write_bytes(b"x" * 5000)
    monkeypatch.setitem(userfiles.LIMITS, "list", 4096)
    with pytest.raises(userfiles.UnsafeFile, match="over the 4,096-byte bound for a list file"):
        userfiles.read_lines(big)
    assert set(userfiles.LIMITS) >= {"photo", "face", "list", "annotations", "checkpoint", "model", "manifest"}


# ----------------------------------------------------------------------- 5. native code and numbers

def _coco(tmp_path, image=None, ann=None):
    photo = sorted(IMAGES.glob("*.jpg"))[0]
    data = json.loads(TRAIN.read_text())
    img = next(i for i in data["images"] if i["file_name"] == photo.name)
    anns = [a for a in data["annotations"] if a["image_id"] == img["id"]][:1]
    img.update(image or {})
    anns[0].update(ann or {})
    data["images"], data["annotations"] = [img], anns
    path = tmp_path / "ann.json"
    path.write_text(json.dumps(data))
    return path


def test_an_absurd_image_size_never_reaches_native_code(tmp_path):
    for width in (2 ** 40, 2 ** 31, 70_000):
        proc = run_cli("extract", "--annotations", _coco(tmp_path, {"width": width}), "--images", IMAGES,
                       "--out", tmp_path / f"o{width}", check=False)
        assert proc.returncode == 1 and "'width'" in _one_line(proc)  # a crash in native code is -11


def test_polygon_coordinates_far_outside_the_photo_are_a_bad_mask(tmp_path):
    ann = {"segmentation": [[0, 0, 1e300, 0, 1e300, 1e300, 0, 1e300]], "bbox": [0, 0, 100, 100]}
    out = tmp_path / "o"
    proc = run_cli("extract", "--annotations", _coco(tmp_path, ann=ann), "--images", IMAGES, "--out", out,
                   check=False)
    assert proc.returncode == 0, proc.stderr
    assert formats.read_manifest(out)["counters"]["bad_mask"] == 1


@pytest.mark.parametrize("value", ["yes", 2, 1.0, None])
def test_iscrowd_must_be_the_integer_the_format_defines(tmp_path, value):
    out = tmp_path / "o"
    run_cli("extract", "--annotations", _coco(tmp_path, ann={"iscrowd": value}), "--images", IMAGES, "--out", out)
    counters = formats.read_manifest(out)["counters"]
    assert counters["malformed_record"] == 1 and counters.get("crowd", 0) == 0


def test_a_number_that_overflows_to_inf_in_a_manifest_is_refused(sample_objects, tmp_path):
    out, _ = _objects_copy(sample_objects, tmp_path)
    text = (out / formats.MANIFEST).read_text()
    (out / formats.MANIFEST).write_text(text.replace('"rows": ', '"rows": 1e999, "x": ', 1))
    proc = run_cli("inspect", out, check=False)
    assert proc.returncode == 1 and "out of range" in _one_line(proc)


@pytest.mark.parametrize("where", ["annotations", "manifest"])
def test_deeply_nested_json_gives_one_line(tmp_path, where):
    deep = '{"images": ' + "[" * 200_000 + "]" * 200_000 + "}"
    if where == "annotations":
        path = tmp_path / "ann.json"
        path.write_text(deep)
        proc = run_cli("extract", "--annotations", path, "--images", IMAGES, "--out", tmp_path / "o", check=False)
    else:
        (tmp_path / "f").mkdir()
        (tmp_path / "f" / formats.MANIFEST).write_text(deep)
        proc = run_cli("inspect", tmp_path / "f", "--verify", check=False)
    assert proc.returncode == 1 and "nested" in _one_line(proc)


# ------------------------------------------------------------------------------ 6. no silent wrong numbers

class _NanRecognizer:
    id = "onnx:broken.onnx:0"
    embedding_size = 128
    precision = "fp32"

    def __init__(self, real):
        self.real = real

    def __getattr__(self, name):
        return getattr(self.real, name)

    def __call__(self, faces, maps=()):
        emb, out = self.real(faces, maps)
        emb = emb.copy()
        emb[min(2, len(emb) - 1), 5] = np.nan
        return emb, out


def test_a_recognizer_returning_nan_is_stopped_at_embed(small_pairs, tmp_path, monkeypatch):
    from occgen.stages import embed as embedding

    real = embedding.recognizer_of
    monkeypatch.setattr(embedding, "recognizer_of", lambda cfg, threads=None: _NanRecognizer(real(cfg)))
    from occgen.models.recognizers import NonFiniteOutput

    with pytest.raises(NonFiniteOutput, match=r"recognizer onnx:broken.onnx:0 returned NaN or inf for \S+"):
        embedding.embed(embedding.EmbedConfig(data=str(small_pairs)), str(tmp_path / "f"))
    assert not list((tmp_path / "f").glob("part-*.parquet"))  # nothing non-finite was written


def test_a_recognizer_returning_inf_is_stopped_in_eval():
    from occgen.evaluation import active
    from occgen.models.recognizers import NonFiniteOutput

    class Inf:
        id = "onnx:inf.onnx:1"

        def __call__(self, faces, maps=()):
            e = np.ones((len(faces), 4), np.float32)
            e[-1, 0] = np.inf
            return e, {}

    session = active.Session(Inf(), None, None, None, False)
    keys = [("first", "A/A_0001.jpg"), ("first", "B/B_0001.jpg")]
    with pytest.raises(NonFiniteOutput, match="onnx:inf.onnx:1 returned NaN or inf for view first/B/B_0001.jpg"):
        session.features(keys, lambda key: np.zeros((112, 112, 3), np.uint8))


def test_bin_flags_must_be_booleans(tmp_path):
    import pickle

    from occgen.evaluation.protocols import ProtocolError, read_bin

    path = tmp_path / "lfw.bin"
    path.write_bytes(pickle.dumps(([b"a", b"b"], [1])))
    with pytest.raises(ProtocolError, match="same/different flags must be booleans"):
        read_bin(str(path))


def _lfw_list(path, rows, header="10\t1"):
    path.write_text("\n".join([header] + rows) + "\n")
    return path


def test_duplicate_and_unbalanced_pairs_are_warned_about(tmp_path):
    from occgen.evaluation.protocols import read_pairs

    same = [f"P{i}\t1\t2" for i in range(10)]
    diff = [f"P{i}\t1\tQ{i}\t1" for i in range(10)]
    pairs = read_pairs("lfw", str(_lfw_list(tmp_path / "p.txt", same + diff + [same[0]] * 3)), str(tmp_path))
    assert any("3 pairs repeat an earlier pair" in w for w in pairs.warnings)
    pairs = read_pairs("lfw", str(_lfw_list(tmp_path / "q.txt", same * 4 + diff)), str(tmp_path))
    assert any("unbalanced: 40 same and 10 different" in w for w in pairs.warnings)
    assert not read_pairs("lfw", str(_lfw_list(tmp_path / "r.txt", same + diff)), str(tmp_path)).warnings


def test_a_pair_list_too_small_for_its_folds_is_refused(tmp_path):
    from occgen.evaluation.protocols import ProtocolError, read_pairs

    rows = ["A\t1\t2", "B\t1\tC\t1"] * 3
    with pytest.raises(ProtocolError, match="10 folds need at least 20 pairs, 10 of each kind"):
        read_pairs("lfw", str(_lfw_list(tmp_path / "p.txt", rows)), str(tmp_path))


def test_a_byte_order_mark_never_keeps_a_held_out_person(sample_objects, tmp_path):
    people = sorted(p.name for p in (SAMPLE / "faces").iterdir() if p.is_dir())
    names = tmp_path / "held_out.txt"
    names.write_bytes("\ufeff".encode() + f"{people[0]}\n".encode())
    out = tmp_path / "s"
    run_cli("compose", "--faces", SAMPLE / "faces", "--objects", sample_objects, "--out", out, "--num", 60,
            "--exclude-identities", names, "--strict")
    assert people[0] not in set(formats.read_table(out, ["identity"]).column("identity").to_pylist())


def test_a_byte_order_mark_in_a_pair_list_is_not_part_of_its_header(tmp_path):
    from occgen.evaluation.protocols import read_pairs

    path = _lfw_list(tmp_path / "p.txt", [f"P{i}\t1\t2" for i in range(10)] + [f"P{i}\t1\tQ{i}\t1" for i in range(10)])
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    assert len(read_pairs("lfw", str(path), str(tmp_path))) == 20


def test_a_face_folder_name_that_is_not_utf8_gives_one_line(sample_objects, tmp_path):
    faces = tmp_path / "faces"
    shutil.copytree(SAMPLE / "faces", faces)
    person = sorted(p for p in faces.iterdir() if p.is_dir())[0]
    os.rename(bytes(person), os.fsencode(faces) + b"/Jos\xe9")
    line = _one_line(run_cli("compose", "--faces", faces, "--objects", sample_objects, "--out", tmp_path / "s",
                             "--num", 5, check=False))
    assert "is not valid UTF-8" in line and "Jos\\xe9" in line


# ------------------------------------------------------------------------------- 7. bounded planning

def test_a_run_of_billions_of_one_sample_shards_fails_fast(sample_objects, tmp_path):
    start = time.perf_counter()
    proc = run_cli("compose", "--faces", SAMPLE / "faces", "--objects", sample_objects, "--out", tmp_path / "s",
                   "--num", 10 ** 10, "--samples-per-shard", 1, check=False, timeout=60)
    assert time.perf_counter() - start < 30 and proc.returncode in (1, 2)
    assert "--samples-per-shard" in proc.stderr and "100,000" in proc.stderr
    assert not (tmp_path / "s").exists()


def test_planning_is_lazy(tmp_path):
    from occgen.runtime.stage import run_stage

    calls = []

    def task(i):
        calls.append(i)
        return formats.write_shard(tmp_path / "o", i, "objects", []), {}

    with pytest.raises(errors.OccgenError, match="at most 100,000"):
        run_stage(task, "objects", {}, str(tmp_path / "o"), formats.MAX_SHARDS + 1)
    assert not calls and not (tmp_path / "o").exists()
    run_stage(task, "objects", {}, str(tmp_path / "o"), 3)
    assert calls == [0, 1, 2]


# --------------------------------------------------------------------- 8. every ending signal is Ctrl-C

def _session_alive(sid: int) -> list[int]:
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[3]) == sid and fields[0] != "Z":
                pids.append(int(entry))
    return pids


@pytest.mark.parametrize("whom", ["main", "group"])
@pytest.mark.parametrize("signum,code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_sigterm_and_sighup_end_a_run_as_ctrl_c_does(sample_objects, tmp_path, signum, code, whom):
    args = ["compose", "--faces", SAMPLE / "faces", "--objects", sample_objects, "--out", tmp_path / "s",
            "--num", 2400, "--seed", 4, "--samples-per-shard", 60, "--workers", 2]
    # a run started with hangups ignored (under nohup) keeps ignoring them, as nohup asks: this one
    # starts with the default, whatever the suite was started under
    proc = subprocess.Popen([sys.executable, "-m", "occgen.cli.main", *map(str, args)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_DFL))
    manifest = tmp_path / "s" / formats.MANIFEST
    deadline = time.perf_counter() + 60
    while time.perf_counter() < deadline:  # until a shard is written: the workers are running
        if manifest.is_file() and json.loads(manifest.read_text() or "{}").get("shards"):
            break
        time.sleep(0.05)
    if whom == "main":
        os.kill(proc.pid, signum)  # the main process alone, as a scheduler's kill does
    else:
        os.killpg(proc.pid, signum)  # every process of the run, as a closed terminal or Slurm does
    _, err = proc.communicate(timeout=10)
    assert proc.returncode == code, err
    assert "Traceback" not in err and f"stopped by {signal.Signals(signum).name}" in err
    deadline = time.perf_counter() + 5
    while _session_alive(proc.pid) and time.perf_counter() < deadline:
        time.sleep(0.05)
    assert not _session_alive(proc.pid), "workers, fork server or resource tracker left behind"
    problems = [p for p in formats.verify(tmp_path / "s") if not p.startswith("run incomplete")
                and "written but not recorded" not in p]
    assert not problems


# --------------------------------------------------------------------------- 9. inputs are never written

def test_preview_never_writes_into_the_folder_it_shows(small_pairs, tmp_path):
    pairs = tmp_path / "pairs"
    shutil.copytree(small_pairs, pairs)
    before = _state(pairs)
    line = _one_line(run_cli("preview", pairs, "--out", pairs, check=False))
    assert "is the input" in line and _state(pairs) == before


def test_eval_never_writes_its_report_among_its_checkpoints(small_models, tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    for p in small_models:
        shutil.copy(p, models)
    (tmp_path / "img").mkdir()
    pairs = _lfw_list(tmp_path / "p.txt", [f"P{i}\t1\t2" for i in range(10)] + [f"P{i}\t1\tQ{i}\t1" for i in range(10)])
    before = _state(models)
    line = _one_line(run_cli("eval", "--protocol", "lfw", "--pairs", pairs, "--images", tmp_path / "img",
                             "--objects", tmp_path / "img", "--apdc", models / "apdc.pt", "--out", models,
                             check=False))
    assert "is the input" in line and _state(models) == before


def test_train_never_puts_its_cache_in_an_input(small_pairs, tmp_path):
    pairs = tmp_path / "pairs"
    shutil.copytree(small_pairs, pairs)
    before = _state(pairs)
    line = _one_line(run_cli("train", "mr", "--pairs", pairs, "--out", tmp_path / "m", "--epochs", "1",
                             "--cache", pairs, check=False))
    assert "is the input" in line and _state(pairs) == before


def test_demo_never_writes_into_an_occgen_folder(sample_objects, tmp_path):
    objects, _ = _objects_copy(sample_objects, tmp_path)
    before = _state(objects)
    for out in (objects, objects / "demo"):
        line = _one_line(run_cli("demo", "--quick", "--out", out, check=False))
        assert "an occgen output folder" in line
    assert _state(objects) == before


def test_compose_reads_the_objects_folder_only_and_keeps_the_pack_in_the_cache(sample_objects, tmp_path):
    objects, _ = _objects_copy(sample_objects, tmp_path)
    for p in objects.glob(".objects-*.pack"):
        p.unlink()
    before = _state(objects)
    cache = tmp_path / "cache"
    os.chmod(objects, 0o555)
    try:
        run_cli("compose", "--faces", SAMPLE / "faces", "--objects", objects, "--out", tmp_path / "s", "--num", 20,
                "--cache-dir", cache)
    finally:
        os.chmod(objects, 0o755)
    assert _state(objects) == before
    packs = list(cache.glob("objects-*.pack"))
    assert len(packs) == 1
    mtime = packs[0].stat().st_mtime_ns
    run_cli("compose", "--faces", SAMPLE / "faces", "--objects", objects, "--out", tmp_path / "s2", "--num", 20,
            "--cache-dir", cache)
    assert packs[0].stat().st_mtime_ns == mtime  # shared by the later run
    assert not [p for p in (tmp_path / "s").iterdir() if p.suffix == ".pack"]


# ------------------------------------------------------------------------ 10. damaged data gives one line

def _truncated(small_pairs, tmp_path):
    pairs = tmp_path / "pairs"
    shutil.copytree(small_pairs, pairs)
    shard = pairs / "part-00000.parquet"
    shard.write_bytes(shard.read_bytes()[:1000])
    return pairs, shard


def test_preview_of_a_truncated_shard_names_it(small_pairs, tmp_path):
    pairs, shard = _truncated(small_pairs, tmp_path)
    line = _one_line(run_cli("preview", pairs, "--out", tmp_path / "sheet", check=False))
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

    out, _ = _objects_copy(sample_objects, tmp_path)
    manifest = json.loads((out / formats.MANIFEST).read_text())
    manifest["table"] = "spreadsheet"
    (out / formats.MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(storage.NotReadable, match="table 'spreadsheet' is not one occgen writes"):
        ShardDataset(str(out))


def test_shard_dataset_on_shards_of_another_table_names_the_shard(sample_objects, tmp_path):
    pytest.importorskip("torch")
    from occgen.formats.dataset import ShardDataset

    out, _ = _objects_copy(sample_objects, tmp_path)
    manifest = json.loads((out / formats.MANIFEST).read_text())
    manifest["table"] = "scenes"  # the manifest of one table over the shards of another
    (out / formats.MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(storage.NotReadable, match="part-00000.parquet: not a scenes shard"):
        ShardDataset(str(out))
    line = _one_line(run_cli("preview", out, "--out", tmp_path / "sheet", check=False))
    assert str(out) in line


def test_collate_of_rows_that_do_not_belong_together_gives_one_line():
    pytest.importorskip("torch")
    from occgen.formats.dataset import collate
    from occgen.core.errors import InputError

    with pytest.raises(InputError, match="non-empty list of rows"):
        collate([])
    with pytest.raises(InputError, match="row 1 has other columns than row 0"):
        collate([{"a": 1}, {"b": 2}])


def test_inspect_of_a_manifest_pointing_outside_its_folder_reads_nothing_there(sample_objects, tmp_path):
    out, _ = _objects_copy(sample_objects, tmp_path)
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


# ------------------------------------------------------------- symlinks are never written through

def test_no_write_goes_through_a_symlink(tmp_path):
    victim = tmp_path / "thesis.txt"
    victim.write_text("years of work")
    out = tmp_path / "out"
    out.mkdir()
    (out / "report.md").symlink_to(victim)
    with pytest.raises(storage.WriteFailed, match="a symlink stands there"):
        storage.write_whole(out / "report.md", b"overwritten")
    # a temporary name planted as a symlink (the pid is predictable) is refused, not followed
    (out / f".{formats.shard_name(0)}.tmp-{os.getpid()}").symlink_to(victim)
    with pytest.raises(storage.WriteFailed, match="a symlink stands there"):
        formats.write_shard(out, 0, "objects", [])
    assert victim.read_text() == "years of work" and (out / "report.md").is_symlink()


def test_preview_refuses_to_write_through_a_symlink(small_pairs, tmp_path):
    victim = tmp_path / "thesis.txt"
    victim.write_text("years of work")
    (tmp_path / "sheets").mkdir()
    (tmp_path / "sheets" / "preview.png").symlink_to(victim)
    line = _one_line(run_cli("preview", small_pairs, "--out", tmp_path / "sheets", "--overwrite", check=False))
    assert "a symlink stands there" in line and victim.read_text() == "years of work"


def test_train_refuses_to_write_its_metrics_through_a_symlink(small_pairs, tmp_path):
    victim = tmp_path / "thesis.txt"
    victim.write_text("years of work")
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "mr.metrics.json").symlink_to(victim)
    line = _one_line(run_cli("train", "mr", "--pairs", small_pairs, "--out", tmp_path / "m", "--epochs", "1",
                             check=False))
    assert "mr.metrics.json" in line and "a symlink stands there" in line
    assert victim.read_text() == "years of work"


def test_a_fifo_as_a_manifest_and_a_model_that_is_not_onnx_give_one_line(small_pairs, tmp_path):
    (tmp_path / "f").mkdir()
    _fifo(tmp_path / "f" / formats.MANIFEST)
    assert "is a FIFO" in _refused_quickly("inspect", tmp_path / "f", "--verify")
    pytest.importorskip("onnxruntime")
    (tmp_path / "model.onnx").write_text("not a model")
    line = _refused_quickly("embed", "--pairs", small_pairs, "--recognizer", f"onnx:{tmp_path / 'model.onnx'}",
                            "--out", tmp_path / "feat")
    assert "is not an ONNX model" in line and not (tmp_path / "feat").exists()
    _fifo(tmp_path / "fifo.onnx")
    assert "is a FIFO" in _refused_quickly("embed", "--pairs", small_pairs, "--recognizer",
                                           f"onnx:{tmp_path / 'fifo.onnx'}", "--out", tmp_path / "feat")


def test_a_training_cache_is_removed_file_by_file_never_recursively(tmp_path):
    pytest.importorskip("torch")
    from occgen.train.arrays import TrainError, remove_arrays as _remove_arrays

    cache = tmp_path / "apdc-maps-x"
    cache.mkdir()
    np.save(cache / "maps.npy", np.zeros(3))
    (cache / "notes.txt").write_text("mine")
    with pytest.raises(TrainError, match="holds what occgen did not make"):
        _remove_arrays(cache)
    assert (cache / "notes.txt").read_text() == "mine" and not (cache / "maps.npy").exists()
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / "maps.npy").write_bytes(b"keep")
    (tmp_path / "linked").symlink_to(target)
    with pytest.raises(TrainError):
        _remove_arrays(tmp_path / "linked")
    assert (target / "maps.npy").read_bytes() == b"keep"
    (cache / "notes.txt").unlink()
    _remove_arrays(cache)
    assert not cache.exists()


def test_a_refused_resume_removes_not_even_a_killed_writers_temporary_file(sample_objects, tmp_path):
    out, cfg = _objects_copy(sample_objects, tmp_path)
    leftover = out / f".{formats.shard_name(0)}.tmp-999999"
    leftover.write_bytes(b"half a shard")
    proc = _extract(cfg, out, "--min-size", "60")  # another config, no --overwrite: refused
    assert proc.returncode == 1 and "made by a different run" in _one_line(proc)
    assert leftover.exists()
    _extract(cfg, out, check=True)  # the same config: resumes, and the leftover goes
    assert not leftover.exists() and not formats.verify(out)


def test_a_tsv_line_longer_than_any_face_is_refused_not_read_whole(tmp_path, monkeypatch):
    from occgen.core.errors import InputError
    from occgen.inputs.faces import tsv

    path = tmp_path / "faces.tsv"
    path.write_bytes(b"m.1\t1\turl\tpage\tf1\trect\t" + b"A" * 5000 + b"\n")
    monkeypatch.setattr(tsv, "MAX_LINE", 4096)
    with pytest.raises(InputError, match="a line of more than 4,096 bytes at byte 0"):
        tsv.TsvFaces(path)


def test_a_recordio_record_longer_than_any_face_is_refused(tmp_path, monkeypatch):
    import io

    from occgen.inputs.faces import recordio

    data = recordio.pack_record(b"x" * 5000)
    assert recordio.read_record(io.BytesIO(data)) == b"x" * 5000
    monkeypatch.setattr(recordio, "MAX_RECORD", 4096)
    with pytest.raises(recordio.RecordError, match="a record of more than 4,096 bytes"):
        recordio.read_record(io.BytesIO(data))
