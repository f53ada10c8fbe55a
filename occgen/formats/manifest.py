"""The manifest: ``_manifest.json``, which every occgen output folder holds beside its shards and
writes last.  It names the folder's table (and ``format``: its shards' format), the config and
command that made it, and one entry per finished shard (index, file, rows, bytes, sha256).  A
manifest read from a folder is data, never an instruction: every entry is checked before a shard
is opened."""

from __future__ import annotations

import os
import re

from .. import storage
from ..core import userfiles
from ..core.errors import NotReadable, OccgenError
from . import schema as schemas

MANIFEST = "_manifest.json"
#: the manifest's name before schema version 1 (still read)
LEGACY_MANIFEST = "manifest.json"
SHARD_PATTERN = "part-{:05d}.parquet"
#: the most shards one folder may have (a guard against a plan that would list millions of files)
MAX_SHARDS = 100_000
SHARD_NAME = re.compile(r"part-(\d{5})\.parquet")


def shard_name(index: int) -> str:
    return SHARD_PATTERN.format(index)


def add_counters(total: dict, part: dict) -> dict:
    """Add ``part`` into ``total`` (nested dicts of numbers), in place; return ``total``."""
    for key, value in part.items():
        if isinstance(value, dict):
            add_counters(total.setdefault(key, {}), value)
        else:
            total[key] = total.get(key, 0) + value
    return total


def read_manifest(path: str | os.PathLike) -> dict:
    """The manifest of the output folder ``path`` (a local folder or a URL), checked to be one."""
    folder = storage.folder(path)
    try:
        names = {e.name for e in folder.list()}
    except OSError:  # a local path that is missing, or a file
        raise NotReadable(f"{path} is not a folder") from None
    mname = MANIFEST if MANIFEST in names else (LEGACY_MANIFEST if LEGACY_MANIFEST in names else None)
    if mname is None:
        raise NotReadable(f"{path} holds no {MANIFEST}: not an occgen output folder")
    mpath = folder.where(mname)
    try:  # read within a manifest's bound, from a regular file only (a FIFO is refused, never opened)
        data = userfiles.parse_json(folder.read(mname, "manifest"), mpath)
    except OccgenError as e:
        raise NotReadable(str(e)) from None
    except OSError as e:
        raise NotReadable(f"{mpath}: {e.strerror}") from None
    return _checked_manifest(data, mpath)


def _checked_manifest(data, mpath) -> dict:
    if not isinstance(data, dict) or not isinstance(data.get("table"), str) or \
            not isinstance(data.get("shards"), list):
        raise NotReadable(f"{mpath} is not an occgen manifest (no table or shard list)")
    if not re.fullmatch(r"[a-z][a-z0-9_]{0,40}", data["table"]):
        raise NotReadable(f"{mpath} names table {data['table'][:60]!r}, not one occgen writes")
    return data


def entry_problem(entry) -> str | None:
    """Why a manifest's shard entry cannot be occgen's, or None: it must be an object with an
    integer index, name the folder's own shard for that index (``part-NNNNN.parquet``: no other
    file, no path elsewhere) and record its rows, bytes and sha256.  A manifest is data, never an
    instruction."""
    if not isinstance(entry, dict) or not isinstance(entry.get("index"), int) or \
            isinstance(entry.get("index"), bool) or entry["index"] < 0:
        return "has no valid index"
    if entry.get("file") != shard_name(entry["index"]):
        return f"names {str(entry.get('file'))[:80]!r}, not {shard_name(entry['index'])!r} in the folder"
    if not all(isinstance(entry.get(key), int) for key in ("rows", "bytes")) or not isinstance(entry.get("sha256"), str):
        return "lacks its rows, bytes or sha256"
    return None


def shard_entries(path: str | os.PathLike, manifest: dict | None = None) -> list[dict]:
    """The shard entries of a finished (or partly finished) output folder's manifest, in index
    order, each with ``path``: the file in the folder.  A manifest with an entry that
    :func:`entry_problem` refuses is refused."""
    manifest = read_manifest(path) if manifest is None else manifest
    for k, e in enumerate(manifest["shards"]):
        why = entry_problem(e)
        if why:
            raise NotReadable(f"{storage.join(path, MANIFEST)}: shard entry {k} is malformed or names a file outside the folder's "
                             f"shards ({why}); occgen inspect --verify lists every problem")
    return [dict(e, path=storage.join(path, e["file"])) for e in sorted(manifest["shards"], key=lambda e: e["index"])]


def table_schema(manifest: dict, folder) -> "schemas.TableSchema":
    """The schema of the table a folder's manifest names; :class:`NotReadable` for a table occgen
    does not write."""
    try:
        return schemas.load(manifest["table"]).of_folder(manifest)
    except (OSError, ValueError, KeyError, TypeError):
        raise NotReadable(f"{folder}: table {str(manifest.get('table'))[:60]!r} is not one occgen writes") from None
