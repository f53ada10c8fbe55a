"""The report's figures: accuracy.png (Table I and each Table II step) and roc.png, drawn with
matplotlib when it is installed, and preview.png (probes and the views each method reached)."""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np

from .. import storage
from ..sim import camera, moves
from ..stages.preview import caption, grid
from .names import level_prefix, method_name, method_prefix, short_name


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def _title(report: dict) -> str:
    return (f"{report['protocol'].upper()}: {report['pairs']} pairs, recognizer {report['recognizer']}, "
            f"occlusion of the {'crop' if report.get('occlusion_of') == 'image' else 'face region'}")


def _save(fig, plt, path: Path) -> None:
    image = io.BytesIO()
    fig.savefig(image, dpi=110, format="png")
    plt.close(fig)
    storage.write_whole(path, image.getvalue())


def _interval(rows: list[dict]) -> list[list[float]]:
    """Error bars from each row's mean to its 95% interval's ends.  The mean is the 10-fold one and
    the interval is over the pairs, so with folds of unequal size the mean can fall outside it: the
    bar on that side is then empty, never negative."""
    return [[100 * max(0.0, r["mean"] - r["ci95"][0]) for r in rows],
            [100 * max(0.0, r["ci95"][1] - r["mean"]) for r in rows]]


def plot(report: dict, path: Path) -> bool:
    """Table I (accuracy against occlusion) and one small panel per Table II step, every error bar a
    95% interval (Wilson, over the pairs), the paper's figures as a reference series."""
    plt = _pyplot()
    if plt is None:
        return False
    steps = list(report["table2"])
    fig, axes = plt.subplots(1, 1 + len(steps), figsize=(4.2 + 3.4 * len(steps), 4.2), squeeze=False)
    a = axes[0][0]
    t1 = report["table1"]
    levels = [float(k) * 100 for k in t1]
    a.errorbar(levels, [100 * v["mean"] for v in t1.values()], yerr=_interval(list(t1.values())), marker="o",
               capsize=3, label="occgen")
    paper_t1 = [(lv, v["paper"]) for lv, v in zip(levels, t1.values()) if v.get("paper") is not None]
    if paper_t1:
        a.plot(*zip(*paper_t1), "s--", color="grey", label="the paper (ArcFace R50)")
    a.set_xlabel("occlusion (%)")
    a.set_ylabel("verification accuracy (%)")
    a.set_title("Table I: no movement")
    a.grid(alpha=0.3)
    a.legend(fontsize=7)
    for ax, step in zip(axes[0][1:], steps):
        rows = report["table2"][step]
        names = list(rows)
        x = np.arange(len(names))
        ax.errorbar(x, [100 * r["mean"] for r in rows.values()], yerr=_interval(list(rows.values())), fmt="o",
                    capsize=3, label="occgen")
        ref = [(i, r["paper"]) for i, r in enumerate(rows.values()) if r.get("paper") is not None]
        if ref:
            ax.plot(*zip(*ref), "s", color="grey", mfc="none", label="the paper")
        ax.set_xticks(x)
        ax.set_xticklabels([short_name(n) for n in names], rotation=60, ha="right", fontsize=7)
        ax.set_title(f"Table II, step {step}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(_title(report) + "; error bars: 95% interval over the pairs", fontsize=9)
    fig.tight_layout()
    _save(fig, plt, path)
    return True


def roc_plot(report: dict, curves: dict, path: Path) -> bool:
    """The ROC of each Table I level and of each Table II method at the first step (``curves``:
    the evaluation's, by column prefix), on a log FAR axis."""
    plt = _pyplot()
    if plt is None:
        return False
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    step = next(iter(report["table2"]))
    panels = [(axes[0], f"Table I, {float(k):.0%}", level_prefix(float(k))) for k in report["table1"]]
    panels += [(axes[1], method_name(m), method_prefix(float(step), m)) for m in report["table2"][step]]
    for ax, label, prefix in panels:
        c = curves[prefix]
        if c["auc"] is None:
            continue
        far, tar = np.asarray(c["far"]), np.asarray(c["tar"])
        floor = 0.5 / max(c["impostors"], 1)
        ax.step(np.maximum(far, floor), 100 * tar, where="post", label=f"{label} (AUC {c['auc']:.3f})")
    for ax, title in zip(axes, ("Table I: no movement", f"Table II, step {step}")):
        ax.set_xscale("log")
        ax.set_xlabel("false accept rate (log; 0 drawn at half of one impostor)")
        ax.set_ylabel("true accept rate (%)")
        ax.set_title(title)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=6, loc="lower right")
    fig.suptitle(_title(report), fontsize=9)
    fig.tight_layout()
    _save(fig, plt, path)
    return True


#: a preview tile's word and colour, by whether its pair was called right
_VERDICT = {True: ("right", (40, 150, 60)), False: ("wrong", (200, 40, 40))}


def preview(pairs, faces, probes, final: dict, columns: dict, n: int = 6) -> np.ndarray:
    """Probes of the first Table II step, matched and mismatched pairs in turn: the first image,
    the view after each method (green: called right, red: wrong, with its distance), the clean
    face."""
    step, outcomes = final["step"], final["outcomes"]
    shown = [i for i, p in enumerate(pairs) if faces[p.first.key] is not None and faces[p.second.key] is not None
             and probes[i].label != 0]
    matched, mismatched = [i for i in shown if pairs[i].same], [i for i in shown if not pairs[i].same]
    order = [i for both in zip(matched, mismatched) for i in both] + matched[len(mismatched):] + mismatched[len(matched):]
    rows = []
    for i in order[:n]:
        p = pairs[i]
        tiles = [caption(cv2.resize(faces[p.first.key], (112, 112)),
                         [f"step {step}", "first image", "same person" if p.same else "different people"],
                         (30, 30, 30))]
        for name, o in outcomes.items():
            prefix = method_prefix(float(step), name)
            right = bool(columns[f"{prefix}_correct"][i])
            view = camera.view(probes[i].scene, tuple(o.offsets[i]), with_mask=False)[0]
            tiles.append(caption(view, [f"{short_name(name)}: {_VERDICT[right][0]}",
                                        f"d {columns[prefix + '_distance'][i]:.3f} / {columns[prefix + '_threshold'][i]:.2f}",
                                        f"moves {int(o.moves[i])}, {o.travel[i]:.1f}"], _VERDICT[right][1]))
        right = bool(columns["t2_clean_correct"][i])
        tiles.append(caption(probes[i].scene.face, [f"clean: {_VERDICT[right][0]}",
                                                    f"d {columns['t2_clean_distance'][i]:.3f}",
                                                    f"need {moves.ALL.names[probes[i].label]} {probes[i].needed:.1f}"],
                             _VERDICT[right][1]))
        rows.append(tiles)
    if not rows:
        return np.full((40, 200, 3), 235, np.uint8)
    return grid([t for r in rows for t in r], len(rows[0]))
