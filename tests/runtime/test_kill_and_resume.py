"""Kill and resume at ten points across the stages, and write failures."""

import os
import subprocess
import sys

import pyarrow.parquet as pq
import pytest

from occgen import formats

from conftest import ROOT, SAMPLE, run_cli, shard_bytes

TRAIN = SAMPLE / "coco" / "instances_train2017.json"
IMAGES = SAMPLE / "coco" / "images"


def _commands(root):
    """The stage commands, each reading the output of the one before it."""
    return {
        "extract": ["extract", "--annotations", TRAIN, "--images", IMAGES, "--out", root / "objects",
                    "--photos-per-shard", 2],
        "compose": ["compose", "--faces", SAMPLE / "faces", "--objects", root / "objects", "--out", root / "scenes",
                    "--num", 96, "--seed", 2, "--samples-per-shard", 24],
        "render": ["render", "--scenes", root / "scenes", "--out", root / "pairs", "--seed", 2],
        "embed": ["embed", "--pairs", root / "pairs", "--out", root / "features", "--batch-size", 16],
    }


OUTPUT = {"extract": "objects", "compose": "scenes", "render": "pairs", "embed": "features"}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    root = tmp_path_factory.mktemp("reference")
    for args in _commands(root).values():
        run_cli(*args)
    return root


# (stage, kill point): inside a shard's work, with the shard's temporary file whole, right after
# the rename (before the manifest records it), and with the manifest's temporary file whole
POINTS = [
    ("extract", "extract_photo:5"), ("extract", "shard_written:2"), ("extract", "shard_renamed:1"),
    ("extract", "manifest_written:3"),
    ("compose", "compose_sample:60"), ("compose", "shard_renamed:2"), ("compose", "manifest_written:2"),
    ("render", "render_scene:30"), ("render", "shard_written:1"), ("render", "manifest_written:1"),
    ("embed", "embed_batch:3"), ("embed", "shard_renamed:1"),
]


@pytest.mark.parametrize("stage,point", POINTS, ids=[f"{s}-{p}" for s, p in POINTS])
def test_sigkill_then_resume_gives_the_uninterrupted_bytes(stage, point, reference, tmp_path):
    if stage == "embed":
        pytest.importorskip("torch")
    commands = _commands(tmp_path)
    order = list(commands)
    for before in order[:order.index(stage)]:  # inputs, copied from the reference run
        (tmp_path / OUTPUT[before]).symlink_to(reference / OUTPUT[before])
    args = [sys.executable, "-m", "occgen.cli.main", *map(str, commands[stage])]
    env = dict(os.environ, OCCGEN_KILL_AT=point)
    killed = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True)
    assert killed.returncode == -9, killed.stderr
    out = tmp_path / OUTPUT[stage]
    for shard in out.glob("part-*.parquet"):  # nothing partial is visible
        pq.read_metadata(shard)
    if (out / "_manifest.json").exists():  # killed during the very first manifest write: none yet
        assert not formats.read_manifest(out)["complete"]
    run_cli(*commands[stage])
    assert shard_bytes(out) == shard_bytes(reference / OUTPUT[stage])
    assert formats.read_manifest(out)["counters"] == formats.read_manifest(reference / OUTPUT[stage])["counters"]
    assert not [p for p in out.iterdir() if ".tmp-" in p.name]
    assert formats.verify(out) == []


def _error_lines(proc):
    return [line for line in proc.stderr.splitlines() if line.startswith("Error")]


def test_full_disk_names_the_path_and_keeps_the_output(tmp_path, reference):
    """A file-size limit makes every larger write fail as a full disk does (EFBIG for ENOSPC)."""
    import resource

    command = _commands(tmp_path)["extract"]
    out = tmp_path / "objects"
    args = [sys.executable, "-m", "occgen.cli.main", *map(str, command)]
    killed = subprocess.run(args, cwd=ROOT, env=dict(os.environ, OCCGEN_KILL_AT="extract_photo:5"), capture_output=True)
    assert killed.returncode == -9
    before = shard_bytes(out)
    assert len(before) == 2

    def small_files():
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))

    proc = subprocess.run(args, cwd=ROOT, preexec_fn=small_files, capture_output=True, text=True)
    assert proc.returncode == 1
    errors = _error_lines(proc)
    assert len(errors) == 1 and str(out / "part-00002.parquet") in errors[0], proc.stderr
    assert shard_bytes(out) == before  # what was there stays
    assert not [p for p in out.iterdir() if ".tmp-" in p.name]
    run_cli(*command)
    assert shard_bytes(out) == shard_bytes(reference / "objects")


def test_unwritable_output_names_the_path(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    proc = run_cli("extract", "--annotations", TRAIN, "--images", IMAGES, "--out", blocker / "objects", check=False)
    errors = _error_lines(proc)
    assert proc.returncode == 1 and len(errors) == 1 and str(blocker) in errors[0]
    if os.geteuid() != 0:  # permissions do not bind root
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o500)
        proc = run_cli("extract", "--annotations", TRAIN, "--images", IMAGES, "--out", locked / "o", check=False)
        assert proc.returncode == 1 and str(locked) in _error_lines(proc)[0]
