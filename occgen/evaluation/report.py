"""The evaluation's files: report.json, report.md, accuracy.png and preview.png."""

from __future__ import annotations

import io
import json
from pathlib import Path

import cv2
import numpy as np

from .. import camera, imageio, store
from ..preview import caption, grid

METHOD_NAMES = {"baseline": "no active perception", "apdc_1": "APDC, 1 step", "apdc_2": "APDC, 2 steps",
                "apdc_3": "APDC, 3 steps", "apdc_mr": "APDC + MR (full method)",
                "apdc_mr_compare": "APDC + the second MR (--compare-mr)",
                "oracle": "oracle (true direction and distance)", "clean": "clean (no occlusion)"}


ALIGNMENT = {"aligned": "already aligned crops", "hog": "by dlib's HOG detector", "cnn": "by dlib's CNN detector "
             "(HOG found none)", "centre": "at the photo's centre (no detector found one)", "not_found": "not found",
             "unreadable": "unreadable"}


MEASURE_WORDS = {"region": "the face region (`--occlusion-of region`)",
                 "image": "the whole 112x112 crop (`--occlusion-of image`)"}


def method_name(name: str) -> str:
    if name.startswith("apdc_mr_") and name.rsplit("_", 1)[1].isdigit():
        return f"APDC + MR, up to {name.rsplit('_', 1)[1]} rounds (closed loop)"
    return METHOD_NAMES.get(name, name)


def _cell(r: dict) -> str:
    return f"{100 * r['mean']:.2f} ± {100 * r['std']:.2f}"


def _ci(r: dict) -> str:
    lo, hi = r["ci95"]
    return f"{100 * lo:.1f}-{100 * hi:.1f}"


def _p(value) -> str:
    if value is None:
        return ""
    return "<0.001" if value < 0.001 else f"{value:.3f}"


def _paper(value, percent: bool = False) -> str:
    if value is None:
        return ""
    return f"{value:.0%}" if percent else f"{value:.2f}"


def markdown(report: dict) -> str:
    t1, t2 = report["table1"], report["table2"]
    figures = report.get("paper")
    unplaced = report.get("probes_not_placed", {})
    lines = [f"# Verification under occlusion: {report['protocol']}", "",
             f"{report['pairs']} pairs ({report['pairs_failed']} with a face not found, counted as errors), "
             f"recognizer `{report['recognizer']}`, 10-fold accuracy in percent (mean ± std over the folds; "
             "95% CI: Wilson interval over the pairs). Occlusion is a share of "
             + MEASURE_WORDS[report.get("occlusion_of", "region")] + ".", ""]
    lines += [f"**Warning:** {w}" for w in report.get("pair_warnings", [])] + \
        ([""] if report.get("pair_warnings") else [])
    lines += ["## Table I: accuracy against occlusion of the second image", "",
             "| occlusion | " + " | ".join(f"{float(k):.0%}" for k in t1) + " |",
             "|---|" + "---|" * len(t1),
             "| accuracy | " + " | ".join(_cell(v) for v in t1.values()) + " |",
             "| 95% CI | " + " | ".join(_ci(v) for v in t1.values()) + " |",
             "| achieved occlusion (mean) | " + " | ".join(f"{v:.1%}" for v in report["table1_achieved_occlusion"].values()) + " |",
             "| probes not placed | " + " | ".join(str(unplaced.get(k, 0)) for k in t1) + " |"]
    if figures:
        lines.append("| the paper (ArcFace R50) | " + " | ".join(_paper(v.get("paper")) for v in t1.values()) + " |")
    lines += ["", "## Table II: active perception", "",
              f"Occlusion spread evenly over {report['config']['spread'][0]:.0%}-{report['config']['spread'][1]:.0%} "
              f"(mean achieved {report['table2_mean_occlusion']:.1%}; {unplaced.get('table2', 0)} probes not placed). "
              "One table per step size: the methods' order depends on it. p: McNemar's exact test on per-pair "
              "correctness against no movement and against APDC, 1 step."]
    for step, rows in t2.items():
        lines += ["", f"### step {step} camera units", "",
                  "| method | accuracy | 95% CI | p vs none | p vs APDC-1 | moves | travel | gap recovered | the paper | "
                  "paper's gap |", "|---|---|---|---|---|---|---|---|---|---|"]
        for name, r in rows.items():
            gap = "" if r.get("gap_recovered") is None else f"{r['gap_recovered']:.0%}"
            lines.append(f"| {method_name(name)} | {_cell(r)} | {_ci(r)} | {_p(r['p_vs_baseline'])} | "
                         f"{_p(r['p_vs_apdc_1'])} | {r['moves']:.2f} | {r['travel']:.1f} | {gap} | "
                         f"{_paper(r.get('paper'))} | {_paper(r.get('paper_gap_recovered'), True)} |")
        claim = _paper_claim(rows, (report.get("pairwise") or {}).get(step))
        if claim:
            lines += ["", claim]
    lines.append("")
    if report.get("apdc_direction_accuracy") is not None:
        lines.append(f"The APDC picks the right direction for {report['apdc_direction_accuracy']:.1%} of the Table II probes.")
    if report.get("apdc_confusion"):
        c = report["apdc_confusion"]
        lines += ["", "The APDC on the Table II probes (rows: the true shortest way out; columns: its choice):", "",
                  "| true way out | " + " | ".join(c["labels"]) + " |", "|---|" + "---|" * len(c["labels"])]
        lines += [f"| {name} | " + " | ".join(str(v) for v in row) + " |" for name, row in zip(c["labels"], c["matrix"])]
        lines.append("")
    rule = report.get("closed_loop_rule")
    if rule:
        lines.append(f"The closed loop's stopping rule, fitted on the APDC's validation scenes: after the full method's "
                     f"moves, move again only when the APDC's probability of none is below e^{rule['log_threshold']:.3g}"
                     + (", and keep such a move only when that probability rises after it" if
                        rule.get("accept_only_if_none_rises") else "")
                     + f" (on those scenes it would move again from {_share(rule['false_move_rate'])} of the clear "
                     f"views and stop at {_share(rule['miss_rate'])} of the occluded ones).")
    lines.append(f"Views embedded: {report['views_embedded']}; reused from the cache: {report['views_reused']}.")
    if report.get("alignment"):
        lines.append("Faces aligned: " + ", ".join(f"{n} {ALIGNMENT.get(k, k)}" for k, n in report["alignment"].items())
                     + ".")
    if figures:
        lines += ["", f"The paper's figures are its ArcFace R50's on {report['protocol'].upper()}; its full method "
                  f"recovers {figures['gap_recovered']['apdc_mr']:.0%} of the gap between no movement and a clean "
                  "probe. Compare the gaps recovered, not the accuracies: the recognizers differ."]
    return "\n".join(lines) + "\n"


