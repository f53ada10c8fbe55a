"""An occgen folder read as a stage's input: its manifest checked for the table and for a finished
run, its content fingerprinted from its files, its shards listed for the workers."""

from __future__ import annotations

import hashlib
from typing import Iterable

from .. import storage
from ..core.errors import InputError
from .manifest import read_manifest, shard_entries


def open_input(folder: str, tables: Iterable[str], *, complete: bool = True) -> dict:
    """The manifest of the input ``folder``, which must hold one of ``tables`` (and, with
    ``complete``, a finished run); :class:`InputError` naming the folder otherwise."""
    tables = tuple(tables)
    manifest = read_manifest(folder)
    if manifest.get("table") not in tables:
        raise InputError(f"{folder} holds table {manifest.get('table')!r}, not {' or '.join(tables)}")
    if complete and not manifest.get("complete"):
        raise InputError(f"{folder} is an incomplete {manifest.get('table')} run; finish it first")
    return manifest


def folder_fingerprint(folder: str) -> str:
    """What identifies an occgen folder's content, seen from its files and not from its manifest's
    word alone: a sha256 over each shard's name, size and modification time, as the file has them,
    and the content hash its writer recorded (which every reader checks as it decodes the shard:
    :func:`occgen.formats.open_shard`).  A shard replaced by another, even a valid one, changes it.
    The folder is resolved first: a trailing slash, a relative path or a symlink is the same folder.
    A shard that is missing, or not the size its writer recorded, is refused."""
    h = hashlib.sha256()
    entries = shard_entries(folder)
    # one listing: each file's kind, size and version (its modification time, or the store's ETag)
    present = {e.name: e for e in storage.folder(folder).list()}
    for e in entries:
        found = present.get(e["file"])
        if found is None:
            raise InputError(f"{e['path']}: missing; the folder is not as its manifest records it "
                             "(occgen inspect --verify)")
        if found.kind != "file":
            raise InputError(f"{e['path']}: not a regular file")
        if found.size != e["bytes"]:
            raise InputError(f"{e['path']}: {found.size} bytes, not the {e['bytes']} its writer recorded")
        h.update(f"{e['file']}\t{found.size}\t{found.version}\t{e['sha256']}\n".encode())
    return h.hexdigest()


def input_shards(folder: str) -> tuple[list[str], list[int], list[str]]:
    """The shard paths of an input folder, their row counts and the sha256 each was written
    with (for :func:`occgen.formats.open_shard`), in index order."""
    entries = shard_entries(folder)
    return [str(e["path"]) for e in entries], [e["rows"] for e in entries], [e["sha256"] for e in entries]
