"""``occgen.run(config, out)``: any stage, by its config, the way the CLI runs it."""

from __future__ import annotations

import inspect
import os

from .core.config import WORKERS_MAX
from .core.errors import ConfigError, InputError
from .runtime.engine import ENGINES
from .runtime.stage import run_stage, stage_for


def _text_or_none(v) -> bool:
    return v is None or isinstance(v, str)


#: what each option of :func:`run` takes, and its words for a value it does not
OPTIONS = {
    "workers": (lambda v: isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= WORKERS_MAX,
                f"must be a whole number in [1, {WORKERS_MAX}]"),
    "overwrite": (lambda v: isinstance(v, bool), "must be True or False"),
    "progress": (lambda v: v is None or callable(getattr(v, "plan", None)),
                 "must be None or an object with plan(total, unit, desc) (occgen.core.progress)"),
    "engine": (lambda v: isinstance(v, str) and v in ENGINES.names(), "must be one of " + ", ".join(ENGINES.names())),
    "ray_address": (_text_or_none, "must be None or an address"),
    "command": (_text_or_none, "must be None or text"),
    "cache_dir": (lambda v: v is None or isinstance(v, (str, os.PathLike)), "must be None or a folder path"),
    "log": (callable, "must be a function of one line of text"),
    "name": (lambda v: isinstance(v, str) and v.strip() != "", "must be a name"),
    "face_cache": (lambda v: isinstance(v, bool), "must be True or False"),
    "beside_inputs": (lambda v: isinstance(v, bool), "must be True or False"),
}


def _check_options(stage, options: dict) -> None:
    """Refuse, as the CLI's option checks do, an option ``stage`` does not take or a value of the
    wrong type, before anything runs."""
    parameters = list(inspect.signature(stage.run).parameters.values())[2:]
    taken = {p.name for p in parameters if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    if any(p.kind == p.VAR_KEYWORD for p in parameters):  # a shard stage: run_stage's options
        taken |= {p.name for p in inspect.signature(run_stage).parameters.values()
                  if p.kind == p.KEYWORD_ONLY} - {"inputs", "seed"}
    unknown = sorted(set(options) - taken)
    if unknown:
        raise InputError(f"occgen.run: {stage.name} takes no option {', '.join(map(repr, unknown))} "
                         f"(it takes {', '.join(sorted(taken))})")
    for name, value in options.items():
        good, words = OPTIONS.get(name, (lambda v: True, ""))
        if not good(value):
            raise ConfigError(name, value, words)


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
      ``progress``, ``overwrite``, ``cache_dir``, ``workers`` and ``face_cache`` as in :func:`occgen.evaluation.evaluate.evaluate`;
      returns the report.
    * :class:`~occgen.stages.export.ExportConfig`, :class:`~occgen.stages.preview.PreviewConfig`:
      an export's files and its ``_export.json`` (returned), or the contact sheet ``preview.png``.
    * :class:`~occgen.stages.hub.HubConfig`: the tables laid out as one Hugging Face dataset
      repository (a config a table, train and validation splits), its ``README.md`` last; returns
      what the card records.

    ``progress``, in every case, is an object of the protocol :mod:`occgen.core.progress` describes.
    """
    if not isinstance(out, (str, os.PathLike)) or not os.fspath(out).strip():
        raise InputError(f"the output must be a folder path, not {out!r}")
    stage = stage_for(config)
    _check_options(stage, options)
    return stage.run(config, str(out), **options)
