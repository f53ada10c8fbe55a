"""``occgen eval``: the paper's Table I (accuracy against occlusion) and Table II (accuracy after
each active-perception policy), written as report.json, report.md, a plot and a preview sheet.

The run: the pairs read, the models loaded, the faces aligned and the probes drawn
(:mod:`.probes`), each method scored (:mod:`.tables`), the report written (:mod:`.report`)."""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .. import storage
from ..core.errors import OccgenWarning
from ..core.progress import Progress
from ..inputs.objectpack import default_cache_dir
from ..models import recognizers
from ..models.checkpoints import (
    CheckpointError,
    apdc_model,
    check_recognizer,
    checkpoint_file,
    load_checkpoint,
    load_mr,
    move_set_of,
)
from ..models.device import resolve
from ..runtime import output
from ..runtime.stage import Stage
from ..sim import moves
from . import active, direction, methods, paper, protocols, statistics, tables
from . import report as reporting
from .aligned import align_faces
from .config import EvalConfig
from .probes import Objects, draw_probes, measure_of, probe_distribution

__all__ = ["EvalConfig", "evaluate", "recognizer_spec", "recognizer_options", "threshold_of"]


@dataclass
class Models:
    """The evaluation's models: the APDC (its map, the scenes it was trained on, the closed loop's
    rule it was fitted with) and the MRs, each None when not given; and how each was made (for the
    report: its file, training seed and precision, its features' precision)."""

    apdc: object = None
    mr: object = None
    compare_mr: object = None
    feature_map: str | None = None
    trained_on: dict | None = None
    loop_rule: dict | None = None
    records: dict = field(default_factory=dict)

    def networks(self) -> dict:
        """The models by the names Table II's methods need them by."""
        return {"apdc": self.apdc, "mr": self.mr, "compare_mr": self.compare_mr}


def _load_models(cfg: EvalConfig, rec, ck: dict | None) -> Models:
    """The APDC (of checkpoint ``ck``, read from ``cfg.apdc``) and the MRs."""
    apdc = mr = None
    feature_map = trained_on = loop_rule = None
    if ck is not None:
        check_recognizer(ck, cfg.apdc, rec.id)
        apdc = apdc_model(ck, cfg.apdc)
        feature_map = ck["feature_map"]
        trained_on = ck.get("scene_distribution")
        loop_rule = ck.get("loop_rule")
        if feature_map not in rec.map_names() or list(rec.map_shape(feature_map)) != list(ck["input_shape"]):
            raise CheckpointError(f"{cfg.apdc} reads map {feature_map} {ck['input_shape']}, which {rec.id} does not give")
    checkpoints = {"apdc": (cfg.apdc, ck)}
    compare = None
    if cfg.mr:
        mr, mr_ck = load_mr(cfg.mr)
        checkpoints["mr"] = (cfg.mr, mr_ck)
    if cfg.compare_mr:
        compare, compare_ck = load_mr(cfg.compare_mr)
        checkpoints["compare_mr"] = (cfg.compare_mr, compare_ck)
    records = {kind: {"file": Path(path).name, "seed": (c.get("config") or {}).get("seed"),
                      "precision": (c.get("metrics") or {}).get("precision"),
                      "features_precision": (c.get("metrics") or {}).get("features_precision")}
               for kind, (path, c) in checkpoints.items() if c is not None}
    return Models(apdc, mr, compare, feature_map, trained_on, loop_rule, records)


def recognizer_spec(cfg: EvalConfig, apdc_checkpoint: dict | None = None) -> str:
    """The recognizer the evaluation runs: ``--recognizer``, else the APDC checkpoint's (read from
    ``cfg.apdc`` unless given), else the default."""
    if cfg.recognizer:
        return cfg.recognizer
    if cfg.apdc:
        return (apdc_checkpoint or load_checkpoint(cfg.apdc, "apdc")).get("recognizer") or recognizers.DEFAULT
    return recognizers.DEFAULT


