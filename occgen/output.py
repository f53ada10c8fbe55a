"""An output folder opened for one run: its lock, the check that it is apart from the inputs,
what of it is occgen's own, resume, and the manifest kept as shards finish.

One run at a time writes a folder: :class:`FolderLock` takes ``.occgen.lock`` with
``fcntl.flock`` before anything in the folder is touched, and the kernel releases it when the
process ends, however it ends.  :func:`open_output` then resumes (same table and config: every
shard that matches its manifest entry is kept), starts fresh (an empty folder), or refuses;
``overwrite`` removes occgen's own files only (its manifest, the shards its manifest or its naming
accounts for, object packs and temporary files), never anything else.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import __version__
from . import schema as schemas
from .store import (LEGACY_MANIFEST, LOCK, MANIFEST, OutputConflict, OutputLocked, WriteFailed, _TMP_MARK,
                    _atomic_write_bytes, _flush_to_disk, add_counters, file_sha256, shard_name)


@dataclass
class Output:
    """An output folder opened for one run of a stage."""

    path: Path
    table: str
    job: dict
    num_shards: int
    shards: dict[int, dict] = field(default_factory=dict)
    lock: "FolderLock | None" = None

    def close(self) -> None:
        """Release the folder's lock (the kernel does it too, should the process die)."""
        if self.lock is not None:
            self.lock.release()
            self.lock = None

    @property
    def done(self) -> set[int]:
        return set(self.shards)

    def record(self, entry: dict, counters: dict) -> None:
        """Record a finished shard and rewrite the manifest.

        When it is the last one, every shard is flushed to disk before the manifest says the run
        is complete.  Shards are not flushed one by one (waiting for the disk after each shard
        slows the workers: docs/PERFORMANCE.md); a shard lost to a power cut before that is found
        by its size and sha256 when the run is resumed, and made again.
        """
        entry = dict(entry, counters=counters)
        self.shards[entry["index"]] = entry
        if self.complete:
            for e in self.shards.values():
                _flush_to_disk(self.path / e["file"])
            _flush_to_disk(self.path)  # the renames
        self._write_manifest()

    def counters(self) -> dict:
        total: dict = {}
        for index in sorted(self.shards):
            add_counters(total, self.shards[index]["counters"])
        return total

    @property
    def complete(self) -> bool:
        return len(self.shards) == self.num_shards

    def manifest(self) -> dict:
        entries = [self.shards[i] for i in sorted(self.shards)]
        return {
            "table": self.table,
            "schema_version": schemas.load(self.table).version,
            "occgen_version": __version__,
            "command": self.job.get("command"),
            "config": self.job["config"],
            "seed": self.job.get("seed"),
            "num_shards": self.num_shards,
            "complete": self.complete,
            "rows": sum(e["rows"] for e in entries),
            "bytes": sum(e["bytes"] for e in entries),
            "counters": self.counters(),
            "updated": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "shards": entries,
        }

    def _write_manifest(self) -> None:
        text = json.dumps(self.manifest(), indent=2, sort_keys=False) + "\n"
        _atomic_write_bytes(self.path / MANIFEST, text.encode())


class FolderLock:
    """An exclusive lock on a folder (``fcntl.flock`` on its ``.occgen.lock``), so that one run at
    a time writes there.  The kernel releases it when the process ends, however it ends; the lock
    file itself stays (hidden, and harmless)."""

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        self._fd: int | None = None

    def acquire(self) -> "FolderLock":
        if self.folder.exists() and not self.folder.is_dir():
            raise OutputConflict(f"{self.folder} exists and is not a folder")
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / LOCK
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise WriteFailed(path, e) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip()
            os.close(fd)
            raise OutputLocked(f"{self.folder} is in use by another occgen run"
                               + (f" (pid {holder})" if holder else "")
                               + "; wait for it to finish, or choose another output folder") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "FolderLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def check_apart(out: str | os.PathLike, inputs) -> None:
    """Refuse an output folder that is one of ``inputs``, lies inside one, or contains one: a run
    (with ``overwrite`` or not) must never touch what it reads."""
    o = Path(out).resolve()
    given = [g for g in inputs if g is not None and g != ""]
    resolved = [(g, Path(g).resolve()) for g in given]
    for g, i in resolved:
        if o == i:
            raise OutputConflict(f"the output folder {out} is the input {g}; choose another output folder")
    for g, i in resolved:
        if i in o.parents:
            raise OutputConflict(f"the output folder {out} lies inside the input {g}; choose a folder outside it")
    for g, i in resolved:
        if o in i.parents:
            raise OutputConflict(f"the output folder {out} contains the input {g}; choose a folder that does not")


def _base_of_temporary(name: str) -> str | None:
    """The name a temporary file stands for (``.part-00001.parquet.tmp-123`` -> ``part-00001.parquet``),
    or None when ``name`` is not one of ours."""
    if _TMP_MARK not in name:
        return None
    base = name[:name.index(_TMP_MARK)]
    return base[1:] if base.startswith(".") else base


