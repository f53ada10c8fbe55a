"""dlib and SFace side by side, for the job: the APDC's validation accuracy on each map, and speed.

    python bench/bench_dlib_vs_sface.py [--out bench-out/recognizers] [--tables]

For each recognizer, in one run:

1. ``occgen demo --recognizer R --occlusion-of region`` (the same 600 scenes, objects and seeds
   for both; the face region's measure, under which the comparison was first made): the APDC's
   validation accuracy on the held-out people of the sample;
2. for SFace, the APDC trained on each map it offers, on the same scenes (the default map is the
   one with the better validation accuracy);
3. embed speed: faces per second on one core, on 256 aligned crops of the sample.

The two recognizers' verification figures on LFW fold 10 are made by ``python -m scripts.evaldoc``
with the other documented evaluations.  Prints a table and writes it with every figure to
``OUT/summary.json`` (``--tables`` prints an earlier run's).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def occgen(*args) -> None:
    """Run one occgen command from the repository, echoing it; its own output is not shown."""
    print("+ occgen", " ".join(str(a) for a in args), flush=True)
    subprocess.run([sys.executable, "-m", "occgen.cli.main", *map(str, args)], cwd=ROOT, check=True,
                   stdout=subprocess.DEVNULL)


def faces_per_second(spec: str, faces: np.ndarray) -> float:
    import threadpoolctl
    import torch

    from occgen.models import recognizers
    from occgen.models.device import resolve

    torch.set_num_threads(1)
    with threadpoolctl.threadpool_limits(1):
        options = {"threads": 1} if spec == "sface" else {}
        rec = recognizers.load(spec, placement=resolve("cpu", "fp32"), **options)
        rec(faces[:16])
        start = time.perf_counter()
        rec(faces)
        return len(faces) / (time.perf_counter() - start)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "bench-out" / "recognizers"))
    ap.add_argument("--tables", action="store_true", help="print the table of an earlier run's OUT/summary.json")
    args = ap.parse_args()
    out = Path(args.out)
    if args.tables:
        print(tables(json.loads((out / "summary.json").read_text())))
        return
    summary = {}
    for spec in ("dlib", "sface"):
        demo = out / spec
        occgen("demo", "--recognizer", spec, "--occlusion-of", "region", "--out", demo)
        metrics = json.loads((demo / "apdc.metrics.json").read_text())
        maps = {metrics["feature_map"]: metrics["val_accuracy"]}
        if spec == "sface":  # the APDC on the other map, on the same scenes
            from occgen.models.recognizers.sface import MAPS

            for name in MAPS:
                if name in maps:
                    continue
                occgen("embed", "--pairs", demo / "pairs", "--recognizer", "sface", "--feature-map", name,
                       "--out", demo / f"features_{name}", "--overwrite")
                occgen("train", "apdc", "--pairs", demo / "pairs", "--features", demo / f"features_{name}",
                       "--out", demo / f"apdc_{name}", "--overwrite")
                maps[name] = json.loads((demo / f"apdc_{name}" / "apdc.metrics.json").read_text())["val_accuracy"]
        summary[spec] = {"apdc_val_accuracy_by_map": maps, "apdc_feature_map": metrics["feature_map"]}
    from occgen.core.imageio import decode_rgb
    from occgen.demo import sample_dir

    paths = sorted((sample_dir() / "faces").rglob("*.jpg"))
    faces = np.stack([decode_rgb(p.read_bytes()) for p in (paths * 3)[:256]])
    for spec in summary:
        summary[spec]["faces_per_second_one_core"] = round(faces_per_second(spec, faces), 1)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(tables(summary))


def tables(summary: dict) -> str:
    specs = list(summary)
    lines = ["| | " + " | ".join(specs) + " |", "|---|" + "---|" * len(specs)]
    lines.append("| APDC validation accuracy (demo scenes) | " + " | ".join(
        ", ".join(f"{v:.3f} ({m})" for m, v in summary[s]["apdc_val_accuracy_by_map"].items()) for s in specs) + " |")
    lines.append("| embed, faces/s on one core | " + " | ".join(
        str(summary[s]["faces_per_second_one_core"]) for s in specs) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