def _share(value) -> str:
    return "(none seen)" if value is None else f"{value:.0%}"


def _paper_claim(rows: dict, pairwise: dict | None) -> str:
    """The paper's claim at one step, in words: the full method's two moves against the APDC's three."""
    if "apdc_mr" not in rows or "apdc_3" not in rows or not pairwise:
        return ""
    names = pairwise["methods"]
    p = pairwise["p"][names.index("apdc_mr")][names.index("apdc_3")]
    full, three = rows["apdc_mr"], rows["apdc_3"]
    order = "above" if full["mean"] > three["mean"] else "below" if full["mean"] < three["mean"] else "level with"
    return (f"The paper's claim, that two moves of the full method beat the APDC's three: here the full method "
            f"({100 * full['mean']:.2f}, {full['moves']:.2f} moves) is {order} APDC, 3 steps ({100 * three['mean']:.2f}, "
            f"{three['moves']:.2f} moves), McNemar p = {_p(p)}.")


def plot(report: dict, path: Path) -> bool:
    """Accuracy against occlusion (Table I) and each method's accuracy against the step (Table II)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    levels = [float(k) * 100 for k in report["table1"]]
    means = [100 * v["mean"] for v in report["table1"].values()]
    stds = [100 * v["std"] for v in report["table1"].values()]
    a.errorbar(levels, means, yerr=stds, marker="o", capsize=3)
    a.set_xlabel("occlusion of the second image's " + ("crop" if report.get("occlusion_of") == "image"
                                                         else "face region") + " (%)")
    a.set_ylabel("verification accuracy (%)")
    a.set_title("Table I")
    a.grid(alpha=0.3)
    steps = [float(k) for k in report["table2"]]
    methods = list(next(iter(report["table2"].values())))
    for name in methods:
        rows = [report["table2"][k][name] for k in report["table2"]]
        lo = [100 * (r["mean"] - r["ci95"][0]) for r in rows]
        hi = [100 * (r["ci95"][1] - r["mean"]) for r in rows]
        b.errorbar(steps, [100 * r["mean"] for r in rows], yerr=[lo, hi], marker="o", capsize=3,
                   label=method_name(name))
    b.set_xlabel("step (camera units)")
    b.set_ylabel("verification accuracy (%)")
    b.set_title("Table II (95% CI)")
    b.grid(alpha=0.3)
    b.legend(fontsize=7)
    fig.tight_layout()
    image = io.BytesIO()
    fig.savefig(image, dpi=110, format="png")
    plt.close(fig)
    store.write_whole(path, image.getvalue())
    return True


def preview(pairs, faces, probes, outcomes, n: int = 6) -> np.ndarray:
    """A few probes: the first image, the probe, the view after each policy, the clean face."""
    rows = []
    for i, p in enumerate(pairs):
        if faces[p.first.key] is None or faces[p.second.key] is None or probes[i].label == 0:
            continue
        tiles = [caption(cv2.resize(faces[p.first.key], (112, 112)), ["first image", "same" if p.same else "different"], (30, 30, 30))]
        for name, o in outcomes.items():
            view = camera.view(probes[i].scene, tuple(o.offsets[i]), with_mask=False)[0]
            tiles.append(caption(view, [name, f"moves {int(o.moves[i])}, {o.travel[i]:.1f}"], (40, 110, 210)))
        tiles.append(caption(probes[i].scene.face, ["clean", f"need {camera.LABELS[probes[i].label]} {probes[i].needed:.1f}"], (40, 150, 60)))
        rows.append(tiles)
        if len(rows) >= n:
            break
    if not rows:
        return np.full((40, 200, 3), 235, np.uint8)
    return grid([t for r in rows for t in r], len(rows[0]))


def write_all(report: dict, out: Path, *, pairs, faces, probes, outcomes) -> dict:
    paths = {"json": out / "report.json", "markdown": out / "report.md", "plot": out / "accuracy.png",
             "preview": out / "preview.png"}
    has_plot = plot(report, paths["plot"])
    report["files"] = {k: str(v) for k, v in paths.items() if k != "plot" or has_plot}
    # each file whole or not at all, and never through a symlink planted in the report folder
    store.write_whole(paths["markdown"], (markdown(report) + ("" if has_plot else "\n(accuracy.png not drawn: "
                                          "pip install 'occgen[eval]' for matplotlib)\n")).encode())
    store.write_whole(paths["preview"], imageio.encode_png(preview(pairs, faces, probes, outcomes), level=6))
    store.write_whole(paths["json"], (json.dumps(report, indent=2) + "\n").encode())
    return report
