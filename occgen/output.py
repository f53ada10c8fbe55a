"""An output folder opened for one run: its lock, the check that it is apart from the inputs,
what of it is occgen's own, resume, and the manifest kept as shards finish.

One run at a time writes a folder: :class:`FolderLock` takes ``.occgen.lock`` with
``fcntl.flock`` before anything in the folder is touched, and the kernel releases it when the
process ends, however it ends.  :func:`open_output` then resumes (same table and config: every
shard that matches its manifest entry is kept), starts fresh (an empty folder), or refuses;
``overwrite`` removes occgen's own files only: regular files directly in the folder under its own
names (its manifest, the shards its manifest or its naming accounts for, old object packs,
temporary files), never anything else, never recursively, and only once the whole folder has been
surveyed (:func:`survey`) and found to hold nothing foreign.
"""

from __future__ import annotations

import errno
import fcntl
import json
import math
import os
import re
import socket
import stat
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from . import __version__
from . import schema as schemas, stopping, storage, userfiles
from .card import NAMES as CARD_NAMES
from .errors import InputError, OccgenError, OccgenWarning, printable
from .store import (_SHARD_NAME, _TMP_MARK, LEGACY_MANIFEST, LOCK, MANIFEST, OutputConflict, OutputLocked,
                    WriteFailed, add_counters, entry_problem, shard_name)


@dataclass
class Output:
    """An output folder opened for one run of a stage."""

    path: Path | str
    table: str
    job: dict
    num_shards: int
    shards: dict[int, dict] = field(default_factory=dict)
    lock: "FolderLock | ObjectLock | None" = None

    @property
    def folder(self) -> storage.Folder:
        return storage.folder(self.path)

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
        if self.lock is not None:
            self.lock.refresh()
        if self.complete:
            self.folder.sync(e["file"] for e in self.shards.values())
            self.write_card()
        self._write_manifest()

    def write_card(self) -> None:
        """Write the folder's dataset card (:mod:`occgen.card`), before the manifest that ends the run."""
        from . import card

        for name, data in card.files(self.manifest()).items():
            self.folder.put(name, data, point=None)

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
        self.folder.put(MANIFEST, text.encode())