def recognizer_options(cfg: EvalConfig, apdc_checkpoint: dict | None) -> dict:
    """How to feed the recognizer: the options given, else, when eval runs the APDC's own
    recognizer, the options it was embedded with (as its checkpoint records them)."""
    given = {k: v for k, v in cfg.recognizer_options.items() if v is not None}
    if given or cfg.recognizer or apdc_checkpoint is None:
        return dict(cfg.recognizer_options)
    return dict(apdc_checkpoint.get("recognizer_options") or {})


def evaluate(cfg: EvalConfig, out_dir: str, log: Callable[[str], None] = lambda s: None,
             progress: Progress | None = None, overwrite: bool = False,
             cache_dir: str | None = None, workers: int = 1, face_cache: bool = True) -> dict:
    """Run the evaluation; write the report files into ``out_dir`` and return the report.

    ``out_dir`` is locked for the run and must be apart from the inputs.  A report there that a
    different config made is refused unless ``overwrite``; one made by the same config is made again.
    Neither the report folder nor the cache folder (``cache_dir``, for the object pack) may be or
    hold an input: the pair list, the photos, the objects, the checkpoints' folders.  ``progress``
    (:mod:`occgen.core.progress`) is planned in photos as the faces are aligned.

    ``workers`` processes align the photos; the aligned faces are kept in the cache folder by each
    photo's fingerprint (:mod:`.aligned`) and read back by the next evaluation of the same photos,
    unless ``face_cache`` is False.  Neither changes a figure of the report.
    """
    cfg = cfg.replace(apdc=checkpoint_file(cfg.apdc, "apdc"), mr=checkpoint_file(cfg.mr, "mr"),
                      compare_mr=checkpoint_file(cfg.compare_mr, "mr"))  # a file, or the folder train wrote
    output.check_apart(out_dir, [cfg.pairs, cfg.images, cfg.objects])
    for model in (cfg.apdc, cfg.mr, cfg.compare_mr):  # the report never lands among or above the checkpoints
        if model:
            output.check_apart_from_checkpoint(out_dir, model)
    cache = str(cache_dir or default_cache_dir())
    output.check_apart(cache, [cfg.pairs, cfg.images, cfg.objects])
    output.check_cache_apart(cache, out_dir)

    def make(folder: Path) -> dict:
        report = _evaluate(cfg, folder, log, progress, cache, workers, face_cache)
        files = {k: str(storage.join(out_dir, Path(v).name)) for k, v in report["files"].items()}
        if files != report["files"]:  # made in a staging folder: the report names where its files land
            report["files"] = files
            storage.write_whole(folder / "report.json", reporting.report_json(report))
        return report

    return output.write_files(out_dir, STAGE, make, config=cfg.to_dict(), overwrite=overwrite)


def threshold_of(cfg: EvalConfig, apdc_checkpoint: dict | None) -> tuple[float | None, dict]:
    """The fixed threshold ``cfg.threshold`` asks for (None: the 10-fold protocol chooses one per
    fold), and what the report says of it."""
    if cfg.threshold == "auto":
        return None, {"kind": "auto", "rule": "each fold's threshold is the most accurate on the other nine folds"}
    if cfg.threshold == "train":

        chosen = (apdc_checkpoint or {}).get("verification_threshold") or {}
        if chosen.get("value") is None:
            raise CheckpointError(f"{cfg.apdc} records no verification threshold ("
                                  + (chosen.get("why") or "it was trained before train apdc chose one")
                                  + "); train it again, or pass --threshold auto or a number")
        return float(chosen["value"]), {"kind": "train", **chosen}
    return float(cfg.threshold), {"kind": "fixed", "value": float(cfg.threshold)}


