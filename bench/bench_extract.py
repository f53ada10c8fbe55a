"""Extract throughput beside its codec floor, measured in one run on one core.

    python bench/bench_extract.py [--repeat 5]

Floor: decoding the same JPEG photos alone with OpenCV (the work extract cannot avoid, on
photos that have at least one candidate instance).  Extract: the full per-photo work (mask
decoding, filters, trimming, RGBA cut and PNG encoding) through the same code the CLI runs,
without the Parquet write, then with it.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
cv2.setNumThreads(1)

from occgen import objects  # noqa: E402

COCO = ROOT.parent / "shared" / "data" / "coco-tiny"


def best_of(fn, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--annotations", default=str(COCO / "annotations.json"))
    ap.add_argument("--images", default=str(COCO / "images"))
    args = ap.parse_args()

    cfg = objects.ExtractConfig(annotations=args.annotations, images=args.images)
    task = objects.prepare(cfg, tempfile.mkdtemp())
    photos = task.photos
    blobs = [(Path(args.images) / p["file_name"]).read_bytes() for p in photos]

    def floor():
        for b in blobs:
            cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)

    def per_photo():
        for p in photos:
            objects.extract_photo(p, task.categories, cfg)

    def full_shard():
        out = tempfile.mkdtemp()
        objects.ExtractTask(cfg=objects.ExtractConfig(**{**cfg.to_dict(), "photos_per_shard": len(photos)}),
                            photos=photos, categories=task.categories, out_dir=out)(0)

    t_floor = best_of(floor, args.repeat)
    t_extract = best_of(per_photo, args.repeat)
    t_full = best_of(full_shard, args.repeat)
    n = len(photos)
    result = {
        "photos": n,
        "floor_photos_per_s": n / t_floor,
        "extract_photos_per_s": n / t_extract,
        "extract_with_write_photos_per_s": n / t_full,
        "extract_vs_floor": t_floor / t_extract,
        "extract_with_write_vs_floor": t_floor / t_full,
    }
    print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in result.items()}, indent=2))


if __name__ == "__main__":
    main()
