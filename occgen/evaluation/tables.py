"""Tables I and II from the probes: each method scored pair by pair into the per-pair table
(report/pairs.parquet), then the tables, the breakdowns by occlusion level and by way out, and the
full method's misses."""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..core.progress import Progress, plan
from . import active, direction, methods, misses, statistics, verification
from .names import level_prefix, method_prefix
from .paper import CLAIM
from .verification import squared_distance

#: the method whose misses the report breaks down: the paper's full method
FULL = CLAIM["method"]


class Scores:
    """The per-pair table as it fills, one column per figure of each method (in the order they
    are scored), and each method's accuracy against the first faces' embeddings."""

    def __init__(self, pairs: list, index: np.ndarray, valid: np.ndarray, failure: list[str], first_emb: np.ndarray,
                 fixed: float | None):
        self.same = np.array([p.same for p in pairs])
        self.valid, self.first_emb, self.fixed = valid, first_emb, fixed
        self.columns: dict[str, object] = {
            "pair": index.astype(np.int64), "fold": verification.fold_of(len(pairs)),
            "first": [p.first.key for p in pairs], "second": [p.second.key for p in pairs],
            "same": self.same, "failure": failure}
        self.curves: dict[str, dict] = {}  # for roc.png

    def accuracy(self, emb: np.ndarray, prefix: str) -> tuple[dict, np.ndarray]:
        """The accuracy of the second faces' embeddings ``emb`` (its row of a table) and which pairs
        it calls right; its distances, thresholds and calls go into the columns under ``prefix``."""
        dist = squared_distance(self.first_emb, emb)
        r = verification.verify(dist, self.same, self.valid, fixed=self.fixed)
        roc = verification.roc_figures(dist, self.same, self.valid)
        self.curves[prefix] = dict(roc.pop("curve"), auc=roc["auc"], impostors=roc["impostors"])
        self.columns[f"{prefix}_distance"] = np.where(self.valid, dist, np.nan)
        self.columns[f"{prefix}_threshold"] = r["threshold"]
        self.columns[f"{prefix}_correct"] = r["right"]
        return {"mean": r["mean"], "std": r["std"], "ci95": list(statistics.wilson_interval(r["right"])),
                "fold_thresholds": r["thresholds"], "roc": roc}, r["right"]


def table1(levels: tuple[float, ...], session: active.Session, scores: Scores, draw: Callable, figures: dict | None,
           log: Callable[[str], None], progress: Progress | None = None) -> tuple[dict, dict, dict]:
    """Table I: the probe occluded at each level, no movement; with the occlusion each level
    reached and the probes that could not be placed.  ``draw(level_of, tag)`` gives the probes;
    ``progress`` is planned in levels."""
    table, achieved, unplaced = {}, {}, {}
    bar = plan(progress, len(levels), "level", "table I")
    for li, level in enumerate(levels):
        probes, _ = draw(lambda i, rng, level=level: level, li + 1)
        key, prefix = f"{level:g}", level_prefix(level)
        table[key] = scores.accuracy(active.final_embeddings(session, probes, ("t1", li), active.stay(len(probes))),
                                     prefix)[0]
        scores.columns[f"{prefix}_occlusion"] = np.array([q.occlusion for q in probes])
        table[key]["paper"] = (figures["table1"].get(key) if figures else None)
        achieved[key] = float(np.mean([q.occlusion for q in probes if q.placed] or [0.0]))
        unplaced[key] = sum(not q.placed for q in probes)
        del probes  # before the next level's are drawn: thousands of occluders each
        log(f"table I  occlusion {level:.0%}: {table[key]['mean']:.4f} +- {table[key]['std']:.4f}")
        bar.advance(1)
    bar.close()
    return table, achieved, unplaced


