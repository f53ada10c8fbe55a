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
same folder gives the same bytes.  An output folder holding anything but an earlier export's
files is refused; ``overwrite`` replaces an earlier export, and removes nothing else.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from . import storage, store
from .errors import InputError, OccgenError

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


def _prepare_out(target: storage.Folder, overwrite: bool) -> None:
    out = target.location
    if target.remote:
        target.check_bucket()
    else:
        if Path(out).exists() and not Path(out).is_dir():
            raise ExportError(f"{out} is not a folder")
        Path(out).mkdir(parents=True, exist_ok=True)
    entries = target.list()
    ours = [e for e in entries if e.name == EXPORT_MANIFEST or (e.name.startswith("shard-") and e.name.endswith(".tar"))]
    foreign = sorted(e.name for e in entries if e not in ours)
    if foreign:
        raise ExportError(f"{out} holds files an export did not write ({', '.join(foreign[:5])}); "
                          "export into an empty folder")
    if ours and not overwrite:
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
    from .stage import folder_fingerprint, open_input

    wds = _webdataset()
    if samples_per_shard < 1:
        raise ExportError("samples_per_shard must be at least 1")
    manifest = open_input(folder, ["objects", "scenes", "pairs", "features"])
    table = manifest["table"]
    schema = store.table_schema(manifest, folder)
    images = [c["name"] for c in schema.columns if c["type"] == "image"]
    scenes_entries = None
    if join_scenes is not None:
        if table != "pairs":
            raise ExportError(f"join_scenes adds scene columns to pairs rows; {folder} holds {table}")
        open_input(join_scenes, ["scenes"])
        scenes_entries = store.shard_entries(join_scenes)
        if len(scenes_entries) != len(store.shard_entries(folder)):
            raise InputError(f"{join_scenes} has {len(scenes_entries)} shards, {folder} "
                             f"{len(store.shard_entries(folder))}: join the scenes the pairs were rendered from")
        scene_schema = store.table_schema(store.read_manifest(join_scenes), join_scenes)
        images += [c["name"] for c in scene_schema.columns if c["type"] == "image" and c["name"] not in images]
    from .output import check_apart

    check_apart(out, [folder] + ([join_scenes] if join_scenes else []))  # the export never writes into an input
    target = storage.folder(out)
    _prepare_out(target, overwrite)
    if on_plan is not None:
        on_plan(int(manifest.get("rows") or 0))
    written: list[str] = []
    sizes: dict[str, int] = {}
    # a bucket's shards are written in a local staging folder and uploaded whole as each is finished
    staging = Path(tempfile.mkdtemp(prefix=".occgen-export-", dir=storage.staging_dir())) if target.remote \
        else Path(out)

    def finished(name: str) -> None:
        base = os.path.basename(name)
        sizes[base] = os.path.getsize(name)
        if target.remote:
            target.commit(Path(name), base)
        written.append(base)

    try:
        count = _write_shards(wds, str(staging / SHARD_PATTERN), samples_per_shard, finished, folder, table, images,
                      scenes_entries, join_scenes, progress)
    finally:
        if target.remote:
            shutil.rmtree(staging, ignore_errors=True)
    record = {"format": "webdataset", "source": _where(folder), "table": table,
              "source_sha256": folder_fingerprint(folder), "joined_scenes": join_scenes and _where(join_scenes),
              "samples": count, "samples_per_shard": samples_per_shard, "shards": written,
              "bytes": sum(sizes[n] for n in written)}
    target.put(EXPORT_MANIFEST, (json.dumps(record, indent=1) + "\n").encode())
    return record


def _write_shards(wds, pattern, samples_per_shard, finished, folder, table, images, scenes_entries, join_scenes,
                  progress) -> int:
    """Write every row of ``folder`` into tar shards named by ``pattern``; ``finished(path)`` is
    called as each shard is closed.  Returns the number of samples."""
    count = 0
    with wds.ShardWriter(pattern, maxcount=samples_per_shard, verbose=0, encoder=False, mtime=0.0,
                         post=finished) as sink:
        for index, entry in enumerate(store.shard_entries(folder)):
            scenes = None
            if scenes_entries is not None:
                e = scenes_entries[index]
                scenes = {r["sample_id"]: r for r in store.open_shard(e["path"], e["sha256"]).read().to_pylist()}
            shard = store.open_shard(entry["path"], entry["sha256"])
            for batch in shard.iter_batches(batch_size=store.PART_ROWS):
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
