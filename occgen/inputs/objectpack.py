"""The object pack: the PNG bytes of one split's objects in one file, read by index.

compose draws objects at random from as many as an extract run kept (COCO train2017 gives about
129K).  Holding all their PNGs in every worker would cost gigabytes per worker; the pack keeps
them in one file from which the workers read one object at a time, so the bytes sit once in the
operating system's page cache, shared by all workers.  An object's bytes are found by index.

Layout, little-endian: the magic ``OCCGENPK``, the format version (u32), a reserved u32, a
32-byte fingerprint of what was packed, the object count ``n`` (u64), the sha256 of everything
after the header (32 bytes), ``n + 1`` offsets (u64) into the data that follows, then the data:
the objects' PNG files one after another.

A cache folder may be shared by users or nodes, so a pack found there is an input like any
other: :meth:`ObjectPack.verify` reads it whole and checks its body against the digest its maker
wrote (a pack whose objects were permuted, replaced or cut is refused, and compose makes it
again, with a warning).  The process that plans a run checks the pack once; its workers on the
same node open the file it checked (:meth:`ObjectPack.identity`: the same inode, size and times)
and skip the check, so a run reads the pack whole once per node, not once per worker.  The
digest is the maker's word: it catches a damaged or mismatched pack, not a forger with write
access to the cache folder, who could write a matching digest; keep a shared cache folder
writable by trusted users only.
"""

from __future__ import annotations

import hashlib
import os
import stat
import struct
from pathlib import Path
from typing import Iterable

import numpy as np

from ..storage import staged

MAGIC = b"OCCGENPK"
VERSION = 2
_HEADER = struct.Struct("<8sII32sQ32s")
_BLOCK = 1 << 20


def default_cache_dir() -> Path:
    """occgen's cache folder: ``$OCCGEN_CACHE_DIR``, else ``$XDG_CACHE_HOME/occgen``, else
    ``~/.cache/occgen`` (object packs live there, named by what they hold)."""
    if os.environ.get("OCCGEN_CACHE_DIR"):
        return Path(os.environ["OCCGEN_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "occgen"


class PackError(ValueError):
    """A file that is not a whole object pack; the message says what is wrong."""


def write_pack(path: str | os.PathLike, fingerprint: bytes, count: int, blobs: Iterable[bytes]) -> Path:
    """Write ``count`` blobs as a pack at ``path`` (under a temporary name, renamed when whole).

    Raises :class:`occgen.storage.WriteFailed` naming ``path`` when the disk is full or the folder
    cannot be written; nothing partial is left.
    """
    path = Path(path)
    if len(fingerprint) != 32:
        raise ValueError("the fingerprint is 32 bytes (a sha256 digest)")
    offsets = np.zeros(count + 1, "<u8")
    data_start = _HEADER.size + offsets.nbytes
    with staged(path) as tmp:  # a full disk or a missing permission: WriteFailed naming the path
        with open(tmp, "w+b") as f:
            f.write(b"\0" * data_start)
            n = 0
            for blob in blobs:
                if n == count:
                    raise ValueError(f"more than the {count} objects announced")
                f.write(blob)
                offsets[n + 1] = offsets[n] + len(blob)
                n += 1
            if n != count:
                raise ValueError(f"{n} objects written, {count} announced")
            f.seek(data_start - offsets.nbytes)
            f.write(offsets.tobytes())
            f.flush()
            digest = _body_digest(f.fileno(), data_start - offsets.nbytes)
            f.seek(0)
            f.write(_HEADER.pack(MAGIC, VERSION, 0, fingerprint, count, digest))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    return path


def _body_digest(fd: int, start: int) -> bytes:
    """The sha256 of the file from ``start`` to its end, read in 1 MB blocks."""
    h = hashlib.sha256()
    offset = start
    while True:
        block = os.pread(fd, _BLOCK, offset)
        if not block:
            return h.digest()
        h.update(block)
        offset += len(block)


class ObjectPack:
    """A pack opened for reading: ``pack[j]`` is object ``j``'s PNG bytes.

    Only the offsets are held in memory (8 bytes per object); each object is read from the file
    when asked for (``os.pread``), so the bytes sit once in the operating system's page cache,
    shared by every worker, and never pile up in a process.  Pickling carries the path only; the
    copy opens the file again where it is unpickled, so a task that holds a pack reaches worker
    processes (and Ray workers) without its data.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._open()

    def _open(self) -> None:
        try:
            self._fd = os.open(self.path, os.O_RDONLY | os.O_NONBLOCK)  # a FIFO in its place never blocks
            if not stat.S_ISREG(os.fstat(self._fd).st_mode):
                os.close(self._fd)
                raise PackError(f"{self.path}: not a regular file")
        except FileNotFoundError:
            raise PackError(f"{self.path}: no such object pack") from None
        except OSError as e:
            raise PackError(f"{self.path}: {e.strerror}") from None
        try:
            self._check()
        except PackError:
            self.close()
            raise

    def _check(self) -> None:
        size = os.fstat(self._fd).st_size
        header = os.pread(self._fd, _HEADER.size, 0)
        if len(header) < _HEADER.size:
            raise PackError(f"{self.path}: too short to be an object pack")
        magic, version, _, fingerprint, count, digest = _HEADER.unpack(header)
        if magic != MAGIC:
            raise PackError(f"{self.path}: not an object pack (bad magic)")
        if version != VERSION:
            raise PackError(f"{self.path}: object pack version {version}, this occgen reads {VERSION}")
        self._data_start = _HEADER.size + 8 * (count + 1)
        if size < self._data_start:
            raise PackError(f"{self.path}: truncated object pack (offsets cut short)")
        self.offsets = np.frombuffer(os.pread(self._fd, 8 * (count + 1), _HEADER.size), "<u8")
        if self._data_start + int(self.offsets[-1]) != size:
            raise PackError(f"{self.path}: object pack size {size} does not match its offsets")
        self.fingerprint = fingerprint
        self.count = int(count)
        self.digest = digest

    def identity(self) -> tuple[int, ...]:
        """The open file's device, inode, size and modification and change times: a file renamed
        into its place or written in place since has another (the change time cannot be set back)."""
        st = os.fstat(self._fd)
        return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns

    def verify(self) -> None:
        """Read the whole pack and check its body against the digest its maker wrote in the header;
        :class:`PackError` when they differ."""
        if _body_digest(self._fd, _HEADER.size) != self.digest:
            raise PackError(f"{self.path}: its content does not match the digest its maker wrote")

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, j: int) -> bytes:
        if not 0 <= j < self.count:
            raise IndexError(f"object {j} of {self.count}")
        start, stop = int(self.offsets[j]), int(self.offsets[j + 1])
        return os.pread(self._fd, stop - start, self._data_start + start)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __del__(self):
        try:
            self.close()
        except (AttributeError, OSError):
            pass

    def __getstate__(self):
        return {"path": self.path}

    def __setstate__(self, state):
        self.path = state["path"]
        self._open()
