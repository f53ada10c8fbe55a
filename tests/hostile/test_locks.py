"""The lock cannot be turned against the user: links are never followed, a dead run's lock does not
block, a refused run leaves none, and the lock's settings and records are untrusted input."""

import json
import os
import shutil
import subprocess
import sys
import time

import pytest

from occgen import formats, storage
from occgen.core.errors import ConfigError

from conftest import run_cli
from support.hostile import IMAGES, TRAIN, objects_copy, one_line, run_extract

# ---------------------------------------------------------------------------------------- the lock

@pytest.mark.parametrize("plant,refusal", [("symlink", "is a symlink"), ("hard link", "not a lock file occgen made")])
def test_a_lock_planted_as_a_link_to_a_user_file_is_never_followed_nor_truncated(sample_objects, tmp_path,
                                                                                   plant, refusal):
    out, cfg = objects_copy(sample_objects, tmp_path)
    victim = tmp_path / "thesis.txt"
    victim.write_text("years of work")
    (out / storage.LOCK).unlink(missing_ok=True)
    if plant == "symlink":
        (out / storage.LOCK).symlink_to(victim)
    else:
        os.link(victim, out / storage.LOCK)
    proc = run_extract(cfg, out)
    assert proc.returncode == 1 and refusal in one_line(proc)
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
    assert proc.returncode == 1 and "holds no occgen manifest" in one_line(proc)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_a_lock_left_by_a_dead_run_does_not_block_and_says_whose_it_was(sample_objects, tmp_path):
    out, cfg = objects_copy(sample_objects, tmp_path)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    record = json.dumps({"state": "held", "pid": dead.pid, "host": "node7", "started": "2026-01-01T00:00:00Z",
                         "command": "occgen extract (killed)"})
    (out / storage.LOCK).write_text(record.ljust(storage.FolderLock.RECORD - 1) + "\n")
    proc = run_extract(cfg, out, check=True)
    assert f"(pid {dead.pid}) on node7 since 2026-01-01T00:00:00Z" in proc.stderr
    assert "ended without releasing it" in proc.stderr
    assert json.loads((out / storage.LOCK).read_text())["state"] == "free"
    assert run_extract(cfg, out, check=True).stderr.count("without releasing") == 0  # released cleanly this time


# ----------------------------------------------------------------- the lock's settings and records

@pytest.mark.parametrize("value", ["0", "-5", "0.5", "inf", "1e400", "nan", "NaN", "ten", "1e9"])
def test_a_lock_ttl_out_of_its_range_is_refused_in_one_line_where_a_lock_is_made(value, monkeypatch):
    monkeypatch.setenv("OCCGEN_LOCK_TTL", value)
    with pytest.raises(ConfigError, match=r"OCCGEN_LOCK_TTL: must be a number of seconds from 1 to 604800"):
        storage.lock_ttl()
    with pytest.raises(ConfigError):
        storage.ObjectLock("s3://bucket/prefix")  # refused before any request


@pytest.mark.parametrize("value", ["1", "600", "86400.5"])
def test_a_lock_ttl_in_its_range_is_taken(value, monkeypatch):
    monkeypatch.setenv("OCCGEN_LOCK_TTL", value)
    assert storage.lock_ttl() == float(value)


def test_a_bad_lock_ttl_leaves_a_local_run_alone(tmp_path):
    """Only a run that takes an object lock reads the setting: not at import, not a local run."""
    proc = run_cli("extract", "--annotations", TRAIN, "--images", IMAGES, "--out", tmp_path / "objects",
                   env=dict(os.environ, OCCGEN_LOCK_TTL="nan", OCCGEN_PROGRESS="none"))
    assert "Traceback" not in proc.stderr
    assert formats.read_manifest(tmp_path / "objects")["complete"]


@pytest.mark.parametrize("field,value", [
    ("host", "evil\n\x1b[31mred\x1b[0m\r\nsecond line"),
    ("started", "\x1b]0;title\x07" + "x" * 5000),
    ("command", "occgen\u2028compose\u0085\x00"),
    ("pid", "12\n34"),
    ("pid", 10 ** 30),
])
def test_a_lock_records_fields_are_untrusted_text_printed_on_one_escaped_line(field, value):
    record = {"pid": 7, "host": "h", "started": "2026-01-01T00:00:00Z", "command": "occgen x", field: value}
    text = storage.lock._describe(record)
    assert "\n" not in text and "\r" not in text and "\x1b" not in text and "\x07" not in text
    assert all(c.isprintable() for c in text), repr(text)
    assert len(text) < 400
    if field == "pid":
        assert "(pid unknown)" in text


@pytest.mark.parametrize("expires", [1e300, float("inf"), float("nan"), "soon", True, -5, None])
def test_a_lock_expiry_that_occgen_could_not_have_written_reads_as_expired(expires):
    assert storage.lock._lock_expiry({"expires": expires}) == 0.0


def test_a_plausible_lock_expiry_is_kept():
    soon = time.time() + 100
    assert storage.lock._lock_expiry({"expires": soon}) == soon


def test_a_lock_the_store_cannot_read_is_never_taken_for_expired_or_for_another_runs(tmp_path, monkeypatch):
    """A store that fails to answer (a reset connection, a timeout) while a lock is held: another
    run is refused in one line rather than taking the lock over, the holder's renewal says the
    store failed rather than "taken over", and the holder's release leaves the lock to expire."""
    from occgen.storage import LocalFolder, ObjectLock, StorageError

    held = ObjectLock(LocalFolder(tmp_path), ttl=60).acquire()

    def unanswered(self, name, kind="shard"):
        raise StorageError(f"{self.where(name)}: cannot read (connection reset by peer)")

    monkeypatch.setattr(LocalFolder, "read", unanswered)
    with pytest.raises(StorageError, match="cannot read"):
        ObjectLock(LocalFolder(tmp_path), ttl=60).acquire()
    with pytest.raises(StorageError, match="cannot read"):
        held.refresh()
    held.release()
    monkeypatch.undo()
    assert json.loads((tmp_path / ".occgen.lock").read_text())["token"] == held.token  # never replaced


def test_a_local_lock_file_with_a_hostile_owner_gives_a_clean_warning(sample_objects, tmp_path):
    out = tmp_path / "objects"
    shutil.copytree(sample_objects, out)
    record = json.dumps({"state": "held", "pid": 999999, "host": "a\nb\x1b[2J", "started": "t", "command": "c"})
    (out / storage.LOCK).write_text(record.ljust(511) + "\n")
    proc = run_cli("extract", "--annotations", TRAIN, "--images", IMAGES, "--out", out,
                   env=dict(os.environ, OCCGEN_PROGRESS="none"))
    assert "\x1b" not in proc.stderr and "a\\nb\\x1b[2J" in proc.stderr
