"""Which occlusion measure reproduces the paper's Table I: of the face region, or of the whole crop.

    python bench/bench_occlusion_measures.py [--out bench-out/measures] [--recognizers dlib,sface]

For each recognizer and each measure, in one run: ``occgen demo --recognizer R --occlusion-of M``
(the same 600 scenes' draws, objects and seeds; the APDC and the MR trained on scenes of that
measure), then ``occgen eval`` on LFW fold 10 (``../shared/data/lfw-dev-fold10``) with the same
measure, in float32.  Prints Table I at the paper's levels, the baseline gap (clean minus no
movement) and Table II at steps 4, 8 and 12, with the two figures that tell the paper's shape: the
first level at which accuracy falls below 90%, and the fall from 40% to 60%.  Writes every figure
to ``OUT/summary.json``; ``--tables`` prints an earlier run's again.  About 25 minutes on two cores.
"""

from __future__ import annotations

import json
from pathlib import Path

from fold10_runs import NAMES, arguments, occgen, printed_earlier

PAPER = {"0": 99.81, "0.3": 99.49, "0.4": 97.68, "0.5": 89.75, "0.6": 81.68}
METHODS = {m: NAMES[m] for m in ("baseline", "apdc_1", "apdc_3", "apdc_mr", "apdc_mr_3", "clean")}


def main() -> None:
    ap = arguments(__doc__.splitlines()[0], "measures")
    ap.add_argument("--recognizers", default="dlib,sface")
    args = ap.parse_args()
    if printed_earlier(args, tables):
        return
    out = Path(args.out)
    summary = {}
    for spec in args.recognizers.split(","):
        for measure in ("region", "image"):
            demo = out / f"{spec}-{measure}"
            occgen("demo", "--recognizer", spec, "--occlusion-of", measure, "--out", demo)
            occgen("eval", "--protocol", "lfw", "--pairs", args.pairs, "--images", args.images, "--objects",
                   demo / "objects_val", "--apdc", demo, "--mr", demo, "--occlusion-of", measure,
                   "--precision", "fp32", "--out", demo / "fold10", "--overwrite")
            report = json.loads((demo / "fold10" / "report.json").read_text())
            summary[f"{spec} {measure}"] = {k: report[k] for k in ("recognizer", "occlusion_of", "table1", "table2",
                                                                   "probes_not_placed", "apdc_direction_accuracy")}
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(tables(summary))


def shape(table1: dict) -> tuple[str, float]:
    """The first level below 90%, and the fall from 40% to 60%, in points."""
    below = next((f"{float(k):.0%}" for k, v in table1.items() if float(k) > 0 and 100 * v["mean"] < 90), "none")
    return below, 100 * (table1["0.4"]["mean"] - table1["0.6"]["mean"])


def tables(summary: dict) -> str:
    runs = list(summary)
    levels = list(summary[runs[0]]["table1"])
    lines = ["| run | " + " | ".join(f"{float(k):.0%}" for k in levels) + " | below 90% from | fall 40%→60% | "
             "baseline gap |", "|---|" + "---|" * (len(levels) + 3)]
    for run in runs:
        t1 = summary[run]["table1"]
        below, fall = shape(t1)
        t2 = next(iter(summary[run]["table2"].values()))
        gap = 100 * (t2["clean"]["mean"] - t2["baseline"]["mean"])
        lines.append(f"| {run} | " + " | ".join(f"{100 * t1[k]['mean']:.2f}" for k in levels)
                     + f" | {below} | {fall:.2f} | {gap:.2f} |")
    below, fall = shape({k: {"mean": v / 100} for k, v in PAPER.items()})
    lines.append("| the paper (ArcFace R50) | " + " | ".join(f"{PAPER[k]:.2f}" for k in levels)
                 + f" | {below} | {fall:.2f} | {99.81 - 95.04:.2f} |")
    for run in runs:
        t2 = summary[run]["table2"]
        lines += ["", f"Table II, {run} (accuracy in percent; the share of the gap recovered in brackets):", "",
                  "| method | " + " | ".join(f"step {k}" for k in t2) + " |", "|---|" + "---|" * len(t2)]
        for m, name in METHODS.items():
            cells = []
            for k in t2:
                r = t2[k][m]
                gap = "" if r.get("gap_recovered") is None else f" ({r['gap_recovered']:.0%})"
                cells.append(f"{100 * r['mean']:.2f}{gap}")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
