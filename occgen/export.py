"""``occgen export --format webdataset``: an occgen folder as WebDataset tar shards, for training
that streams its data.

Each row becomes one sample of a tar shard, written with the ``webdataset`` library's own
writer (``wds.ShardWriter``): its key is the row's ``sample_id`` (ten digits; a pairs row adds
its trial, ``_t0`` ... or ``_n`` for a none scene's row; an objects row uses its ``object_id``),
each image column is a member ``KEY.COLUMN.jpg`` or ``.png`` holding the stored bytes as they are
(never decoded or encoded again), and the other columns go in ``KEY.json``.  Slim pairs rows carry
ids only; ``join_scenes`` adds each pair's scene columns from the scenes folder it was rendered
from (shard i of pairs is made from shard i of scenes).

The shards are ``shard-NNNNNN.tar`` in the output folder, with ``samples_per_shard`` samples each,
and ``_export.json`` beside them, written last: the source folder, its fingerprint, the shard
names and the sample count.  The tar members carry no time stamps (mtime 0), so an export of the
same folder gives the same bytes.  An export is a writer like the stages: it holds the output's
lock (:func:`occgen.storage.lock_for`) for the whole run, writes each shard under a temporary name
(or in a local staging folder, for a bucket) and renames or uploads it whole once closed, so a
failed or killed export never leaves a truncated ``shard-*.tar``.  An output folder holding
anything but an export's files is refused; ``overwrite`` replaces an earlier complete export (one
with ``_export.json``), an incomplete one is replaced without it, and nothing else is removed.
``join_scenes`` must be the scenes folder whose fingerprint the pairs manifest records.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np

from . import storage, formats
from .errors import InputError, OccgenError
from .output import _base_of_temporary, check_apart, lock_for
from .stage import folder_fingerprint, open_input
from .storage import LOCK, TMP_MARK

EXPORT_MANIFEST = "_export.json"
SHARD_PATTERN = "shard-%06d.tar"


class ExportError(OccgenError, ValueError):
    """An export that cannot be made as asked (an output folder that holds other files)."""


def _webdataset():
    try:
        import webdataset
    except ImportError:
        raise ImportError("export --format webdataset needs the webdataset library: "
                          "pip install 'occgen[webdataset]'") from None
    return webdataset


def _extension(cell: dict, column: str) -> str:
    data = cell["bytes"]
    if data[:3] == b"\xff\xd8\xff":
        return "jpg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    raise InputError(f"column {column!r} holds an image that is neither JPEG nor PNG")


def _plain(value):
    """A column value as JSON: floats stay floats (NaN as null), lists as lists."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in value]
    return value


def sample_key(table: str, row: dict) -> str:
    """The sample's key in the tar: its ``sample_id`` (a pairs row adds its trial), or an object's id."""
    if table == "objects":
        return str(row["object_id"]).replace(".", "_").replace("/", "_")
    key = f"{int(row['sample_id']):010d}"
    if table == "pairs":
        key += "_n" if row.get("trial_index") is None else f"_t{int(row['trial_index'])}"
    return key


def _is_shard(name: str) -> bool:
    return bool(re.fullmatch(r"shard-\d{6,}\.tar", name))


def _prepare_out(target: storage.Folder, overwrite: bool) -> None:
    """Survey the output folder (its lock taken): refuse what an export did not write, refuse an
    earlier complete export without ``overwrite``, then remove an earlier export's files (an
    incomplete one's, which has no ``_export.json``, without ``overwrite`` too)."""
    out = target.location
    entries = [e for e in target.list() if e.name != LOCK]
    ours = [e for e in entries if e.name == EXPORT_MANIFEST or _is_shard(e.name)
            or _is_shard(_base_of_temporary(e.name) or "")]
    foreign = sorted(e.name for e in entries if e not in ours)
    if foreign:
        raise ExportError(f"{out} holds files an export did not write ({', '.join(foreign[:5])}); "
                          "export into an empty folder")
    if any(e.name == EXPORT_MANIFEST for e in ours) and not overwrite:
        raise ExportError(f"{out} holds an earlier export; pass --overwrite to replace it")
    unsafe = [e for e in ours if e.kind != "file"]
    if unsafe:
        raise ExportError(f"{target.where(unsafe[0].name)} is not a regular file; it is left as it is")
    target.delete(e.name for e in ours)


def _where(location: str) -> str:
    return location if storage.is_url(location) else os.path.realpath(location)


