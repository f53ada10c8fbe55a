"""The one stage shell: every stage is a table name, a config and a pure shard task; opening its
input folders, fingerprinting them, taking the output folder's lock, resuming and passing the
engine's options happen here, once, for all of them."""

from __future__ import annotations

import hashlib
from typing import Callable, Iterable

from . import engine as engines
from . import output
from .. import storage, formats
from ..core.errors import InputError
from ..core.progress import Progress, plan


def open_input(folder: str, tables: Iterable[str], *, complete: bool = True) -> dict:
    """The manifest of the input ``folder``, which must hold one of ``tables`` (and, with
    ``complete``, a finished run); :class:`InputError` naming the folder otherwise."""
    tables = tuple(tables)
    manifest = formats.read_manifest(folder)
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
    entries = formats.shard_entries(folder)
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
    entries = formats.shard_entries(folder)
    return [str(e["path"]) for e in entries], [e["rows"] for e in entries], [e["sha256"] for e in entries]


def run_stage(task: Callable[[int], tuple], table: str, config: dict, out_dir: str, num_shards: int,
              *, inputs: Iterable[str | None] = (), units: Callable[[int], int] | None = None,
              total: int | None = None, workers: int = 1, engine: str = "local", ray_address: str | None = None,
              overwrite: bool = False, command: str | None = None, seed: int | None = None,
              progress: Progress | None = None, unit: str = "row", desc: str | None = None,
              before: Callable[[], object] | None = None, after: Callable[[], object] | None = None) -> dict:
    """Compute every shard of ``task`` not already finished in ``out_dir``; return the manifest.

    ``out_dir`` must be apart from every path in ``inputs`` (:func:`occgen.runtime.output.check_apart`) and
    is locked for the run.  ``progress`` (:mod:`occgen.core.progress`) is planned once with the run's
    ``total`` input units (``unit``: photos, samples); ``units(i)`` is how many shard ``i`` covers,
    and the task advances by it as each shard finishes (and once up front for the shards kept from
    an earlier run).  ``before()`` runs once the output is open and before the first shard, when
    any remain; ``after()`` once the run is complete, before the lock is released.
    """
    output.check_apart(out_dir, inputs)
    if num_shards > formats.MAX_SHARDS:
        raise InputError(f"the run would write {num_shards:,} shards; a folder holds at most {formats.MAX_SHARDS:,} "
                         "(its manifest lists each): put more in each shard")
    bar = plan(progress, total, unit, desc or table)
    out = output.open_output(out_dir, table, config, num_shards, command=command, seed=seed, overwrite=overwrite)
    try:
        done = out.done
        todo = (i for i in range(num_shards) if i not in done)  # planned shard by shard
        if units is not None and out.done:
            bar.advance(sum(units(i) for i in out.done))
        if len(done) < num_shards and before is not None:
            before()
        options = {"address": ray_address} if engine == "ray" else {}
        results = engines.run(task, todo, workers=workers, engine=engine, **options)
        try:
            for entry, counters in results:
                out.record(entry, counters)
                if units is not None:
                    bar.advance(units(entry["index"]))
        finally:  # on Ctrl-C or an error, the workers stop now, not when the generator is collected
            results.close()
        if after is not None:
            after()
        return out.manifest()
    finally:
        out.close()
        bar.close()
