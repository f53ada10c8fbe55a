"""The evaluation's files: report.json, report.md, accuracy.png and preview.png."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from .. import camera, imageio
from ..preview import caption, grid

METHOD_NAMES = {"baseline": "no active perception", "apdc_1": "APDC, 1 step", "apdc_2": "APDC, 2 steps",
                "apdc_3": "APDC, 3 steps", "apdc_mr": "APDC + MR (full method)",
                "oracle": "oracle (true direction and distance)", "clean": "clean (no occlusion)"}


def _cell(r: dict) -> str:
    return f"{100 * r['mean']:.2f} ± {100 * r['std']:.2f}"


def markdown(report: dict) -> str:
    t1, t2 = report["table1"], report["table2"]
    lines = [f"# Verification under occlusion: {report['protocol']}", "",
             f"{report['pairs']} pairs ({report['pairs_failed']} with a face not found, counted as errors), "
             f"recognizer `{report['recognizer']}`, 10-fold accuracy in percent (mean ± std).", "",
             "## Table I: accuracy against occlusion of the second image", "",
             "| occlusion | " + " | ".join(f"{float(k):.0%}" for k in t1) + " |",
             "|---|" + "---|" * len(t1),
             "| accuracy | " + " | ".join(_cell(v) for v in t1.values()) + " |",
             "| achieved occlusion (mean) | " + " | ".join(f"{v:.1%}" for v in report["table1_achieved_occlusion"].values()) + " |",
             "", "## Table II: active perception",
             "", f"Occlusion spread evenly over {report['config']['spread'][0]:.0%}-{report['config']['spread'][1]:.0%} "
             f"(mean achieved {report['table2_mean_occlusion']:.1%}); fixed step {report['config']['step']:g} camera units.", "",
             "| method | accuracy | moves | travel | gap recovered |", "|---|---|---|---|---|"]
    for name, r in t2.items():
        gap = "" if r.get("gap_recovered") is None else f"{r['gap_recovered']:.0%}"
        lines.append(f"| {METHOD_NAMES.get(name, name)} | {_cell(r)} | {r['moves']:.2f} | {r['travel']:.1f} | {gap} |")
    lines.append("")
    if report.get("apdc_direction_accuracy") is not None:
        lines.append(f"The APDC picks the right direction for {report['apdc_direction_accuracy']:.1%} of the Table II probes.")
    lines.append(f"Views embedded: {report['views_embedded']}; reused from the cache: {report['views_reused']}.")
    paper = report["paper"]
    if "remaining_to_paper" in paper:
        lines += ["", f"The paper's full method recovers about {paper['gap_recovered_by_full_method']:.0%} of the gap "
                  f"between no movement and a clean probe on CPLFW (ArcFace R50). Here it recovers "
                  f"{t2['apdc_mr']['gap_recovered']:.0%}: {paper['remaining_to_paper']:+.0%} to go."]
    return "\n".join(lines) + "\n"


def plot(report: dict, path: Path) -> bool:
    """Accuracy against occlusion (Table I) and against moves per method (Table II)."""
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
    a.set_xlabel("occlusion of the second image (%)")
    a.set_ylabel("verification accuracy (%)")
    a.set_title("Table I")
    a.grid(alpha=0.3)
    for name, r in report["table2"].items():
        b.errorbar(r["moves"], 100 * r["mean"], yerr=100 * r["std"], marker="o", capsize=3, label=name)
    b.set_xlabel("mean moves")
    b.set_ylabel("verification accuracy (%)")
    b.set_title("Table II")
    b.grid(alpha=0.3)
    b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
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
    paths["markdown"].write_text(markdown(report) + ("" if has_plot else "\n(accuracy.png not drawn: "
                                                     "pip install 'occgen[eval]' for matplotlib)\n"))
    paths["preview"].write_bytes(imageio.encode_png(preview(pairs, faces, probes, outcomes), level=6))
    paths["json"].write_text(json.dumps(report, indent=2) + "\n")
    return report
