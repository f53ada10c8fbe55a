"""occgen touches only what it wrote: overwrite and resume remove occgen's own files alone, decided
before anything is touched; an output is never an input, inside one, among its checkpoints or
above them; no write goes through a symlink; an output URL is a plain prefix."""

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from occgen import formats, storage
from occgen.core import errors
from occgen.core.errors import InputError
from occgen.runtime import output

from conftest import SAMPLE, run_cli
from support.hostile import IMAGES, TRAIN, lfw_list, objects_copy, one_line, run_extract, state

# ------------------------------------------------------------------- deletion of occgen's own only

def test_overwrite_decides_before_touching_anything(sample_objects, tmp_path):
    out, cfg = objects_copy(sample_objects, tmp_path)
    (out / "notes.txt").write_text("mine")
    before = state(out)
    proc = run_extract(cfg, out, "--min-size", "60", "--overwrite")
    assert proc.returncode == 1 and "notes.txt" in one_line(proc) and "removed nothing" in proc.stderr
    assert state(out) == before  # the manifest and shards too: nothing was removed, then refused


def test_a_folder_named_like_a_shard_is_never_removed(sample_objects, tmp_path):
    out, cfg = objects_copy(sample_objects, tmp_path)
    (out / "part-00000.parquet").unlink()
    (out / "part-00000.parquet").mkdir()
    (out / "part-00000.parquet" / "thesis.tex").write_text("years of work")
    before = state(out)
    for extra in ([], ["--overwrite"], ["--min-size", "60", "--overwrite"]):
        proc = run_extract(cfg, out, *extra)
        assert proc.returncode == 1 and "part-00000.parquet (a folder)" in one_line(proc)
        assert state(out) == before


def test_a_symlink_named_like_a_shard_is_neither_followed_nor_removed(sample_objects, tmp_path):
    out, cfg = objects_copy(sample_objects, tmp_path)
    victim = tmp_path / "victim.parquet"
    shutil.copy(out / "part-00000.parquet", victim)  # a valid shard: resume would have kept it
    (out / "part-00000.parquet").unlink()
    (out / "part-00000.parquet").symlink_to(victim)
    before, victim_bytes = state(out), victim.read_bytes()
    for extra in ([], ["--min-size", "60", "--overwrite"]):
        proc = run_extract(cfg, out, *extra)
        assert proc.returncode == 1 and "part-00000.parquet (a symlink)" in one_line(proc)
        assert state(out) == before and victim.read_bytes() == victim_bytes


def test_a_manifest_entry_naming_a_user_file_is_damage_and_removes_nothing(sample_objects, tmp_path):
    out, cfg = objects_copy(sample_objects, tmp_path)
    (out / "notes.txt").write_text("mine")
    (tmp_path / "outside.txt").write_text("also mine")
    manifest = json.loads((out / formats.MANIFEST).read_text())
    for k, name in enumerate(["notes.txt", "../outside.txt"]):
        manifest["shards"].append({"index": 50 + k, "file": name, "rows": 1, "bytes": 9, "sha256": "0" * 64})
    (out / formats.MANIFEST).write_text(json.dumps(manifest))
    before = state(out)
    for extra in ([], ["--overwrite"], ["--min-size", "60", "--overwrite"]):
        proc = run_extract(cfg, out, *extra)
        assert proc.returncode == 1 and "manifest" in one_line(proc) and "damaged" in proc.stderr
        assert state(out) == before and (tmp_path / "outside.txt").read_text() == "also mine"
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
        before = state(folder)
        manifest = output._manifest_of(folder) or {}
        names = _ShardNames(int(rng.integers(1, 6)), {e.get("file") for e in manifest.get("shards", [])
                                                      if isinstance(e, dict)})
        config = {"n": int(rng.integers(1, 3))}
        try:
            out = output.open_output(folder, EXTRACT, config, names.num_shards, overwrite=bool(rng.random() < 0.6))
            out.close()
        except errors.OccgenError:
            pass
        after = state(folder)
        for name, what in before.items():
            if not _our_files([name], names, EXTRACT) or what[0] != "file":
                assert after.get(name) == what, (round_, name)
        assert outside.read_text() == "outside"


