"""``occgen.run(config, out)``: any stage, by its config, the way the CLI runs it."""

from __future__ import annotations

import os

from .core.errors import InputError
from .runtime.stage import stage_for


def run(config, out: str | os.PathLike, **options) -> dict:
    """Run the stage that ``config`` configures into the folder ``out``; return what it made.

    The stage is the one that declares ``type(config)`` in :data:`occgen.runtime.stage.STAGES`:

    * :class:`~occgen.ExtractConfig`, :class:`~occgen.ComposeConfig`, :class:`~occgen.RenderConfig`,
      :class:`~occgen.EmbedConfig`: the shard stages; ``options`` are those of
      :func:`occgen.runtime.stage.run_stage` (``workers``, ``engine``, ``ray_address``, ``overwrite``,
      ``command``, ``progress``; compose also takes ``cache_dir``); returns the folder's manifest.
    * :class:`~occgen.ApdcConfig`, :class:`~occgen.MrConfig`: train into ``out/apdc.pt`` or
      ``out/mr.pt`` (and its ``.metrics.json``), refusing an existing checkpoint unless
      ``overwrite=True``; returns the metrics.
    * :class:`~occgen.EvalConfig`: the evaluation's report files in ``out``; ``log``,
      ``progress``, ``overwrite`` and ``cache_dir`` as in :func:`occgen.evaluation.evaluate.evaluate`;
      returns the report.
    * :class:`~occgen.stages.export.ExportConfig`, :class:`~occgen.stages.preview.PreviewConfig`:
      an export's files and its ``_export.json`` (returned), or the contact sheet ``preview.png``.

    ``progress``, in every case, is an object of the protocol :mod:`occgen.core.progress` describes.
    """
    if not isinstance(out, (str, os.PathLike)) or not os.fspath(out).strip():
        raise InputError(f"the output must be a folder path, not {out!r}")
    return stage_for(config).run(config, str(out), **options)
