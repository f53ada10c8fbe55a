"""Storage: one interface over a local folder and an object-store prefix.

Every stage reaches its output folder, and the occgen folders it reads, through a
:class:`Folder` (:mod:`.folder`): list what is directly in it, read an object whole or a byte
range of it, write an object whole, commit a finished local file as an object, create an object
only when it does not exist, and delete.  :func:`folder` opens one from a local path or a URL.

* :mod:`.location`: where a location is (a path or a URL: parse, join, compare); the only module
  of occgen that asks whether a location is a URL.
* :mod:`.local`: :class:`LocalFolder`, and atomic writes of local files (:func:`write_whole`,
  :func:`staged`).
* :mod:`.remote`: :class:`RemoteFolder` over fsspec, and the staging of what it uploads.
* :mod:`.lock`: one writer per folder or prefix (:func:`lock_for`).
"""

from __future__ import annotations

import os

from ..core.errors import NotReadable, OutputConflict, OutputLocked, StoreError, WriteFailed
from .folder import Entry, Folder, NotFound, StorageError, fetch_many
from .local import TMP_MARK, LocalFolder, base_of_temporary, file_sha256, staged, write_whole
from .location import (
    canonical,
    check_prefix,
    check_spelling,
    is_url,
    join,
    local_only,
    local_path,
    same_or_inside,
    spelled,
    split,
    unless_url,
)
from .lock import LOCK, FolderLock, ObjectLock, lock_for, lock_ttl
from .remote import RemoteFolder, _filesystem, describe_error, staging_dir

__all__ = ["Entry", "Folder", "FolderLock", "LOCK", "LocalFolder", "NotFound", "NotReadable", "ObjectLock", "OutputConflict",
           "OutputLocked", "RemoteFolder", "StorageError", "StoreError", "TMP_MARK", "WriteFailed", "base_of_temporary", "canonical",
           "check_prefix", "check_spelling", "describe_error", "fetch_many", "file_sha256", "folder", "is_url", "join", "local_only",
           "local_path", "lock_for", "lock_ttl", "member_sha256", "random_access", "read_member", "same_or_inside",
           "spelled", "split", "staged", "staging_dir", "unless_url", "write_whole", "arrow_filesystem"]


def folder(location) -> Folder:
    """The folder at ``location``: a :class:`RemoteFolder` for a URL, else a :class:`LocalFolder`."""
    if isinstance(location, Folder):
        return location
    return RemoteFolder(location) if is_url(location) else LocalFolder(location)


def read_member(location, kind: str = "shard") -> bytes:
    """The bytes of the file or object at ``location`` (a path or a URL), within the bound of its
    ``kind`` (a local file read safely: :func:`occgen.core.userfiles.read_bytes`)."""
    head, name = split(location)
    return folder(head).read(name, kind)


def random_access(location):
    """What ``pyarrow.parquet.ParquetFile`` should open for ``location`` (:meth:`Folder.random_access`)."""
    head, name = split(location)
    return folder(head).random_access(name)


def arrow_filesystem(location) -> tuple:
    """``(filesystem, path)`` for pyarrow's readers, built as occgen reaches ``location``: a local
    path on pyarrow's local filesystem, a URL through the same fsspec filesystem occgen itself
    uses (its endpoint, ``AWS_ENDPOINT_URL`` or a GCS emulator's, and credentials from the store's
    own environment)::

        fs, path = occgen.storage.arrow_filesystem("s3://work/pairs")
        pq.read_table(path, filesystem=fs)

    (pyarrow's own ``S3FileSystem()`` does not read ``AWS_ENDPOINT_URL``, and goes to AWS.)"""
    import pyarrow.fs as pafs

    if not is_url(location):
        return pafs.LocalFileSystem(), os.fspath(location)
    fs, path = _filesystem(str(location))
    return pafs.PyFileSystem(pafs.FSSpecHandler(fs)), path


def member_sha256(location, kind: str = "shard") -> str:
    """The sha256 of the file or object at ``location``, read in blocks."""
    head, name = split(location)
    return folder(head).sha256(name, kind)
