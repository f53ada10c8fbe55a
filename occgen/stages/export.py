"""``occgen export``: an occgen folder written in another format for training, one of
:data:`occgen.formats.exports.FORMATS` (WebDataset tar shards, a Lance dataset, or one a plug-in
adds).

An export is a writer like the stages: it opens its output through the output shell
(:func:`occgen.runtime.output.committed_files`), which holds the lock for the whole run, and the format
commits each file whole (renamed, or uploaded), so a failed or killed export never leaves a
truncated file under a final name.  ``_export.json``, written last, records the format, the
source folder, its fingerprint, the files and the sample count.  An output folder holding
anything but an export's files is refused; ``overwrite`` replaces an earlier complete export
(one with ``_export.json``), an incomplete one is replaced without it, and nothing else is
removed.

Slim pairs rows carry ids only; ``join_scenes`` adds each pair's scene columns from the scenes
folder it was rendered from (shard i of pairs is made from shard i of scenes), which must be the
scenes folder whose fingerprint the pairs manifest records.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import pyarrow as pa

from .. import formats, storage
from ..core import faults
from ..core.config import SHARD_SAMPLES_MAX, Config, setting
from ..core.errors import InputError, OccgenError, WriteFailed
from ..core.progress import Progress, plan
from ..formats import folder_fingerprint, open_input
from ..formats.exports import FORMATS, ExportOptions
from ..runtime import signals
from ..runtime.output import check_apart, committed_files
from ..runtime.stage import Stage

EXPORT_MANIFEST = "_export.json"
#: how deep an export's files lie under its folder (a Lance dataset's: ``data/x.lance``)
DEPTH = 3


class ExportError(OccgenError, ValueError):
    """An export that cannot be made as asked (an output folder that holds other files)."""


def _ours(name: str) -> bool:
    """Whether the file ``name`` (its path under the output folder) is one an export writes: a file
    of any export format, or a staged file or folder of one (its record is the declaration's)."""
    top, _, rest = name.partition("/")
    if any(FORMATS.get(f).owns(name) for f in FORMATS.names()):
        return True
    base = storage.base_of_temporary(top)
    return base is not None and (not rest or any(FORMATS.get(f).owns(base) for f in FORMATS.names())
                                 or base in FORMATS.names() or base == EXPORT_MANIFEST)


@dataclass(frozen=True)
class ExportConfig(Config):
    takes_urls = frozenset({"folder", "join_scenes"})
    folder: str = setting(help="The occgen folder to export (objects, scenes, pairs or features).", kind="path",
                          metavar="DIR")
    format: str = setting("webdataset", "The format to write (one of occgen.formats.exports.FORMATS).", kind="str")
    samples_per_shard: int = setting(1000, "Samples per tar shard (webdataset) or per data file (lance).",
                                     kind="int", min=1, max=SHARD_SAMPLES_MAX)
    join_scenes: str | None = setting(None, "For a pairs folder: add each pair's scene columns from the scenes "
                                            "folder it was rendered from.", kind="path", metavar="SCENES")


def export(folder: str, out: str, format: str = "webdataset", samples_per_shard: int = 1000,
           join_scenes: str | None = None, overwrite: bool = False, progress: Progress | None = None) -> dict:
    """Write ``folder`` (any occgen output) in ``format`` into ``out``; return the export's record
    (what ``_export.json`` holds).  ``progress`` (:mod:`occgen.core.progress`) is planned in rows once
    the work is known, and advances as rows go.  (``occgen.run(ExportConfig(...), out)`` is the
    same call.)"""
    writer = FORMATS.get(format)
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
    options = ExportOptions(table=table, images=tuple(images), samples_per_shard=samples_per_shard)
    with committed_files(out, STAGE, overwrite=overwrite, depth=DEPTH) as target:  # one writer at a time
        bar = plan(progress, int(manifest.get("rows") or 0), "row", "export")
        try:
            # a signal is raised once the writer has returned: Lance pulls the rows from threads of its own
            with signals.raised_after() as signalled:
                result = writer.write(_parts(folder, scenes_entries, join_scenes, bar, signalled), target, options)
        except OSError as e:  # the inputs are read through storage, whose errors are its own: this is a write
            raise WriteFailed(storage.spelled(out), e) from None
        finally:
            bar.close()
        record = {"format": format, "source": storage.spelled(folder, resolve=True), "table": table,
                  "source_sha256": folder_fingerprint(folder),
                  "joined_scenes": join_scenes and storage.spelled(join_scenes, resolve=True), **result}
        target.put(EXPORT_MANIFEST, (json.dumps(record, indent=1) + "\n").encode())  # last: the export is whole
    return record


def _parts(folder, scenes_entries, join_scenes, bar, signalled=lambda: False):
    """The rows of ``folder``, a part (:data:`occgen.formats.PART_ROWS` rows) at a time as Arrow
    tables, each pairs row joined with its scene's columns when ``scenes_entries`` are given (the
    scene's columns first, a column both have taking the pair's value).  A folder with no rows
    gives one empty part, which carries its schema."""
    given = False
    for index, entry in enumerate(formats.shard_entries(folder)):
        scenes = None
        if scenes_entries is not None:
            e = scenes_entries[index]
            scenes = formats.open_shard(e["path"], e["sha256"]).read()
            at = {sid: k for k, sid in enumerate(scenes.column("sample_id").to_pylist())}
        shard = formats.open_shard(entry["path"], entry["sha256"])
        for batch in shard.iter_batches(batch_size=formats.PART_ROWS):
            part = pa.Table.from_batches([batch])
            if scenes is not None:
                rows = []
                for sid in part.column("sample_id").to_pylist():
                    if sid not in at:
                        raise InputError(f"{join_scenes} has no scene {sid} in shard {index}: "
                                         "join the scenes the pairs were rendered from")
                    rows.append(at[sid])
                scene = scenes.take(rows)
                names = scene.column_names + [n for n in part.column_names if n not in scene.column_names]
                part = pa.table({n: part.column(n) if n in part.column_names else scene.column(n) for n in names})
            faults.reached("export_part")
            if signalled():  # a signal came: end the write here (it is raised once the writer has returned)
                raise KeyboardInterrupt
            yield part
            given = True
            bar.advance(batch.num_rows)
    if not given:
        yield formats.read_table(folder).slice(0, 0)


def _run(cfg: ExportConfig, out: str, *, overwrite: bool = False, progress: Progress | None = None) -> dict:
    return export(cfg.folder, out, cfg.format, cfg.samples_per_shard, cfg.join_scenes, overwrite=overwrite,
                  progress=progress)


STAGE = Stage("export", ExportConfig, _run, output="committed", record=EXPORT_MANIFEST, claims=_ours)
