"""Run a stage: open its output, compute the missing shards on an engine, keep the manifest."""

from __future__ import annotations

from typing import Callable

from . import engine as engines
from .store import open_output


def run_stage(task: Callable[[int], tuple], table: str, config: dict, out_dir: str, num_shards: int,
              *, units: Callable[[int], int] | None = None, workers: int = 1, engine: str = "local",
              overwrite: bool = False, command: str | None = None, seed: int | None = None,
              progress: Callable[[int], None] | None = None, engine_options: dict | None = None,
              before: Callable[[], object] | None = None) -> dict:
    """Compute every shard of ``task`` not already finished in ``out_dir``; return the manifest.

    ``units(i)`` is how many input units (photos, samples) shard ``i`` covers; ``progress`` is
    called with it as each shard finishes (and once up front for the shards kept from an earlier
    run).  ``before()`` runs once the output is open and before the first shard, when any remain.
    """
    out = open_output(out_dir, table, config, num_shards, command=command, seed=seed, overwrite=overwrite)
    todo = [i for i in range(num_shards) if i not in out.done]
    if progress is not None and units is not None and out.done:
        progress(sum(units(i) for i in out.done))
    if todo and before is not None:
        before()
    for entry, counters in engines.run(task, todo, workers=workers, engine=engine, **(engine_options or {})):
        out.record(entry, counters)
        if progress is not None and units is not None:
            progress(units(entry["index"]))
    return out.manifest()
