"""What the canonical 112x112 crop and the fixed warp to dlib's chip cost in verification accuracy,
against dlib's own pipeline, on the same LFW pairs.

    python bench/bench_chip_warp.py [--pairs ../shared/data/lfw-dev-fold10/pairs.txt]
                                    [--images ../shared/data/lfw-dev-fold10/lfw-deepfunneled]
                                    [--precision fp32] [--json OUT.json]

For every photo, one detection and one set of 68 landmarks (occgen's: HOG, then dlib's CNN
detector), then two descriptors:

* dlib's own: ``dlib.get_face_chip`` (150x150, padding 0.25) from the photo and dlib's
  ``face_recognition_model_v1``, as dlib's published 99.38% on LFW was made;
* occgen's: the ArcFace 112x112 crop (five points, similarity warp), the fixed warp to dlib's chip
  and occgen's PyTorch port of the same network (``--recognizer dlib``).

Both go through the same 10-fold protocol (insightface's thresholds on squared L2 distance of
normalised descriptors), and McNemar's exact test on the per-pair correctness.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data" / "lfw-dev-fold10"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", default=str(DATA / "pairs.txt"))
    ap.add_argument("--images", default=str(DATA / "lfw-deepfunneled"))
    ap.add_argument("--precision", default="fp32", choices=("auto", "fp32", "bf16"),
                    help="the PyTorch port's arithmetic (dlib's own network is float32)")
    ap.add_argument("--json", help="also write the figures to this file (scripts/evaldoc reads it)")
    args = ap.parse_args()

    import dlib

    from occgen.core import imageio
    from occgen.evaluation import protocols, statistics
    from occgen.evaluation.verification import squared_distance, ten_fold_accuracy
    from occgen.inputs.faces import align
    from occgen.models import recognizers

    pairs = protocols.read_lfw(args.pairs, args.images)
    keys = sorted({f.key: f for p in pairs for f in (p.first, p.second)}.items())
    _, predictor = align._dlib_models()
    dlib_net = dlib.face_recognition_model_v1(align.model_path("dlib_face_recognition_resnet_model_v1.dat"))
    from occgen.models.device import resolve

    ours = recognizers.load("dlib", placement=resolve("cpu", args.precision))
    own, port, paths = {}, {}, {}
    t0 = time.perf_counter()
    for key, face in keys:
        rgb = imageio.decode_rgb(face.read())
        points, how = align.locate_face(rgb)
        paths[how] = paths.get(how, 0) + 1
        shape = dlib.full_object_detection(dlib.rectangle(0, 0, rgb.shape[1], rgb.shape[0]),
                                           [dlib.point(int(round(x)), int(round(y))) for x, y in points])
        chip = dlib.get_face_chip(rgb, shape, size=150, padding=0.25)
        own[key] = np.asarray(dlib_net.compute_face_descriptor(chip), np.float64)
        crop = align.warp_to_template(rgb, align.five_points(points))
        port[key] = ours(crop[None])[0][0].astype(np.float64)
    seconds = time.perf_counter() - t0

    same = np.array([p.same for p in pairs])
    valid = np.ones(len(pairs), bool)
    results = {}
    for name, emb in (("dlib's own chips", own), ("occgen: 112 crop + fixed chip warp", port)):
        a = np.stack([emb[p.first.key] for p in pairs])
        b = np.stack([emb[p.second.key] for p in pairs])
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        dist = squared_distance(a, b)
        results[name] = (ten_fold_accuracy(dist, same, valid), statistics.correct_per_pair(dist, same, valid))
    print(f"{len(pairs)} pairs, {len(keys)} photos (aligned: {paths}), {seconds:.0f} s")
    for name, (r, right) in results.items():
        lo, hi = statistics.wilson_interval(right)
        print(f"  {name:<36} {100 * r['mean']:.2f} ± {100 * r['std']:.2f}  (95% CI {100 * lo:.1f}-{100 * hi:.1f})")
    (_, a), (_, b) = results.values()
    print(f"  McNemar's exact test between them: p = {statistics.mcnemar_exact(a, b):.3f} "
          f"({int(np.sum(a & ~b))} pairs right only with dlib's chips, {int(np.sum(~a & b))} only with occgen's)")
    if args.json:
        import json

        Path(args.json).write_text(json.dumps({
            "pairs": len(pairs), "photos": len(keys), "aligned": paths, "precision": args.precision,
            "methods": {name: {"mean": r["mean"], "std": r["std"], "ci95": list(statistics.wilson_interval(right))}
                        for name, (r, right) in results.items()},
            "p": statistics.mcnemar_exact(a, b), "only_dlib": int(np.sum(a & ~b)), "only_occgen": int(np.sum(~a & b)),
            "seconds": round(seconds, 1)}, indent=2) + "\n")


if __name__ == "__main__":
    main()
