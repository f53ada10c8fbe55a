"""``occgen.run(config, out)``: any stage, by its config, the way the CLI runs it."""

from __future__ import annotations

import os
from pathlib import Path

from .stages import compose, embed, extract, render
from .runtime import output
from . import storage, train
from .core.errors import InputError
from .evaluation import evaluate
from .inputs.objectpack import default_cache_dir


def run(config, out: str | os.PathLike, **options) -> dict:
    """Run the stage that ``config`` configures into the folder ``out``; return what it made.

    * :class:`~occgen.ExtractConfig`, :class:`~occgen.ComposeConfig`, :class:`~occgen.RenderConfig`,
      :class:`~occgen.EmbedConfig`: the shard stages; ``options`` are those of
      :func:`occgen.runtime.stage.run_stage` (``workers``, ``engine``, ``ray_address``, ``overwrite``,
      ``progress``); returns the folder's manifest.
    * :class:`~occgen.ApdcConfig`, :class:`~occgen.MrConfig`: train into ``out/apdc.pt`` or
      ``out/mr.pt`` (and its ``.metrics.json``), refusing an existing checkpoint unless
      ``overwrite=True``; returns the metrics.
    * :class:`~occgen.EvalConfig`: the evaluation's report files in ``out``; ``log``,
      ``progress`` and ``overwrite`` as in :func:`occgen.evaluation.evaluate.evaluate`; returns
      the report.

    ``progress``, in every case, is an object of the protocol :mod:`occgen.core.progress` describes.
    """
    stages = {extract.ExtractConfig: extract.extract, compose.ComposeConfig: compose.compose,
              render.RenderConfig: render.render, embed.EmbedConfig: embed.embed}
    kind = type(config)
    if not isinstance(out, (str, os.PathLike)) or not os.fspath(out).strip():
        raise InputError(f"the output must be a folder path, not {out!r}")
    if kind in stages:
        return stages[kind](config, str(out), **options)
    if kind in (train.ApdcConfig, train.MrConfig):
        name = "apdc" if kind is train.ApdcConfig else "mr"
        output.check_apart(out, [config.data] + ([config.features] if name == "apdc" else []))
        if config.cache is None and not storage.folder(out).in_place:  # staged and uploaded: the arrays stay here
            config = config.replace(cache=str(Path(default_cache_dir()) / f"train-{name}"))
        fit = train.train_apdc if name == "apdc" else train.train_mr
        return output.write_files(out, f"{name}.pt", lambda folder: fit(config, str(folder / f"{name}.pt"),
                                  progress=options.get("progress")), overwrite=options.get("overwrite"))
    if kind is evaluate.EvalConfig:
        return evaluate.evaluate(config, str(out), **options)
    raise InputError(f"occgen.run takes a stage's config, not {kind.__name__}")