def table2(steps: tuple[float, ...], trial: methods.Trial, scores: Scores, labels_of: tuple[str, ...],
           clean_emb: Callable[[], np.ndarray], figures: dict | None, log: Callable[[str], None],
           progress: Progress | None = None) -> dict:
    """Table II: each method of :mod:`occgen.evaluation.methods` that the models allow, at each
    step, on the same probes (one embedding cache), the clean probe and the oracle beside; the
    McNemar tests between methods, and the full method's misses.  ``progress`` is planned for each
    step in methods, each counted once as it runs and once as its views are scored."""
    session, probes = trial.session, trial.probes
    labels = np.array([q.label for q in probes])
    chosen = None
    if trial.models.get("apdc") is not None:
        chosen = methods.first_choice(trial)
        scores.columns["t2_apdc_choice"] = [labels_of[k] for k in chosen]
    fixed: dict = {}
    clean_row, clean_right = scores.accuracy(clean_emb(), "t2_clean")
    table, pairwise, right_by_step, final = {}, {}, {}, {}
    missed = {"method": FULL, "causes": list(misses.CAUSES), "steps": {}}
    for step in steps:
        runnable = methods.runnable(trial)
        bar = plan(progress, 2 * len(runnable), "method", f"table II step {step:g}")
        outcomes = methods.outcomes(trial, step, fixed, done=lambda m, bar=bar: bar.advance(1))
        rows, right = {}, {}
        for name, o in _by_method(outcomes, runnable, bar):
            prefix = method_prefix(step, name)
            rows[name], right[name] = scores.accuracy(active.final_embeddings(session, probes, "t2", o), prefix)
            rows[name].update(moves=float(o.moves[scores.valid].mean()), travel=float(o.travel[scores.valid].mean()))
            scores.columns[f"{prefix}_moves"], scores.columns[f"{prefix}_travel"] = o.moves.astype(np.int64), o.travel
        rows["clean"], right["clean"] = dict(clean_row, moves=0.0, travel=0.0), clean_right
        base, clean = rows["baseline"]["mean"], rows["clean"]["mean"]
        for name, row in rows.items():
            row["gap_recovered"] = float((row["mean"] - base) / (clean - base)) if clean - base > 1e-9 else None
            row["p_vs_baseline"] = statistics.mcnemar_exact(right[name], right["baseline"])
            row["p_vs_apdc_1"] = statistics.mcnemar_exact(right[name], right["apdc_1"]) if "apdc_1" in right else None
            row["paper"] = figures["table2"].get(name) if figures else None
            row["paper_gap_recovered"] = figures["gap_recovered"].get(name) if figures else None
        table[f"{step:g}"] = rows
        if FULL in outcomes and chosen is not None:
            along = np.einsum("ij,ij->i", outcomes[FULL].offsets, trial.move_set.vectors[labels])
            missed["steps"][f"{step:g}"] = misses.breakdown(right[FULL], right["oracle"], chosen, labels,
                                                            along, scores.columns["t2_needed"])
        pairwise[f"{step:g}"] = statistics.pairwise(right)
        right_by_step[f"{step:g}"] = right
        if not final:
            final = {"step": f"{step:g}", "outcomes": outcomes}  # the preview shows the first step
        bar.close()
        log(f"table II step {step:g}: " + ", ".join(f"{k} {v['mean']:.4f}" for k, v in rows.items()))
    return {"table2": table, "pairwise": pairwise, "right_by_step": right_by_step, "final": final,
            "misses": missed if missed["steps"] else None, "chosen": chosen, "labels": labels}


def _by_method(outcomes: dict, runnable: list, bar):
    """``outcomes``' (name, outcome) pairs in their order, the bar advanced as each method's last
    one has been scored (a method with none, as the closed loop of one round, at once)."""
    for method in runnable:
        for name in [n for n in outcomes if method.matches(n)]:
            yield name, outcomes[name]
        bar.advance(1)


def _bins(spread: tuple[float, float], width: float = 0.1) -> np.ndarray:
    """Bin edges over Table II's spread, ``width`` apart (the last bin takes what is left)."""
    lo, hi = spread
    edges = list(np.round(np.arange(lo, hi - 1e-9, width), 6)) + [hi]
    return np.asarray(edges, np.float64)


def _breakdown(groups: np.ndarray, names: list[str], per_pair: dict[str, np.ndarray]) -> dict:
    """Each method's accuracy in each group of pairs (``groups``: a group index per pair), with
    the group's pair count; an empty group's accuracy is None."""
    counts = [int((groups == g).sum()) for g in range(len(names))]
    return {"groups": names, "pairs": counts,
            "accuracy": {m: [float(np.mean(v[groups == g])) if counts[g] else None for g in range(len(names))]
                         for m, v in per_pair.items()}}


def by_group(spread: tuple[float, float], drawn: np.ndarray, labels: np.ndarray, move_set,
             right_by_step: dict, chosen: np.ndarray | None) -> dict:
    """Table II broken down by the level each probe was drawn at and by its true way out; the
    APDC's direction accuracy in each group, overall, and its confusion with its wrong calls by
    kind (:mod:`.direction`)."""
    labels_of = move_set.names
    edges = _bins(spread)
    level_names = [f"{100 * a:g}-{100 * b:g}%" for a, b in zip(edges[:-1], edges[1:])]
    level_group = np.clip(np.digitize(drawn, edges[1:-1]), 0, len(level_names) - 1)
    way_out_names = [name for k, name in enumerate(labels_of) if (labels == k).any()]
    way_out_group = np.array([way_out_names.index(labels_of[k]) for k in labels])
    by_level = {"bins": level_names, "of": "the level each probe was drawn at (t2_level)", "steps": {}}
    by_way_out = {"directions": way_out_names, "steps": {}}
    for step, right in right_by_step.items():
        by_level["steps"][step] = _breakdown(level_group, level_names, right)
        by_way_out["steps"][step] = _breakdown(way_out_group, way_out_names, right)
    direction_accuracy = confusion = None
    if chosen is not None:
        hit = {"apdc": chosen == labels}
        by_level["apdc_direction_accuracy"] = _breakdown(level_group, level_names, hit)["accuracy"]["apdc"]
        by_way_out["apdc_direction_accuracy"] = _breakdown(way_out_group, way_out_names, hit)["accuracy"]["apdc"]
        direction_accuracy = float(hit["apdc"].mean())
        matrix = direction.confusion(labels, chosen, len(move_set))
        confusion = {"labels": list(labels_of), "matrix": matrix.tolist(),
                     "rows": "the true shortest way out", "columns": "the APDC's choice",
                     **{k: v for k, v in direction.from_confusion(matrix, move_set).items()
                        if k in ("wrong", "wrong_by_kind", "wrong_share_by_kind")}}
    return {"by_level": by_level, "by_way_out": by_way_out, "direction_accuracy": direction_accuracy,
            "confusion": confusion}