def _evaluate(cfg: EvalConfig, out: Path, log, progress, cache_dir: str | None = None, workers: int = 1,
              face_cache: bool = True) -> dict:
    started = time.perf_counter()
    clock = _Clock()
    pairs = protocols.read_pairs(cfg.protocol, cfg.pairs, cfg.images)
    skipped = list(getattr(pairs, "skipped", []))
    pair_warnings = list(getattr(pairs, "warnings", []))
    for reason in skipped:
        log(f"skipped: {reason}")
    for line in pair_warnings:
        warnings.warn(line, OccgenWarning, stacklevel=2)
    index = np.arange(len(pairs))  # each pair's place in the protocol's list: its probes' seed
    if cfg.max_pairs and cfg.max_pairs < len(pairs):
        index = statistics.balanced_subset(np.array([p.same for p in pairs]), cfg.max_pairs)
        pairs = [pairs[i] for i in index]
    placement = resolve(cfg.device, cfg.precision)
    apdc_checkpoint = load_checkpoint(cfg.apdc, "apdc") if cfg.apdc else None  # read once
    asked = cfg  # the config as given, which the report records
    measure, measure_warning = measure_of(cfg, apdc_checkpoint)
    cfg = cfg.replace(occlusion_of=measure)
    if measure_warning:
        warnings.warn(measure_warning, OccgenWarning, stacklevel=2)
        pair_warnings.append(measure_warning)
    # the moves: the APDC's classes (the way out of each probe is the shortest over them)
    move_set = move_set_of(apdc_checkpoint) if apdc_checkpoint else moves.AXIS
    labels_of = move_set.names
    fixed, threshold_info = threshold_of(cfg, apdc_checkpoint)
    rec = recognizers.load(recognizer_spec(cfg, apdc_checkpoint), placement=placement,
                           **recognizer_options(cfg, apdc_checkpoint))
    for note in rec.notes:
        log(f"{rec.id}: {note}")
    models = _load_models(cfg, rec, apdc_checkpoint)
    feature_map = models.feature_map
    objects = Objects(cfg.objects, cfg.object_split, cache_dir)
    settings, distribution = probe_distribution(cfg, models.trained_on, move_set)
    session = active.Session(rec, feature_map, models.apdc, models.mr, cfg.mirror, device=placement.device,
                             move_set=move_set, apdc_mirror=cfg.apdc_mirror, axis_retry=cfg.axis_retry)

    clock.lap("setup")
    faces, how_found, alignment, kept = align_faces(pairs, cfg.centre_fallback, progress, workers,
                                                    cache_dir if face_cache else None)
    if kept["reused"]:
        log(f"faces: {kept['reused']} aligned before, read from the cache; {kept['aligned']} aligned now")
    valid = np.array([faces[p.first.key] is not None and faces[p.second.key] is not None for p in pairs])
    if not valid.any():
        raise protocols.ProtocolError("no pair has both faces found; check --images")
    blank = np.zeros((112, 112, 3), np.uint8)

    def aligned(key: tuple) -> np.ndarray:  # key: active.face_key(face key); a face not found embeds as blank
        face = faces[key[1]]
        return face if face is not None else blank

    def draw(level_of: Callable[[int, np.random.Generator], float], tag: int) -> tuple[list, np.ndarray]:
        t = time.perf_counter()
        try:
            return draw_probes(pairs, index, faces, cfg.seed, settings, objects, move_set, level_of, tag)
        finally:
            clock.drawn += time.perf_counter() - t

    figures = paper.figures(cfg.protocol)
    # the per-pair table (report/pairs.parquet): one row per pair, columns added as methods are scored
    failure = ["" if valid[i] else "; ".join(f"{role} face {how_found[f.key].replace('_', ' ')}"
                                             for role, f in (("first", p.first), ("second", p.second))
                                             if faces[f.key] is None) for i, p in enumerate(pairs)]
    clock.lap("align")
    first_emb = session.features([active.face_key(p.first.key) for p in pairs], aligned, reads=False)[0]
    scores = tables.Scores(pairs, index, valid, failure, first_emb, fixed)
    clock.lap("first faces")
    table1, achieved, unplaced = tables.table1(cfg.levels, session, scores, draw, figures, log, progress)
    clock.lap("table I")

    # Table II: occlusion spread over cfg.spread, then each policy at each step
    probes, drawn = draw(lambda i, rng: float(rng.uniform(*cfg.spread)), 0)
    unplaced["table2"] = sum(not q.placed for q in probes)
    scores.columns.update(t2_level=drawn, t2_occlusion=np.array([q.occlusion for q in probes]),
                          t2_placed=np.array([q.placed for q in probes]),
                          t2_way_out=[labels_of[q.label] for q in probes], t2_needed=np.array([q.needed for q in probes]))
    trial = methods.Trial(session, probes, move_set, models.networks(), cfg.apdc_steps, cfg.mr_rounds,
                          models.loop_rule)
    t2 = tables.table2(cfg.steps, trial, scores, labels_of,
                       lambda: session.features([active.face_key(p.second.key) for p in pairs], aligned, reads=False)[0], figures, log,
                       progress)
    clock.lap("table II")
    groups = tables.by_group(cfg.spread, drawn, t2["labels"], move_set, t2["right_by_step"], t2["chosen"])
    report = {
        "protocol": cfg.protocol, "pairs": len(pairs), "pairs_failed": int((~valid).sum()),
        "failed_pairs": [int(index[i]) for i in range(len(pairs)) if not valid[i]][:100],
        "lines_skipped": len(skipped), "skipped": skipped[:100],
        "pair_warnings": pair_warnings,
        "occlusion_of": cfg.occlusion_of, "recognizer": rec.id, "recognizer_notes": list(rec.notes),
        "feature_map": feature_map, "device": placement.kind, "precision": rec.precision, "seed": cfg.seed,
        "threshold": threshold_info, "models": models.records,
        "table1": table1, "table1_achieved_occlusion": achieved, "table2": t2["table2"],
        "table2_mean_occlusion": float(np.mean([q.occlusion for q in probes if q.placed] or [0.0])),
        "table2_by_level": groups["by_level"], "table2_by_way_out": groups["by_way_out"],
        "probes_not_placed": unplaced, "probe_distribution": distribution, "alignment": alignment,
        "alignment_cache": kept,
        "apdc_direction_accuracy": groups["direction_accuracy"], "apdc_confusion": groups["confusion"],
        "apdc_validation": direction.validation((apdc_checkpoint or {}).get("metrics"), move_set),
        "apdc_other_ways_out": None if t2["chosen"] is None else
        direction.other_ways_out(t2["labels"], t2["chosen"], [q.distances for q in probes]),
        "pairwise": t2["pairwise"], "table2_misses": t2["misses"],
        "closed_loop_rule": models.loop_rule if cfg.mr_rounds > 1 and models.mr is not None else None,
        "views_embedded": session.computed, "views_reused": session.reused,
        "paper": figures, "config": asked.to_dict(), "seconds": round(time.perf_counter() - started, 2),
        "seconds_by_part": clock.parts(),
    }
    reporting.write_all(report, out, pairs=pairs, faces=faces, probes=probes, final=t2["final"],
                        columns=scores.columns, curves=scores.curves)
    return report


class _Clock:
    """Where the evaluation's time goes: seconds per part, in the order the parts ran, with the
    probes' drawing counted apart from the tables it was drawn for."""

    def __init__(self):
        self.mark, self.laps, self.drawn, self._drawn_at_mark = time.perf_counter(), {}, 0.0, 0.0

    def lap(self, part: str) -> None:
        now = time.perf_counter()
        self.laps[part] = now - self.mark - (self.drawn - self._drawn_at_mark)
        self.mark, self._drawn_at_mark = now, self.drawn

    def parts(self) -> dict:
        return {k: round(v, 2) for k, v in {**self.laps, "probes drawn": self.drawn}.items()}


STAGE = Stage("eval", EvalConfig, evaluate, output="files", record="report.json",
              sidecars=(r"report\.md", r"pairs\.parquet", r"accuracy\.png", r"roc\.png", r"preview\.png"))
