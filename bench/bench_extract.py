"""Extract throughput beside its codec floor and a plain implementation, in one run on one core.

    python bench/bench_extract.py [--repeat 5] [--png-level 0]

All run here, in one process on one core, over the same coco-tiny photos:

* floor: the codec work extract cannot avoid: decode every photo that holds a candidate instance
  (OpenCV), and encode every kept object as PNG with the stage's settings (the RGBA arrays are
  prepared beforehand, so only the encoder is timed).  The decode alone is reported too;
* occgen: the full per-photo work (mask decoding, filters, trimming, RGBA cut and PNG encoding)
  through the same code the CLI runs, without the Parquet write, then the whole shard with it;
* plain: a straightforward per-instance implementation of the same filters and trimming rule
  (full-image masks from pycocotools, coverage recomputed with NumPy at every trimming step, the
  cut-out composed in NumPy), with the same PNG settings.  It keeps the same objects.
"""

from __future__ import annotations

import argparse
import atexit
import json
import shutil
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
from pycocotools import mask as mask_utils

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
cv2.setNumThreads(1)

from timing import best_of  # noqa: E402

from occgen.core import imageio  # noqa: E402
from occgen.runtime.engine import one_thread_per_library  # noqa: E402
from occgen.stages import extract as objects  # noqa: E402

COCO = ROOT.parent / "shared" / "data" / "coco-tiny"


def plain_photo(photo, images, cfg):
    """The kept objects of one photo as PNG bytes, written the straightforward way."""
    h, w = photo["height"], photo["width"]
    masks = []
    for ann in photo["anns"]:
        if ann.get("iscrowd", 0) or ann["bbox"][2] < cfg.min_size or ann["bbox"][3] < cfg.min_size:
            continue
        seg = ann["segmentation"]
        rle = mask_utils.merge(mask_utils.frPyObjects(seg, h, w)) if isinstance(seg, list) else \
            (mask_utils.frPyObjects(seg, h, w) if isinstance(seg["counts"], list) else seg)
        m = mask_utils.decode(rle)
        contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        if len(contours) != 1:
            continue
        ys, xs = np.nonzero(m)
        x0, y0, x1, y1 = xs.min(), ys.min(), xs.max() + 1, ys.max() + 1
        whole = m.sum()
        while m[y0:y1, x0:x1].sum() < cfg.min_coverage * (x1 - x0) * (y1 - y0):
            box = m[y0:y1, x0:x1]
            lines = [(box[0].mean(), 0), (box[-1].mean(), 1), (box[:, 0].mean(), 2), (box[:, -1].mean(), 3)]
            side = min(lines)[1]
            y0, y1, x0, x1 = y0 + (side == 0), y1 - (side == 1), x0 + (side == 2), x1 - (side == 3)
            if m[y0:y1, x0:x1].sum() < cfg.min_kept * whole or x1 - x0 < 2 or y1 - y0 < 2:
                break
        else:
            sub = m[y0:y1, x0:x1]
            contours, _ = cv2.findContours(sub, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            if len(contours) == 1:
                masks.append((sub, x0, y0))
    if not masks:
        return []
    bgr = cv2.imread(str(Path(images) / photo["file_name"]), cv2.IMREAD_COLOR)
    out = []
    for sub, x0, y0 in masks:
        crop = bgr[y0:y0 + sub.shape[0], x0:x0 + sub.shape[1]]
        bgra = np.dstack([crop * sub[..., None], sub * 255])
        out.append(cv2.imencode(".png", bgra, imageio.png_params(cfg.png_level))[1].tobytes())
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--annotations", default=str(COCO / "annotations.json"))
    ap.add_argument("--images", default=str(COCO / "images"))
    ap.add_argument("--png-level", type=int, default=0, help="extract's --png-level (default 0: raw PNG under zstd)")
    args = ap.parse_args()

    cfg = objects.ExtractConfig(annotations=args.annotations, images=args.images, png_level=args.png_level)
    tmp = tempfile.mkdtemp()
    atexit.register(shutil.rmtree, tmp, True)
    task = objects.prepare(cfg, tempfile.mkdtemp(dir=tmp))
    photos = task.photos
    results = [objects.extract_photo(p, task.categories, cfg) for p in photos]
    kept_rows = [r for rows, _ in results for r in rows]
    blobs = [(Path(args.images) / p["file_name"]).read_bytes()
             for p, (_, counters) in zip(photos, results) if counters["photos_decoded"]]
    cutouts = [cv2.cvtColor(imageio.decode_any(r["image"]["bytes"]), cv2.COLOR_RGBA2BGRA) for r in kept_rows]
    params = imageio.png_params(cfg.png_level)

    def decode_floor():
        for b in blobs:
            cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)

    def floor():
        decode_floor()
        for c in cutouts:
            cv2.imencode(".png", c, params)

    def per_photo():
        for p in photos:
            objects.extract_photo(p, task.categories, cfg)

    def full_shard():
        out = tempfile.mkdtemp(dir=tmp)
        objects.ExtractTask(cfg=objects.ExtractConfig(**{**cfg.to_dict(), "photos_per_shard": len(photos)}),
                            photos=photos, categories=task.categories, out_dir=out)(0)

    def plain():
        for p in photos:
            plain_photo(p, args.images, cfg)

    plain_kept = sum(len(plain_photo(p, args.images, cfg)) for p in photos)
    t_decode = best_of(decode_floor, args.repeat)
    t_floor = best_of(floor, args.repeat)
    t_extract = best_of(per_photo, args.repeat)
    t_full = best_of(full_shard, args.repeat)
    t_plain = best_of(plain, args.repeat)
    n = len(photos)
    result = {
        "photos": n,
        "photos_decoded": len(blobs),
        "objects_kept": len(kept_rows),
        "plain_objects_kept": plain_kept,
        "decode_only_photos_per_s": n / t_decode,
        "floor_photos_per_s": n / t_floor,
        "extract_photos_per_s": n / t_extract,
        "extract_with_write_photos_per_s": n / t_full,
        "plain_photos_per_s": n / t_plain,
        "extract_vs_floor": t_floor / t_extract,
        "extract_with_write_vs_floor": t_floor / t_full,
        "extract_with_write_vs_decode_only": t_decode / t_full,
        "extract_with_write_vs_plain": t_plain / t_full,
    }
    print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in result.items()}, indent=2))


if __name__ == "__main__":
    with one_thread_per_library():  # as the stages run: see occgen.runtime.engine
        main()
