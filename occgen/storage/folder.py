"""The interface every backend gives: a :class:`Folder` lists what is directly in it, reads an
object whole or a byte range of it, writes one whole, commits a finished local file as one,
creates one only when it does not exist, and deletes."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from ..core.errors import NotFound, OccgenError, StorageError
from .location import join

__all__ = ["Entry", "Folder", "NotFound", "StorageError", "fetch_many"]


@dataclass(frozen=True)
class Entry:
    """One thing directly in a folder: ``kind`` is ``file`` for a regular file or an object,
    else ``symlink``, ``folder``, ``special`` or (a local link followed to nothing) ``missing``;
    ``version`` is what changes when it is rewritten (modification time, or the store's ETag)."""

    name: str
    kind: str
    size: int
    version: str


class Folder(ABC):
    """The interface every backend gives (see the module's text): an abstract base class, so that a
    backend that leaves a method out cannot be made."""

    location: str
    remote: bool
    #: what a user calls it, for messages: "folder" or "prefix"
    noun: str
    #: whether :meth:`replace_if` (a compare-and-swap on an object's version) is there
    swaps: bool = False
    #: how many reads :func:`fetch_many` keeps in flight: one on a local disk (its page cache reads
    #: ahead, and threads only cost), several where each read waits on a network's round trip
    read_ahead: int = 1
    #: whether :meth:`publish` writes its files where they stay (a local disk), or in a staging
    #: folder that is uploaded and then removed (an object store)
    in_place: bool = True

    def where(self, name: str = "") -> str:
        """The location of ``name`` in this folder, as text for messages."""
        return str(join(self.location, name)) if name else str(self.location)

    @abstractmethod
    def list(self) -> list[Entry]:
        """What is directly in the folder, one :class:`Entry` each (a missing folder holds nothing)."""

    @abstractmethod
    def exists(self) -> bool:
        """Whether the folder (or, in a bucket, anything under the prefix) is there."""

    @abstractmethod
    def read(self, name: str, kind: str = "shard") -> bytes:
        """The object ``name`` whole, within the size bound of ``kind``
        (:mod:`occgen.core.userfiles`); :class:`NotFound` when there is none."""

    @abstractmethod
    def read_range(self, name: str, start: int, end: int) -> bytes:
        """Bytes ``start`` to ``end`` (exclusive) of the object ``name``."""

    @abstractmethod
    def put(self, name: str, data: bytes, point: str | None = "manifest_written") -> None:
        """Write the object ``name`` whole; ``point``: the kill point reached just before it is
        visible (:mod:`occgen.core.faults`)."""

    @abstractmethod
    def create(self, name: str, data: bytes) -> bool:
        """Write the object ``name`` only when there is none; whether it was written."""

    @abstractmethod
    def delete(self, names) -> None:
        """Remove the objects ``names`` (those already gone are no error)."""

    @abstractmethod
    def staging(self, name: str) -> Path:
        """A new, empty local file in which to write ``name`` before :meth:`commit`."""

    @abstractmethod
    def staging_folder(self, name: str) -> Path:
        """A new, empty local folder in which to write files before committing each of them
        (its caller removes it)."""

    @abstractmethod
    def tree(self, depth: int, follow_links: bool = False) -> list[Entry]:
        """Every object down to ``depth`` levels below the folder, named by its path under it.
        ``follow_links``: as a user's input folder is read, through symlinks (a linked folder is
        walked, a linked file listed as its target); an object store has none."""

    def entry(self, name: str) -> Entry | None:
        """The object ``name`` as a listing gives it (a local symlink as its target), or None."""
        return next((e for e in self.list() if e.name == name), None)

    @abstractmethod
    def check_source(self, noun: str) -> None:
        """Refuse, in one line, a folder a run reads from that cannot be there: a local folder that
        does not exist (``noun`` names it), a prefix in a bucket that does not exist."""

    @abstractmethod
    def inside(self, name: str) -> str:
        """The member that a user's relative name (a COCO ``file_name``) names in this folder:
        ValueError when it is absolute or leads out of the folder (on a local disk, through ``..``
        or a symlink)."""

    @abstractmethod
    def fingerprint(self, names) -> str:
        """What identifies the members ``names`` without reading them: a sha256 over each one's
        location, size and version (a local file's path, size and modification time, through its
        links; an object's name, size and ETag, from one listing); a missing one is recorded as
        missing.  A renamed, replaced, added or removed member changes it."""

    @abstractmethod
    def open_read(self, name: str, kind: str = "shard", block: int = 1 << 20):
        """``name`` opened for reading, buffered and seekable: a local file as it is (a regular file
        within the bound of ``kind``), an object read ``block`` bytes ahead at a time, never
        fetched whole."""

    @abstractmethod
    def publish(self, make, *, last: str | None = None):
        """Write a set of files into this folder: ``make(path)`` writes them into a local folder
        (this one, on a local disk; a staging folder that is then uploaded, for a bucket) and its
        result is returned; ``last`` (the file that says the others are complete) lands last.
        The caller holds the folder's lock."""

    @abstractmethod
    def commit(self, staged: Path, name: str) -> None:
        """Make the finished local file ``staged`` (from :meth:`staging`) the object ``name``, whole."""

    def sync(self, names) -> None:  # noqa: B027 - a no-op where a write is durable once made (a bucket)
        """Make what was committed durable (a local disk's fsync; an object store's PUT already is)."""

    @abstractmethod
    def sha256(self, name: str, kind: str = "shard") -> str:
        """The sha256 of the object ``name``, read in blocks."""

    @abstractmethod
    def size(self, name: str) -> int:
        """The size in bytes of the object ``name``."""

    @abstractmethod
    def random_access(self, name: str):
        """What ``pyarrow.parquet.ParquetFile`` should open for ``name``: a local path as it is (read
        natively), or a seekable file over the object that reads only the byte ranges asked for (a
        footer, then row groups)."""


def fetch_many(folder: Folder, names, kind: str, in_flight: int | None = None):
    """Yield ``(name, bytes or the OSError/StorageError it raised)`` for each of ``names``, in order
    (a name that is None is not read: its bytes are None), reading up to ``in_flight`` at once
    (threads; by default the folder's :attr:`~Folder.read_ahead`): a store's latency overlaps, and
    at most ``in_flight`` objects are held at a time.  With one in flight, each is read as it is
    asked for, in the caller's thread."""
    in_flight = folder.read_ahead if in_flight is None else in_flight

    def get(name):
        if name is None:  # not to be read
            return None
        try:
            return folder.read(name, kind)
        except (OSError, OccgenError) as e:
            return e

    if in_flight <= 1:
        for name in names:
            yield name, get(name)
        return
    names = iter(names)
    with ThreadPoolExecutor(max_workers=in_flight) as pool:
        window = deque()
        for name in names:
            window.append((name, pool.submit(get, name)))
            if len(window) >= in_flight:
                done_name, future = window.popleft()
                yield done_name, future.result()
        while window:
            done_name, future = window.popleft()
            yield done_name, future.result()
