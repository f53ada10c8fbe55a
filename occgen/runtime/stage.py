"""The stages: each command that makes an output declares itself once, here in the registry
:data:`STAGES`, as a :class:`Stage`: its name, its config, what kind of output it makes (a table of
shards, a set of files, a set of files committed one by one), its table or the file it writes last,
the files it owns in its output, the words of its input fingerprints and its run.  ``occgen.run``
and the CLI dispatch on the declaration, and the output shell (:mod:`occgen.runtime.output`) reads
it: the shell names no stage's files.

The shard stages run through :func:`run_stage`: opening the input folders, fingerprinting them,
taking the output folder's lock, resuming and passing the engine's options happen here, once, for
all of them."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping

from .. import formats
from ..core.errors import InputError
from ..core.progress import Progress, plan
from ..core.registry import Registry

# the input side of a folder, in occgen.formats now; kept here for one release
from ..formats.inputs import folder_fingerprint, input_shards, open_input  # noqa: F401
from . import engine as engines
from . import output

#: what a stage makes: ``shards`` (a table: Parquet shards and a manifest, resumed shard by
#: shard), ``files`` (a set of files made together under the output's lock, its record last: a
#: checkpoint, a report) or ``committed`` (files a writer commits one by one, its record last: an
#: export, a contact sheet)
OUTPUT_KINDS = ("shards", "files", "committed")


@dataclass(frozen=True)
class Stage:
    """A command that makes an output, declared once.

    ``name`` is the command (``extract``, ``train apdc``); ``config`` its config class;
    ``run(config, out, **options)`` makes the output and returns what it made (a manifest, the
    metrics, a report, a record).  ``table`` is the table of a ``shards`` stage; ``record`` the
    file a ``files`` or ``committed`` stage writes last.  ``sidecars`` are regular expressions of
    the other files it may leave in its output (matched against a whole name): the output shell
    counts them as the stage's own, and may remove them, never anything else.  ``inputs`` maps each
    config key that fingerprints an input (at the top of the config or in its ``inputs``) to words
    for a message.  ``claims(name)``, for a stage whose files are not known by their names alone
    (an export's, which its formats name), says whether a path under the output is the stage's.
    ``unit`` is what its progress counts."""

    name: str
    config: type
    run: Callable[..., dict]
    output: str
    table: str | None = None
    record: str | None = None
    sidecars: tuple[str, ...] = ()
    inputs: Mapping[str, str] = field(default_factory=dict)
    claims: Callable[[str], bool] | None = None
    unit: str = "row"

    def __post_init__(self):
        if self.output not in OUTPUT_KINDS:
            raise ValueError(f"stage {self.name}: output must be one of {', '.join(OUTPUT_KINDS)}")
        if (self.output == "shards") != (self.table is not None):
            raise ValueError(f"stage {self.name}: a table is what a shards stage, and only it, declares")

    def owns(self, name: str) -> bool:
        """Whether ``name`` (a file directly in the output) is one of the stage's sidecar files."""
        return name == self.record or any(re.fullmatch(p, name) for p in self.sidecars) or \
            (self.claims is not None and self.claims(name))


#: every stage, by command; an installed package adds one through the ``occgen.stages`` group
STAGES = Registry("stage", "occgen.stages", {
    "extract": "occgen.stages.extract:STAGE", "compose": "occgen.stages.compose:STAGE",
    "render": "occgen.stages.render:STAGE", "embed": "occgen.stages.embed:STAGE",
    "train apdc": "occgen.train.stage:APDC", "train mr": "occgen.train.stage:MR",
    "eval": "occgen.evaluation.evaluate:STAGE",
    "export": "occgen.stages.export:STAGE", "preview": "occgen.stages.preview:STAGE",
    "hub": "occgen.stages.hub:STAGE", "export-models": "occgen.robot.onnx:STAGE",
    "simulate": "occgen.robot.simulate:STAGE",
})


def stage_for(config) -> Stage:
    """The stage whose config ``config`` is; :class:`InputError` when none is."""
    for name in STAGES.names():
        stage = STAGES.get(name)
        if type(config) is stage.config:
            return stage
    raise InputError(f"occgen.run takes a stage's config ({', '.join(STAGES.names())}), not "
                     f"{type(config).__name__}")


def stage_of_table(table: str) -> Stage:
    """The shards stage that writes ``table``."""
    for name in STAGES.names():
        stage = STAGES.get(name)
        if stage.table == table:
            return stage
    raise InputError(f"no stage writes the table {table!r}")


@dataclass
class ShardWork:
    """A shard stage's work as the shell runs it: ``task(index) -> (manifest entry, counters)``
    over ``num_shards`` shards; ``units(i)``, how many of the run's ``total`` input units (photos,
    samples) shard ``i`` covers; ``before()``, run once the output is open and before the first
    shard, when any remain; ``after()``, once the run is complete, before the lock is released."""

    task: Callable[[int], tuple]
    num_shards: int
    units: Callable[[int], int] | None = None
    total: int | None = None
    before: Callable[[], object] | None = None
    after: Callable[[], object] | None = None


def run_stage(stage: Stage, work: ShardWork, config: dict, out_dir: str, *, inputs: Iterable[str | None] = (),
              seed: int | None = None, workers: int = 1, engine: str = "local", ray_address: str | None = None,
              overwrite: bool = False, command: str | None = None, progress: Progress | None = None) -> dict:
    """Compute every shard of ``work`` not already finished in ``out_dir``; return the manifest.

    ``out_dir`` must be apart from every path in ``inputs`` (:func:`occgen.runtime.output.check_apart`)
    and is locked for the run (:func:`occgen.runtime.output.open_output`, which reads the stage's
    declaration).  ``progress`` (:mod:`occgen.core.progress`) is planned once with the run's total
    input units and advances as each shard finishes (and once up front for the shards kept from an
    earlier run).  ``engine`` is one of :data:`occgen.runtime.engine.ENGINES`.
    """
    output.check_apart(out_dir, inputs)
    if work.num_shards > formats.MAX_SHARDS:
        raise InputError(f"the run would write {work.num_shards:,} shards; a folder holds at most "
                         f"{formats.MAX_SHARDS:,} (its manifest lists each): put more in each shard")
    bar = plan(progress, work.total, stage.unit, stage.name)
    out = output.open_output(out_dir, stage, config, work.num_shards, command=command, seed=seed, overwrite=overwrite)
    try:
        done = out.done
        todo = (i for i in range(work.num_shards) if i not in done)  # planned shard by shard
        if work.units is not None and done:
            bar.advance(sum(work.units(i) for i in done))
        if len(done) < work.num_shards and work.before is not None:
            work.before()
        options = {"address": ray_address} if ray_address else {}
        results = engines.run(work.task, todo, workers=workers, engine=engine, **options)
        try:
            for entry, counters in results:
                out.record(entry, counters)
                if work.units is not None:
                    bar.advance(work.units(entry["index"]))
        finally:  # on Ctrl-C or an error, the workers stop now, not when the generator is collected
            results.close()
        if work.after is not None:
            work.after()
        return out.manifest()
    finally:
        out.close()
        bar.close()