# ------------------------------------------------------------------------ inputs are never written

def test_preview_never_writes_into_the_folder_it_shows(small_pairs, tmp_path):
    pairs = tmp_path / "pairs"
    shutil.copytree(small_pairs, pairs)
    before = state(pairs)
    line = one_line(run_cli("preview", pairs, "--out", pairs, check=False))
    assert "is the input" in line and state(pairs) == before


def test_eval_never_writes_its_report_among_its_checkpoints(small_models, tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    for p in small_models:
        shutil.copy(p, models)
    (tmp_path / "img").mkdir()
    pairs = lfw_list(tmp_path / "p.txt", [f"P{i}\t1\t2" for i in range(10)] + [f"P{i}\t1\tQ{i}\t1" for i in range(10)])
    before = state(models)
    line = one_line(run_cli("eval", "--protocol", "lfw", "--pairs", pairs, "--images", tmp_path / "img",
                             "--objects", tmp_path / "img", "--apdc", models / "apdc.pt", "--out", models,
                             check=False))
    assert "is the input" in line and state(models) == before


def test_train_never_puts_its_cache_in_an_input(small_pairs, tmp_path):
    pairs = tmp_path / "pairs"
    shutil.copytree(small_pairs, pairs)
    before = state(pairs)
    line = one_line(run_cli("train", "mr", "--pairs", pairs, "--out", tmp_path / "m", "--epochs", "1",
                             "--cache", pairs, check=False))
    assert "is the input" in line and state(pairs) == before


def test_demo_never_writes_into_an_occgen_folder(sample_objects, tmp_path):
    objects, _ = objects_copy(sample_objects, tmp_path)
    before = state(objects)
    for out in (objects, objects / "demo"):
        line = one_line(run_cli("demo", "--quick", "--out", out, check=False))
        assert "an occgen output folder" in line
    assert state(objects) == before


def test_compose_reads_the_objects_folder_only_and_keeps_the_pack_in_the_cache(sample_objects, tmp_path):
    objects, _ = objects_copy(sample_objects, tmp_path)
    for p in objects.glob(".objects-*.pack"):
        p.unlink()
    before = state(objects)
    cache = tmp_path / "cache"
    os.chmod(objects, 0o555)
    try:
        run_cli("compose", "--faces", SAMPLE / "faces", "--objects", objects, "--out", tmp_path / "s", "--num", 20,
                "--cache-dir", cache)
    finally:
        os.chmod(objects, 0o755)
    assert state(objects) == before
    packs = list(cache.glob("objects-*.pack"))
    assert len(packs) == 1
    mtime = packs[0].stat().st_mtime_ns
    run_cli("compose", "--faces", SAMPLE / "faces", "--objects", objects, "--out", tmp_path / "s2", "--num", 20,
            "--cache-dir", cache)
    assert packs[0].stat().st_mtime_ns == mtime  # shared by the later run
    assert not [p for p in (tmp_path / "s").iterdir() if p.suffix == ".pack"]


# -------------------------------------------------------------- symlinks are never written through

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
    line = one_line(run_cli("preview", small_pairs, "--out", tmp_path / "sheets", "--overwrite", check=False))
    assert "a symlink stands there" in line and victim.read_text() == "years of work"


def test_train_refuses_to_write_its_metrics_through_a_symlink(small_pairs, tmp_path):
    victim = tmp_path / "thesis.txt"
    victim.write_text("years of work")
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "mr.metrics.json").symlink_to(victim)
    line = one_line(run_cli("train", "mr", "--pairs", small_pairs, "--out", tmp_path / "m", "--epochs", "1",
                             check=False))
    assert "mr.metrics.json" in line and "a symlink stands there" in line
    assert victim.read_text() == "years of work"


