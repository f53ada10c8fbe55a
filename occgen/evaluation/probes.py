"""The probes: the val objects that occlude the pairs' second faces, and the occluder settings
they are drawn with (the measure and sizes of the APDC's training scenes, else
compose's defaults).  A pair's probes are seeded by its place in the protocol's list, so they do
not depend on which pairs are evaluated beside it."""

from __future__ import annotations

import json
from dataclasses import replace
from functools import lru_cache
from typing import Callable

import numpy as np

from ..core import imageio
from ..inputs.objects import load_objects
from ..sim import moves
from ..sim.scene import DEFAULTS, SCALES, SceneSettings, recorded
from . import active
from .config import EvalConfig

#: the stage number in the probes' seeds
EVAL_STAGE = 3


class Objects:
    """Val objects decoded on first use, from their pack in the cache folder."""

    def __init__(self, folder: str, split: str, cache_dir: str | None = None):
        self.bank = load_objects(folder, split)
        self.bank.open_pack(cache_dir)
        # the decoded objects, this evaluation's own: a cache on the class would keep every
        # evaluation's objects (and the evaluation) alive as long as the process
        self._decoded = lru_cache(maxsize=4096)(lambda j: imageio.decode_any(self.bank.png(j)))

    def __len__(self) -> int:
        return len(self.bank)

    def __getitem__(self, j: int) -> np.ndarray:
        return self._decoded(j)


#: the compose settings the probes' occluders are drawn with (their measure is eval's own)
PROBE_SETTINGS = ("gain", "scale", "across", "soften", "tolerance", "max_rescales", "max_redraws")


#: the measure when neither the option nor an APDC says (compose's default too)
DEFAULT_MEASURE = "image"


def measure_of(cfg: EvalConfig, apdc_checkpoint: dict | None) -> tuple[str, str | None]:
    """The occlusion measure of the evaluation and a warning, or None: ``--occlusion-of`` when
    given, else the measure of the APDC's training scenes (as its checkpoint records them; scenes
    composed before the choice existed measured the face region), else :data:`DEFAULT_MEASURE`.
    A measure given that differs from the APDC's training scenes' is used, with a warning: the
    models then meet occluders of other sizes than they were trained on."""
    trained = None  # unknown without an APDC, or when its scenes folder was gone as it was trained
    if apdc_checkpoint is not None and apdc_checkpoint.get("scene_distribution"):
        trained = recorded(apdc_checkpoint["scene_distribution"], "occlusion_of")
    if cfg.occlusion_of is None:
        return trained or DEFAULT_MEASURE, None
    if trained is not None and trained != cfg.occlusion_of:
        return cfg.occlusion_of, (f"--occlusion-of {cfg.occlusion_of} differs from the measure the APDC's training "
                                  f"scenes were composed under ({trained}): the probes' occluders are sized for "
                                  f"{cfg.occlusion_of}, not as the models were trained")
    return cfg.occlusion_of, None


def probe_distribution(cfg: EvalConfig, trained_on: dict | None,
                       move_set: moves.MoveSet = moves.AXIS) -> tuple[SceneSettings, dict]:
    """The occluder settings of the probes: the APDC's training scenes' (``trained_on``, from its
    checkpoint), with ``gain`` and ``scale`` of the config put over them, else compose's
    defaults, and eval's own measure and ``occluders``; and, for the report, every value used and
    where it came from."""
    measure = cfg.occlusion_of or DEFAULT_MEASURE  # a config not yet resolved by measure_of
    same_measure = recorded(trained_on, "occlusion_of") == measure
    base = {k: v for k, v in (trained_on or {}).items() if k in PROBE_SETTINGS} if same_measure else {}
    given = {k: getattr(cfg, k) for k in ("gain", "scale") if getattr(cfg, k) is not None}
    defaults = {k: DEFAULTS[k] if k != "scale" else SCALES[measure] for k in PROBE_SETTINGS}
    used = {k: tuple(v) if isinstance(v, list) else v for k, v in {**defaults, **base, **given}.items()}
    settings = SceneSettings(**used, occlusion_of=measure, moves=move_set.name, occluders=cfg.occluders)
    used["occluders"] = cfg.occluders
    given = {**given, **({"occluders": cfg.occluders} if cfg.occluders != (1, 1) else {})}
    source = {k: "option" if k in given else "the APDC's training scenes" if k in base else "compose's default"
              for k in used}
    return settings, {"values": json.loads(json.dumps(used)), "source": source}


def draw_probes(pairs: list, index: np.ndarray, faces: dict, seed: int, settings: SceneSettings, objects: Objects,
                move_set: moves.MoveSet, level_of: Callable[[int, np.random.Generator], float], tag: int
                ) -> tuple[list, np.ndarray]:
    """One probe of each pair's second face at the level ``level_of(i, rng)`` gives, seeded by the
    pair's place in the protocol's list (``index``) and ``tag`` (Table I's level, or Table II); a
    face not found is a blank crop."""
    blank = np.zeros((112, 112, 3), np.uint8)
    probes, levels = [], []
    for i, p in enumerate(pairs):
        rng = np.random.default_rng([seed, EVAL_STAGE, int(index[i]), tag])
        face = faces[p.second.key] if faces[p.second.key] is not None else blank
        levels.append(level_of(i, rng))
        probes.append(replace(active.make_probe(face, levels[-1], rng, settings, objects, move_set), face=p.second.key))
    return probes, np.asarray(levels)
