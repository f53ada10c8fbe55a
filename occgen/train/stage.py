"""``train apdc`` and ``train mr`` as stages: each writes its checkpoint and its metrics file as a
set of files under the models folder's lock (:func:`occgen.runtime.output.write_files`), apart from
its inputs, the checkpoint last."""

from __future__ import annotations

from pathlib import Path

from .. import storage
from ..core.progress import Progress
from ..inputs.objectpack import default_cache_dir
from ..runtime import output
from ..runtime.stage import Stage
from .apdc import ApdcConfig, train_apdc
from .mr import MrConfig, train_mr


def _train(kind: str, fit, inputs):
    def run(cfg, out: str, *, overwrite: bool = False, progress: Progress | None = None, name: str = kind,
            beside_inputs: bool = False) -> dict:
        """Train into ``out/NAME.pt`` (and its ``.metrics.json``; ``name``: apdc or mr, or another
        name for a second model in the same folder), refusing an existing checkpoint unless
        ``overwrite``; return the metrics.  ``out`` is apart from the data it reads; with
        ``beside_inputs`` it may hold them (the demo's layout: a training writes its own two
        files and removes nothing)."""
        output.check_apart(out, inputs(cfg), may_contain=beside_inputs)
        if cfg.cache is None and not storage.folder(out).in_place:  # staged and uploaded: the arrays stay here
            cfg = cfg.replace(cache=str(Path(default_cache_dir()) / f"train-{kind}"))
        return output.write_files(out, STAGES[kind], lambda folder: fit(cfg, str(folder / f"{name}.pt"),
                                  progress=progress), overwrite=overwrite, record=f"{name}.pt")
    return run


APDC = Stage("train apdc", ApdcConfig, _train("apdc", train_apdc, lambda cfg: [cfg.data, cfg.features]),
             output="files", record="apdc.pt", sidecars=(r"apdc\.metrics\.json",))
MR = Stage("train mr", MrConfig, _train("mr", train_mr, lambda cfg: [cfg.data]),
           output="files", record="mr.pt", sidecars=(r"mr\.metrics\.json",))
STAGES = {"apdc": APDC, "mr": MR}