def test_a_training_cache_is_removed_file_by_file_never_recursively(tmp_path):
    pytest.importorskip("torch")
    from occgen.train.arrays import TrainError
    from occgen.train.arrays import remove_arrays as _remove_arrays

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
    out, cfg = objects_copy(sample_objects, tmp_path)
    leftover = out / f".{formats.shard_name(0)}.tmp-999999"
    leftover.write_bytes(b"half a shard")
    proc = run_extract(cfg, out, "--min-size", "60")  # another config, no --overwrite: refused
    assert proc.returncode == 1 and "made by a different run" in one_line(proc)
    assert leftover.exists()
    run_extract(cfg, out, check=True)  # the same config: resumes, and the leftover goes
    assert not leftover.exists() and not formats.verify(out)


# ------------------------------------------------------ outputs apart from checkpoints, both kinds

@pytest.mark.parametrize("out,checkpoint,word", [
    ("s3://b/models", "s3://b/models/apdc.pt", "is the input"),
    ("s3://b/models/", "s3://b//models/apdc.pt", "is the input"),
    ("s3://b", "s3://b/models/apdc.pt", "contains the input"),
    ("{tmp}/models", "{tmp}/models/apdc.pt", "is the input"),
    ("{tmp}", "{tmp}/models/apdc.pt", "contains the input"),
])
def test_an_output_is_never_the_checkpoints_folder_nor_contains_it(tmp_path, out, checkpoint, word):
    out, checkpoint = out.format(tmp=tmp_path), checkpoint.format(tmp=tmp_path)
    with pytest.raises(storage.OutputConflict, match=word):
        output.check_apart_from_checkpoint(out, checkpoint)


def test_a_report_folder_inside_the_models_folder_is_allowed(tmp_path):
    output.check_apart_from_checkpoint(tmp_path / "models" / "eval", str(tmp_path / "models" / "apdc.pt"))
    output.check_apart_from_checkpoint("s3://b/models/eval", "s3://b/models/apdc.pt")


def test_eval_refuses_a_report_folder_that_contains_its_checkpoints(small_models, tmp_path):
    models = tmp_path / "work" / "models"
    models.mkdir(parents=True)
    for p in small_models:
        shutil.copy(p, models)
    (tmp_path / "img").mkdir()
    pairs = tmp_path / "p.txt"
    pairs.write_text("10\t10\n" + "".join(f"P{i}\t1\t2\n" for i in range(10)) + "".join(f"P{i}\t1\tQ{i}\t1\n" for i in range(10)))
    line = one_line(run_cli("eval", "--protocol", "lfw", "--pairs", pairs, "--images", tmp_path / "img",
                             "--objects", tmp_path / "img", "--apdc", models, "--out", tmp_path / "work", check=False))
    assert "contains the input" in line and not (tmp_path / "work" / "report.json").exists()


# ---------------------------------------------------------------------- URLs that are not prefixes

@pytest.mark.parametrize("url", ["s3://b/out?versionId=1", "s3://b/out#frag", "gs://b/a//b", "s3://b//out"])
def test_an_output_url_that_is_not_a_plain_prefix_is_refused(url):
    with pytest.raises(InputError, match="plain prefix|empty path segment"):
        output.check_apart(url, [])


def test_the_cli_refuses_a_query_in_an_output_url_in_one_line():
    proc = run_cli("extract", "--annotations", TRAIN, "--images", IMAGES, "--out", "s3://b/out?versionId=1",
                   check=False)
    assert proc.returncode != 0
    assert "plain prefix" in one_line(proc)


# ----------------------------------------------------------------------- outputs apart from inputs

def _snapshot(folder):
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture()
def inputs(tmp_path, sample_objects, small_pairs, small_features):
    """Copies of every kind of input, so that a test can see they stay as they were."""
    root = tmp_path / "in"
    shutil.copytree(IMAGES, root / "images")
    shutil.copy(TRAIN, root / "images" / "instances.json")
    shutil.copytree(SAMPLE / "faces", root / "faces")
    shutil.copytree(sample_objects, root / "objects")
    shutil.copytree(small_pairs.parent / "scenes", root / "scenes")
    shutil.copytree(small_pairs, root / "pairs")
    shutil.copytree(small_features, root / "features")
    return root


