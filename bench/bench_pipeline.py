"""The whole pipeline on N samples: each stage's share of the time, its rate, memory and disk.

    python bench/bench_pipeline.py [--num 2000] [--workers 2] [--epochs 2] [--work DIR]

extract (the shipped sample's COCO train photos), compose ``--num`` scenes on the shipped faces,
render (3 trials a scene), embed (mirrored), train apdc and train mr, each as its own ``occgen``
command with ``--workers`` where the stage takes it and default settings otherwise.  For each:
wall time, share of the total, units per second, peak RSS and PSS of its whole process tree
(sampled every 0.2 s, see bench_memory.py) and bytes on disk per sample.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
SAMPLE = ROOT / "occgen" / "sample"


def folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.exists() else 0


def main() -> None:
    from bench_memory import measure_command

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--num", type=int, default=2000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=2, help="epochs of each training")
    ap.add_argument("--work", default=None)
    args = ap.parse_args()
    work = Path(args.work or tempfile.mkdtemp(prefix="occgen-bench-pipeline-"))
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    w = ["--workers", str(args.workers)]
    stages = [
        ("extract", "photos", ["extract", "--annotations", SAMPLE / "coco" / "instances_train2017.json",
                               "--images", SAMPLE / "coco" / "images", "--out", work / "objects", *w], "objects"),
        ("compose", "scenes", ["compose", "--faces", SAMPLE / "faces", "--objects", work / "objects",
                               "--num", args.num, "--out", work / "scenes", *w], "scenes"),
        ("render", "scenes", ["render", "--scenes", work / "scenes", "--out", work / "pairs", *w], "pairs"),
        ("embed", "scenes", ["embed", "--pairs", work / "pairs", "--out", work / "features", *w], "features"),
        ("train apdc", "scenes", ["train", "apdc", "--pairs", work / "pairs", "--features", work / "features",
                                  "--epochs", args.epochs, "--out", work / "models"], None),
        ("train mr", "pairs", ["train", "mr", "--pairs", work / "pairs", "--epochs", args.epochs,
                               "--out", work / "models"], None),
    ]
    rows = []
    for name, unit, argv, folder in stages:
        m = measure_command(argv, 3600, work, ROOT)
        if not m["finished"]:
            raise SystemExit(f"{name} did not finish")
        rows.append((name, unit, m, folder))
        print(f"{name}: {m['seconds']} s, tree RSS {m['peak_rss_mb']} MB, PSS {m['peak_pss_mb']} MB", flush=True)
    from occgen import formats

    counts = {"photos": formats.read_manifest(work / "objects")["counters"]["photos_read"],
              "scenes": args.num, "pairs": formats.read_manifest(work / "pairs")["rows"]}
    total = sum(m["seconds"] for _, _, m, _ in rows)
    print()
    print(f"{args.num} samples, {args.workers} workers, {args.epochs} epochs of each training")
    print("| stage | seconds | share | rate | tree RSS (MB) | tree PSS (MB) | disk per sample |")
    print("|---|---|---|---|---|---|---|")
    for name, unit, m, folder in rows:
        n = counts[unit] * (args.epochs if name.startswith("train") else 1)
        size = f"{folder_bytes(work / folder) / args.num / 1024:.1f} KB" if folder else ""
        print(f"| {name} | {m['seconds']:.1f} | {m['seconds'] / total:.0%} | {n / m['seconds']:.0f} {unit}/s | "
              f"{m['peak_rss_mb']} | {m['peak_pss_mb']} | {size} |")
    disk = sum(folder_bytes(work / f) for _, _, _, f in rows if f and f != "objects")
    print(f"| all | {total:.1f} | | {args.num / total:.1f} samples/s end to end | | | "
          f"{disk / args.num / 1024:.1f} KB (scenes, pairs, features) |")


if __name__ == "__main__":
    main()
