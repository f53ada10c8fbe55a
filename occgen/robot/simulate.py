"""The robot's loop played where a person can watch it (``occgen simulate``): faces occluded as eval
occludes its probes, the camera model moving the view, the policy deciding at each step.

For each face: an occluder drawn at a level from ``--spread`` (as Table II draws its probes), then
up to ``--rounds`` rounds of the closed loop. Each round the policy looks (:meth:`Policy.decide`);
when it says a move, the camera makes a trial move of ``--step``, the MR reads the two views
(:meth:`Policy.after_trial`) and the camera makes the rest of the move (with a signed MR: on, back
past the start, or, where the trial's axis does not clear, a second look off that axis and a second
trial from where the first left the camera). After the first round a
move is kept only when the APDC's probability of none rises after it (the rule fitted at training
time), else the camera goes back and stops. This is Table II's closed loop, view for view
(:func:`play` is checked against :func:`occgen.evaluation.active.run_apdc_mr`).

``OUT/simulate.png`` is the contact sheet, a row for each face: every view the camera saw, with
the decision made on it. ``OUT/simulate.json``, written last, holds the same: for each face its
true way out and needed move, each step's view and decision, and where the camera ended.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from .. import storage
from ..core import imageio
from ..core.config import Config, seed_setting, setting
from ..core.errors import InputError
from ..evaluation import active
from ..evaluation.probes import Objects, measure_of, probe_distribution
from ..inputs.faces import align
from ..runtime.output import check_apart, committed_files
from ..runtime.stage import Stage
from ..sim import camera, template
from ..sim.template import MEASURES
from ..stages.preview import COLOURS, caption, grid
from .onnx import OnnxPolicy
from .policy import ActivePolicy, Policy

SHEET, RECORD = "simulate.png", "simulate.json"
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass(frozen=True)
class SimulateConfig(Config):
    takes_urls = frozenset()
    models: str = setting(help="The folder occgen train wrote apdc.pt and mr.pt into (or occgen export-models "
                               "wrote its ONNX files into).", kind="path", metavar="DIR")
    faces: str = setting(help="Faces to occlude: a folder of photos (Name/Name_NNNN.jpg, aligned with dlib) or of "
                              "aligned 112x112 crops.", kind="path", metavar="DIR")
    objects: str = setting(help="An objects folder (occgen extract), the occluders.", kind="path", metavar="DIR")
    object_split: str = setting("val", "Split of the occluding objects.", kind="str", choices=("train", "val"),
                                option="--split")
    n: int = setting(8, "Faces to play the loop on (the first N of the folder, in name order).", kind="int", min=1,
                     max=256)
    spread: tuple[float, float] = setting((0.2, 0.6), "Occlusion range a:b each face's level is drawn from.",
                                          kind="range", min=0, max=1, min_open=True, max_open=True)
    step: float = setting(8.0, "The trial move, in camera units.", kind="float", min=0, max=1000, min_open=True)
    rounds: int = setting(3, "Rounds of the closed loop, at most.", kind="int", min=1, max=10)
    seed: int = seed_setting("Seed of the occluders.")
    occlusion_of: str | None = setting(None, "What the level is a fraction of: image or region (default: the "
                                              "APDC's training scenes' measure, else image).", kind="str",
                                       choices=MEASURES)
    occluders: tuple[int, int] = setting((1, 1), "Objects per face, N or a range A-B.", kind="counts", min=1, max=3)
    gain = None  # the probes' gain and scale follow the APDC's training scenes, as eval's defaults do
    scale = None


@dataclass
class Step:
    what: str  # look, trial or back
    offset: tuple[float, float]
    answer: dict


def play(policy: Policy, view_at: Callable[[np.ndarray], np.ndarray], step: float, rounds: int) -> tuple:
    """The closed loop from offset 0: the camera's final offset and each step (see the module).
    ``view_at(offset)`` renders the aligned view the camera sees from there."""
    offset = np.zeros(2)
    steps: list[Step] = []
    rule = policy.loop_rule or {}
    names = policy.move_set.names
    for round_ in range(rounds):
        view = view_at(offset)
        decision = policy.decide(view, first_round=round_ == 0)
        steps.append(Step("look", tuple(offset), decision.to_dict()))
        if decision.stop:
            break
        vector = policy.move_set.vectors[names.index(decision.move)]
        before, none_before = offset.copy(), float(policy.log_probabilities(view[None])[0, 0])
        trial = offset + vector * step
        there = view_at(trial)
        distance = policy.after_trial(view, there)
        steps.append(Step("trial", tuple(trial), distance.to_dict()))
        if distance.ask_again:  # a signed MR: this axis does not clear; from the trial's view, off it
            decision = policy.decide(there, off_axis_of=decision.move)
            steps.append(Step("look", tuple(trial), decision.to_dict()))
            offset, vector = trial, policy.move_set.vectors[names.index(decision.move)]
            trial = offset + vector * step
            distance = policy.after_trial(there, view_at(trial), may_ask_again=False)  # once, as eval does
            steps.append(Step("trial", tuple(trial), distance.to_dict()))
        offset = offset + vector * (step * distance.move)
        if round_ > 0 and rule.get("accept_only_if_none_rises"):
            none_after = float(policy.log_probabilities(view_at(offset)[None])[0, 0])
            if none_after <= none_before:  # the move did not clear it: back, and stop
                steps.append(Step("back", tuple(before), {"none_before": none_before, "none_after": none_after}))
                offset = before
                break
    return offset, steps


def _faces(folder: str, n: int) -> list[tuple[str, np.ndarray]]:
    target = storage.folder(folder)
    names = sorted(e.name for e in target.tree(2) if e.kind == "file" and e.name.lower().endswith(IMAGE_SUFFIXES))
    faces = []
    for name in names:
        try:
            faces.append((name, align.canonical(imageio.decode_rgb(target.read(name, "face")))))
        except (align.NoFace, imageio.BadImage):
            continue  # a photo without a face is passed over
        if len(faces) == n:
            break
    if not faces:
        raise InputError(f"{folder}: no image with a face found")
    return faces


def _load(models: str) -> Policy:
    if storage.folder(models).entry("policy.json") is not None:
        return OnnxPolicy(models)
    return ActivePolicy(models)


def _tile(view: np.ndarray, step: Step, names) -> np.ndarray:
    big = cv2.resize(view, (224, 224), interpolation=cv2.INTER_NEAREST)
    a = step.answer
    if step.what == "look":
        colour = COLOURS.get(names.index(a["move"]), (30, 30, 30))
        lines = [f"{a['move']} p={a['probability']:.2f}" + (" stop" if a["stop"] else ""),
                 f"at ({step.offset[0]:.1f}, {step.offset[1]:.1f})"]
    elif step.what == "trial":
        colour, lines = (30, 30, 30), [f"trial: ratio {a['ratio']:.2f}", f"go {a['move']:.2f} trials in all"]
    else:
        colour, lines = (200, 40, 40), ["none did not rise:", "back, and stop"]
    return caption(big, lines, colour)


def simulate(cfg: SimulateConfig, out: str, *, overwrite: bool = False) -> dict:
    """Play the loop on ``cfg.n`` faces; write the contact sheet and the record into ``out``."""
    check_apart(out, [cfg.models, cfg.faces, cfg.objects])
    policy = _load(cfg.models)
    checkpoint = getattr(policy, "checkpoint", None)  # the ONNX export keeps no scene distribution
    measure, _ = measure_of(cfg, checkpoint)
    cfg = cfg.replace(occlusion_of=measure)
    settings, _ = probe_distribution(cfg, (checkpoint or {}).get("scene_distribution"), policy.move_set)
    objects = Objects(cfg.objects, cfg.object_split)
    names = policy.move_set.names
    episodes, rows = [], []
    for i, (name, face) in enumerate(_faces(cfg.faces, cfg.n)):
        rng = np.random.default_rng([cfg.seed, 11, i])
        probe = active.make_probe(face, float(rng.uniform(*cfg.spread)), rng, settings, objects, policy.move_set)

        def view_at(offset, probe=probe):
            return camera.view(probe.scene, (float(offset[0]), float(offset[1])), with_mask=False)[0]

        final, steps = play(policy, view_at, cfg.step, cfg.rounds)
        episodes.append({"face": name, "occlusion": probe.occlusion, "way_out": names[probe.label],
                         "needed": probe.needed, "steps": [s.__dict__ for s in steps],
                         "final_offset": [float(final[0]), float(final[1])]})
        tiles = [_tile(view_at(np.asarray(s.offset)), s, names) for s in steps]
        tiles.append(caption(cv2.resize(view_at(final), (224, 224), interpolation=cv2.INTER_NEAREST),
                             [f"final ({final[0]:.1f}, {final[1]:.1f})", f"way out {names[probe.label]} "
                              f"{probe.needed:.1f}"], (30, 30, 30)))
        rows.append(tiles)
    columns = max(len(r) for r in rows)
    blank = np.full_like(rows[0][0], 235)
    sheet = grid([t for r in rows for t in r + [blank] * (columns - len(r))], columns)
    record = {"models": storage.spelled(cfg.models, resolve=True), "step": cfg.step, "rounds": cfg.rounds,
              "spread": list(cfg.spread), "seed": cfg.seed, "episodes": episodes,
              "template": list(template.size())}
    with committed_files(out, STAGE, overwrite=overwrite) as target:
        target.put(SHEET, imageio.encode_png(sheet))
        target.put(RECORD, (json.dumps(record, indent=1) + "\n").encode())  # last
    return record


STAGE = Stage("simulate", SimulateConfig, simulate, output="committed", record=RECORD,
              claims=lambda name: (storage.base_of_temporary(name) or name) in (SHEET, RECORD))
