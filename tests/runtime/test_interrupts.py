"""Ctrl-C during two-worker runs, and two runs on one folder at once."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from occgen import formats, storage

from conftest import ROOT, SAMPLE, run_cli, shard_bytes

#: rounds of the SIGINT loop (the acceptance run uses 50: OCCGEN_SIGINT_ROUNDS=50)
ROUNDS = int(os.environ.get("OCCGEN_SIGINT_ROUNDS", "10"))


def _stage_args(root, stage):
    if stage == "compose":
        return ["compose", "--faces", SAMPLE / "faces", "--objects", root / "objects", "--out", root / "scenes",
                "--num", 2400, "--seed", 4, "--samples-per-shard", 60, "--workers", 2]
    return ["render", "--scenes", root / "ref_scenes", "--out", root / "pairs", "--seed", 4, "--workers", 2]


def _alive_in_session(sid: int) -> list[int]:
    """Processes of session ``sid`` still running (zombies excluded)."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            pids.append(int(entry))
    return pids


@pytest.fixture(scope="module")
def reference(sample_objects, tmp_path_factory):
    root = tmp_path_factory.mktemp("interrupt_ref")
    (root / "objects").symlink_to(sample_objects)
    run_cli(*_stage_args(root, "compose"))
    (root / "scenes").rename(root / "ref_scenes")
    run_cli(*_stage_args(root, "render"))
    (root / "pairs").rename(root / "ref_pairs")
    return root


@pytest.mark.parametrize("stage", ["compose", "render"])
def test_sigint_at_random_moments_stops_cleanly_and_resumes(stage, reference, tmp_path):
    rng = np.random.default_rng(7 if stage == "compose" else 8)
    (tmp_path / "objects").symlink_to(reference / "objects")
    (tmp_path / "ref_scenes").symlink_to(reference / "ref_scenes")
    out = tmp_path / ("scenes" if stage == "compose" else "pairs")
    args = [sys.executable, "-m", "occgen.cli.main", *map(str, _stage_args(tmp_path, stage))]
    interrupted, slowest = 0, 0.0
    for k in range(ROUNDS):
        proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
        time.sleep(float(rng.uniform(0.2, 2.0 if stage == "compose" else 0.9)))
        sent = time.perf_counter()
        try:
            os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the whole process group
        except ProcessLookupError:
            pass
        try:
            _, err = proc.communicate(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            pytest.fail(f"round {k}: still running 5 s after SIGINT")
        took = time.perf_counter() - sent
        assert "Traceback" not in err, f"round {k}:\n{err}"
        assert proc.returncode in (0, 130), f"round {k}: exit {proc.returncode}\n{err}"
        if proc.returncode == 130:
            interrupted += 1
            assert "interrupted; run the same command again to resume" in err
        assert took < 5
        slowest = max(slowest, took)
        deadline = time.perf_counter() + 3
        while _alive_in_session(proc.pid) and time.perf_counter() < deadline:
            time.sleep(0.05)
        assert not _alive_in_session(proc.pid), f"round {k}: processes left behind"
        if not out.exists():  # interrupted before the run made its folder: it left nothing at all
            assert proc.returncode == 130 and not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]
            continue
        assert not [p for p in out.iterdir() if ".tmp-" in p.name and not p.name.startswith(".")]
        if (out / formats.MANIFEST).exists():
            problems = [p for p in formats.verify(out) if not p.startswith("run incomplete")
                        and "written but not recorded" not in p]
            assert not problems, f"round {k}: {problems}"
        if proc.returncode == 0 or rng.random() < 0.3:  # finished first, or now and then: start afresh
            for p in out.iterdir():
                p.unlink()
    print(f"{stage}: {interrupted} of {ROUNDS} rounds interrupted, the slowest stop took {slowest:.2f} s")
    assert interrupted >= ROUNDS // 3  # a good share of the rounds stopped it mid-run
    run_cli(*_stage_args(tmp_path, stage))  # the folder resumes to the uninterrupted bytes
    assert not formats.verify(out)
    assert shard_bytes(out) == shard_bytes(reference / ("ref_scenes" if stage == "compose" else "ref_pairs"))


def test_a_second_run_on_a_held_folder_is_refused_and_the_first_completes(reference, tmp_path):
    (tmp_path / "objects").symlink_to(reference / "objects")
    args = [sys.executable, "-m", "occgen.cli.main", *map(str, _stage_args(tmp_path, "compose"))]
    first = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lock = tmp_path / "scenes" / storage.LOCK
    deadline = time.perf_counter() + 30
    while not (lock.exists() and lock.read_text().strip()) and time.perf_counter() < deadline:
        time.sleep(0.02)
    # the same command, and a different one with --overwrite: both refused
    same = run_cli(*_stage_args(tmp_path, "compose"), check=False)
    other = run_cli(*_stage_args(tmp_path, "compose")[:-2], "--seed", 5, "--overwrite", check=False)
    for proc in (same, other):
        assert proc.returncode == 1
        assert f"is in use by another occgen run (pid {first.pid})" in proc.stderr
    _, err = first.communicate(timeout=120)
    assert first.returncode == 0, err
    assert not formats.verify(tmp_path / "scenes")
    assert shard_bytes(tmp_path / "scenes") == shard_bytes(reference / "ref_scenes")


def test_a_refused_run_touches_nothing_in_the_held_folder(sample_objects, tmp_path):
    import shutil

    out = tmp_path / "objects"
    shutil.copytree(sample_objects, out)
    cfg = formats.read_manifest(out)["config"]
    with storage.FolderLock(out):  # another run holds the folder
        before = {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in out.iterdir()}
        for extra in ([], ["--min-size", "70", "--overwrite"]):
            proc = run_cli("extract", "--annotations", cfg["annotations"], "--images", cfg["images"], "--out", out,
                           *extra, check=False)
            assert proc.returncode == 1 and f"(pid {os.getpid()})" in proc.stderr
            assert "wait for it to finish, or choose another output folder" in proc.stderr
        after = {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in out.iterdir()}
    assert after == before