class FolderLock:
    """An exclusive lock on a folder (``fcntl.flock`` on its ``.occgen.lock``), so that one run at
    a time writes there.  The kernel releases it when the process ends, however it ends.

    The lock file is opened without following a symlink (``O_NOFOLLOW``) and must be a regular
    file with no other name (one hard link); it is never truncated: its owner (pid, host, start,
    command) is written over its first bytes as one fixed-width line, and marked free on release.
    A lock file whose owner died without releasing it does not block a later run, which warns
    whose it was.  When the block raises, what the lock itself created (the lock file, the folder
    if it was made empty) is removed: a refused run leaves nothing behind.
    """

    RECORD = 512  # bytes of the owner line (padded), written in place

    def __init__(self, folder: str | os.PathLike):
        if storage.is_url(folder):
            raise InputError(f"{folder} is a URL; this command writes a local folder only "
                             "(docs/pipeline.md#object-storage lists those that take URLs)")
        self.folder = Path(os.path.realpath(folder))  # a symlinked folder is the folder it names
        self._fd: int | None = None
        self._made_folder: Path | None = None
        self._made_file = False

    def acquire(self) -> "FolderLock":
        if self.folder.exists() and not self.folder.is_dir():
            raise OutputConflict(f"{self.folder} exists and is not a folder")
        if not self.folder.exists():
            self._made_folder = self.folder
            while not self._made_folder.parent.exists():  # the topmost folder this lock makes
                self._made_folder = self._made_folder.parent
            try:
                self.folder.mkdir(parents=True)
            except FileExistsError:
                self._made_folder = None
            except OSError as e:
                raise WriteFailed(self.folder, e) from None
        path = self.folder / LOCK
        flags = os.O_RDWR | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0) | os.O_NONBLOCK
        try:
            try:
                fd = os.open(path, flags | os.O_CREAT | os.O_EXCL, 0o644)
                self._made_file = True
            except FileExistsError:
                fd = os.open(path, flags)
        except OSError as e:
            self._discard()
            if e.errno == errno.ELOOP:
                raise OutputConflict(f"{path} is a symlink; occgen never follows one for its lock: "
                                     "remove it (it is not occgen's)") from None
            raise WriteFailed(path, e) from None
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1 or st.st_size > 4 * self.RECORD:
            os.close(fd)
            self._discard()
            raise OutputConflict(f"{path} is not a lock file occgen made (a special file, a second name of "
                                 "another file, or too large); occgen leaves it alone: remove it by hand")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _owner(fd)
            os.close(fd)
            raise OutputLocked(f"{self.folder} is in use by another occgen run"
                               + (f" {holder}" if holder else "")
                               + "; wait for it to finish, or choose another output folder") from None
        self._fd = fd
        try:  # from here on, a Ctrl-C releases the lock properly: no record says "held" for a live run
            os.set_blocking(fd, True)
            previous = _owner_record(fd)
            if previous.get("state") == "held" and previous.get("pid") != os.getpid():
                warnings.warn(f"{self.folder}: the run that held it last {_describe(previous)} ended without "
                              "releasing it; going on", OccgenWarning, stacklevel=2)
            self._write_record({"state": "held", "pid": os.getpid(), "host": socket.gethostname(),
                                "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                                "command": " ".join(["occgen"] + sys.argv[1:])[:200]})
        except BaseException:
            self.release(failed=True)
            raise
        return self

    def _write_record(self, record: dict) -> None:
        line = json.dumps(record, ensure_ascii=True)[:self.RECORD - 1]
        os.pwrite(self._fd, (line + " " * (self.RECORD - 1 - len(line)) + "\n").encode(), 0)

    def release(self, failed: bool = False) -> None:
        """Unlock; with ``failed`` (the run was refused or stopped), remove the lock file where this
        lock created it, and the folders it created where they are empty."""
        if self._fd is not None:
            try:
                self._write_record({"state": "free", "pid": os.getpid()})
            except OSError:
                pass
            if failed:
                self._discard()
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def _discard(self) -> None:
        if self._made_file:
            (self.folder / LOCK).unlink(missing_ok=True)
            self._made_file = False
        if self._made_folder is not None:
            folder = self.folder
            while True:  # from the run's folder up to the topmost one this lock made, while empty
                try:
                    folder.rmdir()
                except OSError:
                    break
                if folder == self._made_folder:
                    break
                folder = folder.parent
            self._made_folder = None

    def refresh(self) -> None:
        """Nothing to renew: the kernel holds this lock for as long as the process lives."""

    def __enter__(self) -> "FolderLock":
        return self.acquire()

    def __exit__(self, kind, *exc) -> None:
        self.release(failed=kind is not None)


def _owner_record(fd: int) -> dict:
    try:
        record = json.loads(os.pread(fd, FolderLock.RECORD, 0).decode("ascii", "replace").strip() or "{}")
    except (ValueError, RecursionError):
        return {}
    return record if isinstance(record, dict) else {}


def _describe(record: dict) -> str:
    """``(pid N) on HOST since T, running 'occgen ...'``, as far as the record says.  Every field
    is the lock file's or object's data, so untrusted: a pid that is not a plain integer is
    unknown, and text is bounded and escaped (:func:`printable`)."""
    pid = record.get("pid")
    pid = pid if isinstance(pid, int) and not isinstance(pid, bool) and 0 <= pid < 2 ** 31 else None
    text = f"(pid {pid if pid is not None else 'unknown'})"
    if record.get("host"):
        text += f" on {printable(record['host'], 80)}"
    if record.get("started"):
        text += f" since {printable(record['started'], 40)}"
    if record.get("command"):
        text += f", running '{printable(record['command'], 120)}'"
    return text


def _owner(fd: int) -> str:
    record = _owner_record(fd)
    return _describe(record) if record.get("pid") else ""


#: how long an object-store lock holds without being renewed (seconds), by default; a run renews it
#: each time it records a shard and at least every third of this, from a thread
LOCK_TTL = 600.0
#: the range ``OCCGEN_LOCK_TTL`` may take (seconds): long enough to be renewed at least once
#: between two requests, short enough that a dead writer's prefix frees within a week
LOCK_TTL_RANGE = (1.0, 7 * 24 * 3600.0)


def lock_ttl() -> float:
    """``OCCGEN_LOCK_TTL`` (seconds), checked: a finite number in :data:`LOCK_TTL_RANGE`, else one
    :class:`~occgen.errors.ConfigError` line.  Read where an object lock is made, never at import,
    so that a bad value touches only the runs that take such a lock."""
    return stopping.seconds("OCCGEN_LOCK_TTL", LOCK_TTL, *LOCK_TTL_RANGE)


def _lock_expiry(record: dict) -> float:
    """When a lock record read from storage expires (seconds since the epoch), as trusted as
    occgen can make it: a value that is not a finite number, or later than any lock occgen makes
    could reach (now plus the longest TTL), is a record occgen did not write, and reads as
    expired (0)."""
    expires = record.get("expires")
    if isinstance(expires, bool) or not isinstance(expires, (int, float)):
        return 0.0
    if not math.isfinite(expires) or not 0 <= expires <= time.time() + LOCK_TTL_RANGE[1] + 60:
        return 0.0
    return float(expires)


class ObjectLock:
    """One writer per output prefix in an object store: the object ``.occgen.lock``, created with a
    conditional write (``If-None-Match: *``), so that of two runs that try at once exactly one
    succeeds.  It records its owner (a random token, pid, host, start, command) and an expiry, which
    the run pushes forward while it works (each recorded shard, and a thread every ``LOCK_TTL / 3``).

    A run that finds the lock held by another, unexpired, is refused in one line naming the owner.
    A run that died holding it (SIGKILL, a lost node) leaves the object behind: the prefix stays
    locked until the expiry passes (``OCCGEN_LOCK_TTL`` seconds, 600 by default, after its last
    renewal); then the next run takes it over, warning whose it was.  Deleting ``.occgen.lock`` by
    hand frees the prefix at once, for whoever knows its writer is gone.

    A takeover, and every renewal, is a compare-and-swap where the store has one (S3's
    ``If-Match`` with the ETag of the lock as read): of two runs that take over one expired lock,
    exactly one wins, and the other is refused.  On a store without it (here: every store but S3)
    a takeover is a delete and a conditional create, as the run warns in one line: two runs that
    find the same expired lock at the same moment can both take it in turn; the first then finds
    the other's token at its next renewal, before it records anything, and stops
    (:class:`OutputLocked`); a shard it uploaded before that has the bytes the other run writes too.
    """

    def __init__(self, location: str, ttl: float | None = None):
        self.folder = storage.folder(location)
        self.ttl = lock_ttl() if ttl is None else ttl
        self.token = os.urandom(12).hex()
        self.record: dict | None = None
        self._stop = None
        import threading

        self._guard = threading.Lock()  # a renewal never writes the lock back after its release

    def _body(self) -> bytes:
        self.record["expires"] = time.time() + self.ttl
        return (json.dumps(self.record, sort_keys=True) + "\n").encode()

    def acquire(self) -> "ObjectLock":
        if isinstance(self.folder, storage.RemoteFolder):
            self.folder.check_bucket()
        self.record = {"state": "held", "token": self.token, "pid": os.getpid(), "host": socket.gethostname(),
                       "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                       "command": " ".join(["occgen"] + sys.argv[1:])[:200]}
        for _ in range(3):
            if self.folder.create(LOCK, self._body()):
                self._start_renewing()
                return self
            holder, version = self._holder()
            if holder is None:  # gone between the two calls, or unreadable: try again
                continue
            expires = _lock_expiry(holder)
            if expires > time.time():
                raise OutputLocked(f"{self.folder.location} is in use by another occgen run {_describe(holder)}, "
                                   f"its lock held until {time.strftime('%H:%M:%SZ', time.gmtime(expires))}; "
                                   "wait for it to finish, or choose another output prefix")
            warnings.warn(f"{self.folder.location}: the run that held it last {_describe(holder)} let its lock "
                          "expire without releasing it; taking it over", OccgenWarning, stacklevel=2)
            if self.folder.swaps and version:
                if self.folder.replace_if(LOCK, self._body(), version):  # exactly one taker wins
                    self._start_renewing()
                    return self
                continue  # another run took it first: its lock is read on the next round
            warnings.warn(f"{self.folder.location}: this store has no compare-and-swap here, so the takeover is a "
                          "delete and a conditional create (docs/pipeline.md#object-storage)", OccgenWarning,
                          stacklevel=2)
            self.folder.delete([LOCK])
        raise OutputLocked(f"{self.folder.location}: could not take its lock (another run is taking it at the same "
                           "time); try again")

    def _holder(self) -> tuple[dict | None, str | None]:
        """The lock's record as read from the store (untrusted data) and its version; (None, None)
        when it is gone, a record reading as expired when it is not one occgen wrote."""
        try:
            if self.folder.swaps:
                data, version = self.folder.read_versioned(LOCK, "manifest")
            else:
                data, version = self.folder.read(LOCK, "manifest"), None
            record = userfiles.parse_json(data, self.folder.where(LOCK))
        except (OccgenError, ValueError):
            if LOCK not in {e.name for e in self.folder.list()}:
                return None, None
            return {"expires": 0}, None
        if not isinstance(record, dict):
            return {"expires": 0}, version
        return record, version

    def _start_renewing(self) -> None:
        import threading

        self._stop = threading.Event()

        def renew():
            while not self._stop.wait(self.ttl / 3):
                try:
                    self.refresh()
                except OccgenError:
                    pass  # the next record's refresh reports it

        threading.Thread(target=renew, name="occgen-lock", daemon=True).start()

    def refresh(self) -> None:
        """Push the expiry forward; refused when another run has taken the lock since (checked by
        compare-and-swap where the store has one)."""
        with self._guard:
            if self.record is None:
                return
            holder, version = self._holder()
            if holder is None or holder.get("token") != self.token:
                raise OutputLocked(f"{self.folder.location}: this run's lock was taken over by another run "
                                   f"{_describe(holder or {})}; stopping")
            if self.folder.swaps and version:
                if not self.folder.replace_if(LOCK, self._body(), version):
                    raise OutputLocked(f"{self.folder.location}: this run's lock was taken over by another run "
                                       "as it was renewed; stopping")
            else:
                self.folder.put(LOCK, self._body(), point=None)

    def release(self, failed: bool = False) -> None:
        if self._stop is not None:
            self._stop.set()
        with self._guard:
            if self.record is not None:
                holder, _ = self._holder()
                if holder is not None and holder.get("token") == self.token:
                    self.folder.delete([LOCK])
                self.record = None

    def __enter__(self) -> "ObjectLock":
        return self.acquire()

    def __exit__(self, kind, *exc) -> None:
        self.release(failed=kind is not None)


def lock_for(path) -> "FolderLock | ObjectLock":
    """The lock of an output location: :class:`FolderLock` on a local disk, :class:`ObjectLock` in a store."""
    return ObjectLock(path) if storage.is_url(path) else FolderLock(path)


def check_apart(out: str | os.PathLike, inputs) -> None:
    """Refuse an output folder that is one of ``inputs``, lies inside one, or contains one: a run
    (with ``overwrite`` or not) must never touch what it reads."""
    if not isinstance(out, (str, os.PathLike)) or not os.fspath(out).strip():
        raise InputError(f"the output must be a folder path or a URL, not {out!r}")
    storage.check_prefix(out)
    given = [g for g in inputs if g is not None and g != ""]
    words = {"same": "is the input {g}; choose another output folder",
             "inside": "lies inside the input {g}; choose a folder outside it",
             "contains": "contains the input {g}; choose a folder that does not"}
    for relation in ("same", "inside", "contains"):
        for g in given:
            if storage.same_or_inside(out, g) == relation:
                raise OutputConflict(f"the output folder {out} " + words[relation].format(g=g))


def check_apart_from_checkpoint(out: str | os.PathLike, checkpoint: str) -> None:
    """Refuse an output folder that is the folder (or prefix) of ``checkpoint``, or contains it,
    in a local folder and in a bucket alike.  A folder inside it is allowed: a report folder inside
    the models' folder (as the demo writes) never touches a checkpoint, since a run writes and
    removes only its own files in its own folder."""
    folder, name = storage.split(checkpoint)
    relation = storage.same_or_inside(out, folder)
    if relation == "same":
        raise OutputConflict(f"the output folder {out} is the input {folder} (the folder of {name}); "
                             "choose another output folder")
    if relation == "contains":
        raise OutputConflict(f"the output folder {out} contains the input {folder} (the folder of {name}); "
                             "choose a folder that does not")


def _base_of_temporary(name: str) -> str | None:
    """The name a temporary file stands for (``.part-00001.parquet.tmp-123`` -> ``part-00001.parquet``),
    or None when ``name`` is not one of ours."""
    if _TMP_MARK not in name:
        return None
    base, _, pid = name.rpartition(_TMP_MARK)
    if not pid.isdigit():
        return None
    return base[1:] if base.startswith(".") else base


#: extract's plan file: the shards' photos and annotations, one pickled list a shard, while a run
#: with worker processes is under way
EXTRACT_PLAN = "_extract-plan.pickles"
_PACK_NAME = re.compile(r"[._]objects-[A-Za-z0-9_-]{1,64}\.pack")


def _our_files(names: list[str], shard_files: set[str]) -> list[str]:
    """The names among ``names`` that occgen's own naming accounts for: its manifest, the shards of
    this run or of its manifest (``shard_files``), object packs, extract's plan file and temporary
    files of those.  (A name alone is not enough to remove a file: see :func:`survey`.)"""
    def ours(name: str) -> bool:
        return name in (MANIFEST, LEGACY_MANIFEST, EXTRACT_PLAN, *CARD_NAMES) or name in shard_files or \
            _PACK_NAME.fullmatch(name) is not None

    return [n for n in names if ours(n) or (_base_of_temporary(n) is not None and ours(_base_of_temporary(n)))]


class _ShardNames:
    """The shard names of a run of ``num_shards`` shards, and those a manifest lists: a test of a
    name, never a list of them (a run may plan many shards)."""

    def __init__(self, num_shards: int, listed: set[str]):
        self.num_shards, self.listed = num_shards, listed

    def __contains__(self, name: str) -> bool:
        match = _SHARD_NAME.fullmatch(name)
        return name in self.listed or (match is not None and int(match.group(1)) < self.num_shards)


@dataclass
class Survey:
    """What an output folder holds, sorted before anything in it is touched."""

    ours: list[str]      # regular files, directly in the folder, under occgen's own names
    foreign: list[str]   # anything else (but the lock): other names, and folders or symlinks under ours
    unsafe: list[str]    # occgen's own names on something that is not a regular file: never touched


def survey(entries: list[storage.Entry], shard_files: set[str]) -> Survey:
    """Sort a folder's entries (:meth:`occgen.storage.Folder.list`) into :class:`Survey`'s classes."""
    ours, foreign, unsafe = [], [], []
    for e in entries:
        if e.name == LOCK:
            continue
        if not _our_files([e.name], shard_files):
            foreign.append(e.name)
        elif e.kind == "file":
            ours.append(e.name)
        else:
            kind = {"symlink": "a symlink", "folder": "a folder"}.get(e.kind, "not a regular file")
            unsafe.append(f"{e.name} ({kind})")
            foreign.append(e.name)
    return Survey(ours, foreign, unsafe)


def _listed(names: list[str]) -> str:
    return ", ".join(names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")


def manifest_damage(manifest: dict, where) -> list[str]:
    """What in ``manifest`` (a parsed ``_manifest.json``) cannot be occgen's: each shard entry that
    :func:`occgen.store.entry_problem` refuses."""
    shards = manifest.get("shards", [])
    if not isinstance(shards, list):
        return [f"{where}: 'shards' is not a list"]
    return [f"{where}: shard entry {k} {why}" for k, entry in enumerate(shards) if (why := entry_problem(entry))]


def open_output(path: str | os.PathLike, table: str, config: dict, num_shards: int,
                command: str | None = None, seed: int | None = None,
                overwrite: bool = False) -> Output:
    """Open ``path`` for a run of ``table`` with ``config``, resuming when the config matches.

    The folder's lock is taken first (:class:`OutputLocked` when another run holds it) and held
    until :meth:`Output.close`.  The whole folder is surveyed (:func:`survey`) and the manifest
    checked (:func:`manifest_damage`) before anything is removed; then:

    * empty or missing folder: start fresh;
    * a manifest with the same table and config: keep every shard whose file matches its manifest
      entry (size and sha256), redo the rest;
    * anything else: refuse with :class:`OutputConflict`, unless ``overwrite`` is set, in which case
      occgen's own files in the folder are removed first: regular files under its own names,
      directly in the folder.  A folder that holds anything else, or a damaged manifest, is refused
      with nothing removed.

    A refused run leaves nothing behind: no lock file, no folder that it created.
    """
    path = path if storage.is_url(path) else Path(path)
    lock = lock_for(path).acquire()
    try:
        out = _open_locked(path, table, config, num_shards, command, seed, overwrite)
    except BaseException:
        lock.release(failed=True)  # a refused run leaves nothing of its own: the lock file it made goes
        raise
    out.lock = lock
    return out


def _open_locked(path, table: str, config: dict, num_shards: int, command, seed, overwrite) -> Output:
    config = json.loads(json.dumps(config))  # normalise tuples etc. as the manifest stores them
    job = {"command": command or " ".join(["occgen"] + sys.argv[1:]), "config": config, "seed": seed}
    out = Output(path=path, table=table, job=job, num_shards=num_shards)
    folder = out.folder
    entries = folder.list()
    kinds = {e.name: e for e in entries}
    has_manifest = any(n in kinds and kinds[n].kind in ("file", "symlink") for n in (MANIFEST, LEGACY_MANIFEST))
    old = _manifest_of(folder, kinds)
    if old is not None:
        damage = manifest_damage(old, MANIFEST)
        if damage:
            raise OutputConflict(f"the manifest in {path} is damaged ({damage[0]}"
                                 + (f"; {len(damage) - 1} more" if len(damage) > 1 else "")
                                 + "); occgen removes nothing on the word of such a manifest: check the folder "
                                 "(occgen inspect --verify), and remove the manifest by hand to start again")
    shard_files = _ShardNames(num_shards, {e["file"] for e in (old or {}).get("shards", [])})
    found = survey(entries, shard_files)
    if found.unsafe:  # decided before anything is touched
        raise OutputConflict(f"{path} holds {_listed(found.unsafe)} under occgen's own names; occgen never "
                             "follows, replaces or removes those: move them, or choose another folder")

    if overwrite:
        if found.foreign:
            raise OutputConflict(f"{path} holds files occgen did not make ({_listed(found.foreign)}); occgen "
                                 "never removes those, and removed nothing: move them, or choose another folder")
        folder.delete(found.ours)
        old, has_manifest, found = None, False, Survey([], [], [])
    leftovers = [n for n in found.ours if _base_of_temporary(n) is not None]  # a killed writer's: never valid
    existing = [n for n in found.ours if _base_of_temporary(n) is None] + found.foreign

    if not existing:
        folder.delete(leftovers)
        out._write_manifest()
        return out
    if not has_manifest:
        raise OutputConflict(f"{path} is not empty and holds no occgen manifest ({_listed(existing)}); "
                             "choose an empty folder or pass --overwrite")
    if old is None:
        raise OutputConflict(f"the manifest in {path} is unreadable; pass --overwrite to start again")
    if old.get("table") == table and isinstance(old.get("config"), dict) and old["config"] != config:
        changed = _inputs_changed(old["config"], config)
        options = {k for k in set(old["config"]) | set(config) if old["config"].get(k) != config.get(k)} - \
            {"inputs", *_INPUT_WORDS}
        if changed and not options:
            raise OutputConflict(f"{path} was made by a different run: the same options on other inputs "
                                 f"({'; '.join(changed)} changed since), so its shards do not hold for these; "
                                 "pass --overwrite to make them again, or choose another folder")
    if old.get("table") != table or old.get("config") != config:
        diff = _config_diff(old.get("config") or {}, config) if old.get("table") == table else \
            f"it holds table {old.get('table')!r}"
        raise OutputConflict(f"{path} was made by a different run ({diff}); "
                             "pass --overwrite to replace it, or choose another folder")
    folder.delete(leftovers)  # decided: this run resumes the folder
    for entry in old.get("shards", []):
        name = entry["file"]
        if name in found.ours and entry["index"] < num_shards and kinds[name].size == entry["bytes"] and \
                folder.sha256(name) == entry["sha256"]:
            out.shards[entry["index"]] = entry
    out._write_manifest()
    if LEGACY_MANIFEST in found.ours:
        folder.delete([LEGACY_MANIFEST])  # the folder now has its manifest under the new name
    return out


def _manifest_of(folder, entries: dict | None = None) -> dict | None:
    """The manifest of ``folder`` (a :class:`~occgen.storage.Folder` or a location; ``entries``: its
    listing by name), under its current or its old name, or None when it has none or it does not
    parse."""
    folder = storage.folder(folder)
    if entries is None:
        entries = {e.name: e for e in folder.list()}
    for name in (MANIFEST, LEGACY_MANIFEST):
        if name in entries and entries[name].kind == "file":
            try:
                data = userfiles.parse_json(folder.read(name, "manifest"), folder.where(name))
            except (OSError, OccgenError):
                return None
            return data if isinstance(data, dict) else None
    return None


#: the fingerprints a config records of its inputs, in words
_INPUT_WORDS = {"objects_sha256": "the objects folder's shards", "faces_files": "the face files (added, removed "
                "or modified)", "faces_count": "the number of faces", "faces_format": "the face source's format",
                "scenes_sha256": "the scenes folder's shards", "features_sha256": "the features folder's shards",
                "apdc_sha256": "the APDC checkpoint", "data_sha256": "the pairs folder's shards",
                "images_files": "the photos (added, removed or modified)",
                "annotations_sha256": "the annotation file"}


def _inputs_changed(old: dict, new: dict) -> list[str]:
    """What of the inputs differs between two configs, in words (empty when only options differ)."""
    changed = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if a == b:
            continue
        if key == "inputs" and isinstance(a, dict) and isinstance(b, dict):
            changed += [_INPUT_WORDS.get(k, k) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        elif key in _INPUT_WORDS:
            changed.append(_INPUT_WORDS[key])
    return changed


def _config_diff(old: dict, new: dict) -> str:
    keys = sorted(set(old) | set(new))
    changed = [k for k in keys if old.get(k) != new.get(k)]
    parts = [f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in changed[:3]]
    return "config differs: " + "; ".join(parts) if parts else "config differs"