def export_webdataset(folder: str, out: str, samples_per_shard: int = 1000, join_scenes: str | None = None,
                      overwrite: bool = False, progress=None, on_plan=None) -> dict:
    """Write ``folder`` (any occgen output) as WebDataset tar shards into ``out``; return the
    export's record (what ``_export.json`` holds).  ``on_plan(rows)`` is called once the work is
    known, ``progress(n)`` as rows go."""
    wds = _webdataset()
    if samples_per_shard < 1:
        raise ExportError("samples_per_shard must be at least 1")
    manifest = open_input(folder, ["objects", "scenes", "pairs", "features"])
    table = manifest["table"]
    schema = formats.table_schema(manifest, folder)
    images = [c["name"] for c in schema.columns if c["type"] == "image"]
    scenes_entries = None
    if join_scenes is not None:
        if table != "pairs":
            raise ExportError(f"join_scenes adds scene columns to pairs rows; {folder} holds {table}")
        open_input(join_scenes, ["scenes"])
        rendered_from = ((manifest.get("config") or {}).get("inputs") or {}).get("scenes_sha256")
        if isinstance(rendered_from, str) and rendered_from != folder_fingerprint(join_scenes):
            raise InputError(f"{folder} was not rendered from {join_scenes}: its manifest records the fingerprint "
                             "of the scenes it was made from, and these differ; join the scenes the pairs were "
                             "rendered from")
        scenes_entries = formats.shard_entries(join_scenes)
        if len(scenes_entries) != len(formats.shard_entries(folder)):
            raise InputError(f"{join_scenes} has {len(scenes_entries)} shards, {folder} "
                             f"{len(formats.shard_entries(folder))}: join the scenes the pairs were rendered from")
        scene_schema = formats.table_schema(formats.read_manifest(join_scenes), join_scenes)
        images += [c["name"] for c in scene_schema.columns if c["type"] == "image" and c["name"] not in images]
    check_apart(out, [folder] + ([join_scenes] if join_scenes else []))  # the export never writes into an input
    with lock_for(out):  # one writer at a time, as every stage
        target = storage.folder(out)
        _prepare_out(target, overwrite)
        if on_plan is not None:
            on_plan(int(manifest.get("rows") or 0))
        count, written, sizes = _write_staged(wds, target, samples_per_shard, folder, table, images, scenes_entries,
                                              join_scenes, progress)
        record = {"format": "webdataset", "source": _where(folder), "table": table,
                  "source_sha256": folder_fingerprint(folder), "joined_scenes": join_scenes and _where(join_scenes),
                  "samples": count, "samples_per_shard": samples_per_shard, "shards": written,
                  "bytes": sum(sizes[n] for n in written)}
        target.put(EXPORT_MANIFEST, (json.dumps(record, indent=1) + "\n").encode())  # last: the export is whole
    return record


def _write_staged(wds, target: storage.Folder, samples_per_shard, folder, table, images, scenes_entries, join_scenes,
                  progress) -> tuple[int, list[str], dict[str, int]]:
    """Write the tar shards under temporary names (in the folder itself, or in a local staging
    folder for a bucket), each renamed or uploaded whole to ``shard-NNNNNN.tar`` once closed; a
    shard the run did not finish (an error, a signal) is removed, never given its final name."""
    written: list[str] = []
    sizes: dict[str, int] = {}
    failed = []
    if target.remote:
        staging = Path(tempfile.mkdtemp(prefix=".occgen-export-", dir=storage.staging_dir()))
        pattern = str(staging / SHARD_PATTERN)
    else:
        staging = None
        pattern = str(Path(target.location) / f".{SHARD_PATTERN}{TMP_MARK}{os.getpid()}")

    def finished(name: str) -> None:
        if failed:  # the writer closes its open shard on the way out of an error: not a whole shard
            Path(name).unlink(missing_ok=True)
            return
        base = os.path.basename(name)
        base = _base_of_temporary(base) or base
        sizes[base] = os.path.getsize(name)
        target.commit(Path(name), base)
        written.append(base)

    try:
        count = _write_shards(wds, pattern, samples_per_shard, finished, folder, table, images, scenes_entries,
                              join_scenes, progress, failed)
    finally:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
    return count, written, sizes


def _write_shards(wds, pattern, samples_per_shard, finished, folder, table, images, scenes_entries, join_scenes,
                  progress, failed: list) -> int:
    """Write every row of ``folder`` into tar shards named by ``pattern``; ``finished(path)`` is
    called as each shard is closed (after an error, with ``failed`` set).  Returns the number of
    samples."""
    with wds.ShardWriter(pattern, maxcount=samples_per_shard, verbose=0, encoder=False, mtime=0.0,
                         post=finished) as sink:
        try:
            return _write_rows(sink, folder, table, images, scenes_entries, join_scenes, progress)
        except BaseException:
            failed.append(True)
            raise


def _write_rows(sink, folder, table, images, scenes_entries, join_scenes, progress) -> int:
    count = 0
    for index, entry in enumerate(formats.shard_entries(folder)):
        scenes = None
        if scenes_entries is not None:
            e = scenes_entries[index]
            scenes = {r["sample_id"]: r for r in formats.open_shard(e["path"], e["sha256"]).read().to_pylist()}
        shard = formats.open_shard(entry["path"], entry["sha256"])
        for batch in shard.iter_batches(batch_size=formats.PART_ROWS):
            for row in batch.to_pylist():
                if scenes is not None:
                    scene = scenes.get(row["sample_id"])
                    if scene is None:
                        raise InputError(f"{join_scenes} has no scene {row['sample_id']} in shard {index}: "
                                         "join the scenes the pairs were rendered from")
                    row = {**scene, **row}
                key = sample_key(table, row)
                sample = {"__key__": key}
                meta = {}
                for name, value in row.items():
                    if name in images:
                        if value is not None and value.get("bytes"):
                            sample[f"{name}.{_extension(value, name)}"] = value["bytes"]
                    else:
                        meta[name] = _plain(value)
                sample["json"] = json.dumps(meta, sort_keys=True).encode()
                sink.write(sample)
                count += 1
            if progress is not None:
                progress(batch.num_rows)
    return count