#: extract's plan file: the shards' photos and annotations, one pickled list a shard, while a run
#: with worker processes is under way
EXTRACT_PLAN = "_extract-plan.pickles"


def _our_files(names: list[str], shard_files: set[str]) -> list[str]:
    """The files among ``names`` that occgen made: its manifest, the shards its manifest or the
    run's own naming accounts for (``shard_files``), object packs, extract's plan file and temporary
    files of those."""
    def ours(name: str) -> bool:
        return name in (MANIFEST, LEGACY_MANIFEST, EXTRACT_PLAN) or name in shard_files or \
            (name.startswith((".objects-", "_objects-")) and name.endswith(".pack"))

    return [n for n in names if ours(n) or (_base_of_temporary(n) is not None and ours(_base_of_temporary(n)))]


def open_output(path: str | os.PathLike, table: str, config: dict, num_shards: int,
                command: str | None = None, seed: int | None = None,
                overwrite: bool = False) -> Output:
    """Open ``path`` for a run of ``table`` with ``config``, resuming when the config matches.

    The folder's lock is taken first (:class:`OutputLocked` when another run holds it) and held
    until :meth:`Output.close`.  Then:

    * empty or missing folder: start fresh;
    * a manifest with the same table and config: keep every shard whose file matches its manifest
      entry (size and sha256), redo the rest;
    * anything else: refuse with :class:`OutputConflict`, unless ``overwrite`` is set, in which case
      occgen's own files in the folder are removed first (never anything else).
    """
    path = Path(path)
    lock = FolderLock(path).acquire()
    try:
        out = _open_locked(path, table, config, num_shards, command, seed, overwrite)
    except BaseException:
        lock.release()
        raise
    out.lock = lock
    return out


def _open_locked(path: Path, table: str, config: dict, num_shards: int, command, seed, overwrite) -> Output:
    config = json.loads(json.dumps(config))  # normalise tuples etc. as the manifest stores them
    job = {"command": command or " ".join(["occgen"] + sys.argv[1:]), "config": config, "seed": seed}
    out = Output(path=path, table=table, job=job, num_shards=num_shards)
    names = lambda: sorted(p.name for p in path.iterdir() if p.name != LOCK)  # noqa: E731
    old = _manifest_of(path)
    shard_files = {shard_name(i) for i in range(num_shards)} | \
        {e.get("file") for e in (old or {}).get("shards", []) if isinstance(e, dict)}

    if overwrite:
        for name in _our_files(names(), shard_files):
            p = path / name
            shutil.rmtree(p) if p.is_dir() else p.unlink()
        old = None
    for name in names():  # leftovers of a killed writer are never valid
        if _base_of_temporary(name) is not None and _our_files([name], shard_files):
            (path / name).unlink()
    existing = names()

    if not existing:
        out._write_manifest()
        return out
    if MANIFEST not in existing and LEGACY_MANIFEST not in existing:
        foreign = [n for n in existing if not _our_files([n], shard_files)]
        listed = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        if overwrite:
            raise OutputConflict(f"{path} holds files occgen did not make ({listed}); occgen never removes "
                                 "those: move them, or choose another folder")
        raise OutputConflict(f"{path} is not empty and holds no occgen manifest ({listed}); "
                             "choose an empty folder or pass --overwrite")
    if old is None:
        raise OutputConflict(f"the manifest in {path} is unreadable; pass --overwrite to start again")
    if old.get("table") != table or old.get("config") != config:
        diff = _config_diff(old.get("config") or {}, config) if old.get("table") == table else \
            f"it holds table {old.get('table')!r}"
        raise OutputConflict(f"{path} was made by a different run ({diff}); "
                             "pass --overwrite to replace it, or choose another folder")
    for entry in old.get("shards", []):
        shard = path / entry["file"]
        if shard.is_file() and shard.stat().st_size == entry["bytes"] and file_sha256(shard) == entry["sha256"] \
                and entry["index"] < num_shards:
            out.shards[entry["index"]] = entry
    out._write_manifest()
    (path / LEGACY_MANIFEST).unlink(missing_ok=True)  # the folder now has its manifest under the new name
    return out


def _manifest_of(path: Path) -> dict | None:
    """The folder's manifest (under its current or its old name), or None when it has none or it
    does not parse."""
    for name in (MANIFEST, LEGACY_MANIFEST):
        p = path / name
        if p.is_file():
            try:
                data = json.loads(p.read_text())
            except (OSError, ValueError):
                return None
            return data if isinstance(data, dict) else None
    return None


def _config_diff(old: dict, new: dict) -> str:
    keys = sorted(set(old) | set(new))
    changed = [k for k in keys if old.get(k) != new.get(k)]
    parts = [f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in changed[:3]]
    return "config differs: " + "; ".join(parts) if parts else "config differs"

