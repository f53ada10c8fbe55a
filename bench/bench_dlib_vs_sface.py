"""dlib and SFace side by side, for the job: the same objects, scenes, seeds and LFW pairs.

    python bench/bench_dlib_vs_sface.py [--out bench-out/recognizers] [--pairs ...] [--images ...]

For each recognizer, in one run:

Occlusion is measured over the face region (``--occlusion-of region``) throughout: the comparison
was made under that measure, before eval's default became the crop's.

1. ``occgen demo --recognizer R`` (the same 600 scenes, objects and seeds for both): the APDC's
   validation accuracy on the held-out people of the sample;
2. for SFace, the APDC trained on each map it offers, on the same scenes (the default map is the
   one with the better validation accuracy);
3. ``occgen eval`` on LFW fold 10 (``../shared/data/lfw-dev-fold10``) with the demo's models, in
   float32: clean accuracy, Table I, Table II at steps 4, 8 and 12, the APDC's direction accuracy
   on the probes, and the closed loop against the full method;
4. embed speed: faces per second on one core, on 256 aligned crops of the sample.

Prints the tables that docs/eval.md shows, and writes them with every figure to
``OUT/summary.json``.  About 20 minutes on two cores.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from fold10_runs import NAMES, ROOT, arguments, occgen, printed_earlier

sys.path.insert(0, str(ROOT))
METHODS = ("baseline", "apdc_1", "apdc_2", "apdc_3", "apdc_mr", "apdc_mr_3", "oracle", "clean")


def faces_per_second(spec: str, faces: np.ndarray) -> float:
    import threadpoolctl
    import torch

    from occgen import recognizers
    from occgen.device import resolve

    torch.set_num_threads(1)
    with threadpoolctl.threadpool_limits(1):
        options = {"threads": 1} if spec == "sface" else {}
        rec = recognizers.load(spec, placement=resolve("cpu", "fp32"), **options)
        rec(faces[:16])
        start = time.perf_counter()
        rec(faces)
        return len(faces) / (time.perf_counter() - start)


def main() -> None:
    args = arguments(__doc__.splitlines()[0], "recognizers").parse_args()
    if printed_earlier(args, tables):
        return
    out = Path(args.out)
    summary = {}
    for spec in ("dlib", "sface"):
        demo = out / spec
        occgen("demo", "--recognizer", spec, "--occlusion-of", "region", "--out", demo)
        metrics = json.loads((demo / "apdc.metrics.json").read_text())
        maps = {metrics["feature_map"]: metrics["val_accuracy"]}
        if spec == "sface":  # the APDC on the other map, on the same scenes
            from occgen.recognizers.sface import MAPS

            for name in MAPS:
                if name in maps:
                    continue
                occgen("embed", "--pairs", demo / "pairs", "--recognizer", "sface", "--feature-map", name,
                       "--out", demo / f"features_{name}", "--overwrite")
                occgen("train", "apdc", "--pairs", demo / "pairs", "--features", demo / f"features_{name}",
                       "--out", demo / f"apdc_{name}", "--overwrite")
                maps[name] = json.loads((demo / f"apdc_{name}" / "apdc.metrics.json").read_text())["val_accuracy"]
        occgen("eval", "--protocol", "lfw", "--pairs", args.pairs, "--images", args.images, "--objects",
               demo / "objects_val", "--recognizer", spec, "--apdc", demo, "--mr", demo, "--precision", "fp32",
               "--occlusion-of", "region",
               "--out", demo / "fold10", "--overwrite")
        report = json.loads((demo / "fold10" / "report.json").read_text())
        summary[spec] = {"apdc_val_accuracy_by_map": maps, "apdc_feature_map": metrics["feature_map"],
                         "report": {k: report[k] for k in ("recognizer", "table1", "table2", "pairwise", "apdc_confusion",
                                                           "apdc_direction_accuracy", "closed_loop_rule", "seconds")}}
    from occgen.demo import sample_dir
    from occgen.imageio import decode_rgb

    paths = sorted((sample_dir() / "faces").rglob("*.jpg"))
    faces = np.stack([decode_rgb(p.read_bytes()) for p in (paths * 3)[:256]])
    for spec in summary:
        summary[spec]["faces_per_second_one_core"] = round(faces_per_second(spec, faces), 1)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(tables(summary))


def tables(summary: dict) -> str:
    specs = list(summary)
    pct = lambda v: f"{100 * v:.2f}"  # noqa: E731
    lines = ["| | " + " | ".join(specs) + " |", "|---|" + "---|" * len(specs)]
    t1 = {s: summary[s]["report"]["table1"] for s in specs}
    lines.append("| clean accuracy (Table I, 0%) | " + " | ".join(pct(t1[s]["0"]["mean"]) for s in specs) + " |")
    for level in list(t1[specs[0]])[1:]:
        lines.append(f"| Table I, {float(level):.0%} | " + " | ".join(pct(t1[s][level]["mean"]) for s in specs) + " |")
    lines.append("| APDC validation accuracy (demo scenes) | " + " | ".join(
        ", ".join(f"{v:.3f} ({m})" for m, v in summary[s]["apdc_val_accuracy_by_map"].items()) for s in specs) + " |")
    lines.append("| APDC direction accuracy on the Table II probes | " + " | ".join(
        f"{summary[s]['report']['apdc_direction_accuracy']:.1%}" for s in specs) + " |")
    lines.append("| embed, faces/s on one core | " + " | ".join(
        str(summary[s]["faces_per_second_one_core"]) for s in specs) + " |")
    for s in specs:
        t2 = summary[s]["report"]["table2"]
        lines += ["", f"Table II, {s} (accuracy in percent, the share of the gap recovered in brackets):", "",
                  "| method | " + " | ".join(f"step {k}" for k in t2) + " |", "|---|" + "---|" * len(t2)]
        for m in METHODS:
            cells = []
            for k in t2:
                r = t2[k].get(m)
                gap = "" if r is None or r.get("gap_recovered") is None else f" ({r['gap_recovered']:.0%})"
                cells.append("" if r is None else pct(r["mean"]) + gap)
            lines.append(f"| {NAMES[m]} | " + " | ".join(cells) + " |")
        lines += ["", f"The same, with 95% intervals and mean moves:", "",
                  "| method | " + " | ".join(f"step {k}" for k in t2) + " |", "|---|" + "---|" * len(t2)]
        for m in METHODS:
            cells = [f"{pct(t2[k][m]['mean'])} ({100 * t2[k][m]['ci95'][0]:.1f}-{100 * t2[k][m]['ci95'][1]:.1f}), "
                     f"{t2[k][m]['moves']:.2f}" if m in t2[k] else "" for k in t2]
            lines.append(f"| {NAMES[m]} | " + " | ".join(cells) + " |")
        pw = summary[s]["report"]["pairwise"]
        lines.append("| p, full method vs APDC 3 steps | " + " | ".join(
            _p(pw[k], "apdc_mr", "apdc_3") for k in t2) + " |")
        lines.append("| p, closed loop vs full method | " + " | ".join(
            _p(pw[k], "apdc_mr_3", "apdc_mr") for k in t2) + " |")
    return "\n".join(lines)


def _p(pairwise: dict, a: str, b: str) -> str:
    names = pairwise["methods"]
    if a not in names or b not in names:
        return ""
    p = pairwise["p"][names.index(a)][names.index(b)]
    return "<0.001" if p < 0.001 else f"{p:.3f}"


if __name__ == "__main__":
    main()