CASES = [
    # (command, the input folder that --out collides with, how)
    (["extract", "--annotations", "{root}/images/instances.json", "--images", "{root}/images"], "images", "is"),
    (["extract", "--annotations", "{root}/images/instances.json", "--images", "{root}/images"], "images", "inside"),
    (["extract", "--annotations", "{root}/images/instances.json", "--images", "{root}/images"], "", "contains"),
    (["compose", "--faces", "{root}/faces", "--objects", "{root}/objects", "--num", "5"], "faces", "inside"),
    (["compose", "--faces", "{root}/faces", "--objects", "{root}/objects", "--num", "5"], "objects", "is"),
    (["render", "--scenes", "{root}/scenes"], "scenes", "is"),
    (["render", "--scenes", "{root}/scenes"], "scenes", "inside"),
    (["embed", "--pairs", "{root}/pairs"], "pairs", "inside"),
    (["train", "apdc", "--pairs", "{root}/pairs", "--features", "{root}/features", "--epochs", "1"], "features", "is"),
    (["train", "mr", "--pairs", "{root}/pairs", "--epochs", "1"], "pairs", "inside"),
]


@pytest.mark.parametrize("overwrite", [False, True])
@pytest.mark.parametrize("args,target,how", CASES, ids=[f"{c[0][0]}{'-' + c[0][1] if c[0][0] == 'train' else ''}-"
                                                         f"{c[2]}-{c[1] or 'root'}" for c in CASES])
def test_an_output_that_is_inside_or_holds_an_input_is_refused(inputs, args, target, how, overwrite):
    root = inputs
    out = {"is": root / target, "inside": root / target / "out", "contains": root}[how]
    before = _snapshot(root)
    proc = run_cli(*[a.format(root=root) for a in args], "--out", out, *(["--overwrite"] if overwrite else []),
                   check=False)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    line = proc.stderr.strip().splitlines()[-1]
    assert {"is": "is the input", "inside": "lies inside the input", "contains": "contains the input"}[how] in line
    assert str(out) in line
    assert _snapshot(root) == before  # nothing read was touched, nothing written


def test_overwrite_and_resume_touch_only_occgens_files(sample_objects, tmp_path):
    out = tmp_path / "objects"
    shutil.copytree(sample_objects, out)
    cfg = formats.read_manifest(out)["config"]
    rows = formats.read_manifest(out)["rows"]
    stray = out / "part-00099.parquet"
    shutil.copy(out / "part-00000.parquet", stray)
    (out / "notes.txt").write_text("mine")
    problems = formats.verify(out)
    assert problems == ["part-00099.parquet: not in the manifest (not read as data; remove it, or readers that "
                        "open the whole folder will)"]
    assert formats.read_table(out).num_rows == rows  # occgen's readers go by the manifest
    proc = run_cli("inspect", out, "--verify", check=False)
    assert proc.returncode == 1 and "part-00099.parquet: not in the manifest" in proc.stdout

    args = ["extract", "--annotations", cfg["annotations"], "--images", cfg["images"], "--out", out]
    run_cli(*args)  # a resume: keeps everything, the stray file included
    assert stray.is_file() and (out / "notes.txt").read_text() == "mine"
    proc = run_cli(*args, "--min-size", "60", "--overwrite", check=False)  # a different run
    assert proc.returncode == 1 and "holds files occgen did not make" in proc.stderr
    assert "notes.txt" in proc.stderr and "part-00099.parquet" in proc.stderr
    assert stray.is_file() and (out / "notes.txt").read_text() == "mine"
    assert (out / formats.MANIFEST).exists() and not formats.verify(out)[1:]  # decided first: nothing was removed
    stray.unlink()
    (out / "notes.txt").unlink()
    run_cli(*args, "--min-size", "60", "--overwrite")
    assert not formats.verify(out)
