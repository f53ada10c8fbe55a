"""One run at a time writes an output: :class:`FolderLock` on a local disk (``fcntl.flock``), and
:class:`ObjectLock` in an object store (a conditional create, renewed, taken over by
compare-and-swap where the store has one).  :func:`lock_for` gives the one a location needs."""

from __future__ import annotations

import errno
import fcntl
import json
import math
import os
import socket
import stat
import sys
import threading
import time
import warnings
from pathlib import Path

from ..core import stopping, userfiles
from ..core.errors import InputError, OccgenError, OccgenWarning, OutputConflict, OutputLocked, WriteFailed, printable
from .folder import NotFound, StorageError
from .location import is_url
from .remote import RemoteFolder

#: the lock's name in every output folder or prefix
LOCK = ".occgen.lock"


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
        if is_url(folder):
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
    :class:`~occgen.core.errors.ConfigError` line.  Read where an object lock is made, never at import,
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
    ``If-Match`` with the ETag of the lock as read, GCS's ``ifGenerationMatch`` with its
    generation): of two runs that take over one expired lock, exactly one wins, and the other is
    refused.  On a store without it (here: every store but S3 and GCS)
    a takeover is a delete and a conditional create, as the run warns in one line: two runs that
    find the same expired lock at the same moment can both take it in turn; the first then finds
    the other's token at its next renewal, before it records anything, and stops
    (:class:`OutputLocked`); a shard it uploaded before that has the bytes the other run writes too.
    """

    def __init__(self, location: str, ttl: float | None = None):
        self.folder = RemoteFolder(location) if isinstance(location, str) else location
        self.ttl = lock_ttl() if ttl is None else ttl
        self.token = os.urandom(12).hex()
        self.record: dict | None = None
        self._stop = None
        self._guard = threading.Lock()  # a renewal never writes the lock back after its release

    def _body(self) -> bytes:
        self.record["expires"] = time.time() + self.ttl
        return (json.dumps(self.record, sort_keys=True) + "\n").encode()

    def acquire(self) -> "ObjectLock":
        if isinstance(self.folder, RemoteFolder):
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
        when it is gone, a record reading as expired when it is not one occgen wrote.  A store that
        fails to answer raises (:class:`StorageError`): a lock that cannot be read is never taken
        for an expired one, nor for another run's."""
        version = None
        try:
            if self.folder.swaps:
                data, version = self.folder.read_versioned(LOCK, "manifest")
            else:
                data = self.folder.read(LOCK, "manifest")
        except NotFound:
            return None, None
        except StorageError:
            raise
        except (OccgenError, ValueError):  # larger than a lock can be: not one occgen wrote
            return {"expires": 0}, None
        try:
            record = userfiles.parse_json(data, self.folder.where(LOCK))
        except (OccgenError, ValueError):
            return {"expires": 0}, version
        if not isinstance(record, dict):
            return {"expires": 0}, version
        return record, version

    def _start_renewing(self) -> None:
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
                try:
                    holder, _ = self._holder()
                except StorageError:  # the store does not answer: the lock is left to expire
                    holder = None
                if holder is not None and holder.get("token") == self.token:
                    self.folder.delete([LOCK])
                self.record = None

    def __enter__(self) -> "ObjectLock":
        return self.acquire()

    def __exit__(self, kind, *exc) -> None:
        self.release(failed=kind is not None)


def lock_for(path) -> "FolderLock | ObjectLock":
    """The lock of an output location: :class:`FolderLock` on a local disk, :class:`ObjectLock` in a store."""
    return ObjectLock(path) if is_url(path) else FolderLock(path)
