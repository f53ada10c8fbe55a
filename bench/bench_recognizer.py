"""Faces per second of the two dlib paths, and samples per second of both training loops.

    python bench/bench_recognizer.py [--faces 60]

In one run, on the lfw-10x10 photos:

* dlib itself: ``dlib.face_recognition_model_v1.compute_face_descriptor`` on dlib's own chips,
  one face at a time (dlib's Python API), one thread;
* occgen's PyTorch port on the same chips, batched, at 1 and at 2 threads;
* occgen's full recognizer path from the canonical 112 crop (the fixed chip warp included).

Training rates are read from the metrics files that ``occgen demo`` writes (pass ``--demo DIR``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from timing import best_of  # noqa: E402
LFW = ROOT.parent / "shared" / "data" / "lfw-10x10"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--faces", type=int, default=60)
    ap.add_argument("--demo", default=None, help="a demo output folder, for the training rates")
    args = ap.parse_args()
    import dlib
    import torch

    from occgen.faces import align
    from occgen.imageio import decode_rgb
    from occgen.recognizers import load

    detector = dlib.get_frontal_face_detector()
    sp5 = dlib.shape_predictor(align.model_path("shape_predictor_5_face_landmarks.dat"))
    model = dlib.face_recognition_model_v1(align.model_path("dlib_face_recognition_resnet_model_v1.dat"))
    chips, crops = [], []
    for path in sorted(LFW.glob("*/*.jpg"))[: args.faces]:
        rgb = decode_rgb(path.read_bytes())
        chips.append(dlib.get_face_chip(rgb, sp5(rgb, detector(rgb, 1)[0]), 150, 0.25))
        crops.append(align.align(rgb))
    chips, crops = np.stack(chips), np.stack(crops)
    n = len(chips)
    rec = load("dlib")
    rows = {}
    rows["dlib compute_face_descriptor, one face per call"] = n / best_of(
        lambda: [model.compute_face_descriptor(c) for c in chips], repeat=1)
    for threads in (1, 2):
        torch.set_num_threads(threads)
        rec.chips(chips[:8])  # warm up
        rows[f"occgen torch port on dlib chips, batch 64, {threads} thread(s)"] = n / best_of(lambda: rec.chips(chips))
        rows[f"occgen from the 112 crop (warp + port + level3 map), {threads} thread(s)"] = n / best_of(
            lambda: rec(crops, ("level3",)))
    print("| path | faces/s |\n|---|---|")
    for k, v in rows.items():
        print(f"| {k} | {v:.1f} |")
    base = rows["dlib compute_face_descriptor, one face per call"]
    print(f"\nport, 1 thread, vs dlib: {rows['occgen torch port on dlib chips, batch 64, 1 thread(s)'] / base:.1f}x; "
          f"2 threads vs 1: {rows['occgen torch port on dlib chips, batch 64, 2 thread(s)'] / rows['occgen torch port on dlib chips, batch 64, 1 thread(s)']:.2f}x")
    if args.demo:
        for kind in ("apdc", "mr"):
            m = json.loads((Path(args.demo) / f"{kind}.metrics.json").read_text())
            print(f"train {kind}: {m['samples_per_second']:.0f} samples/s ({m['train_size']} training samples, {m['seconds']:.0f}s)")


if __name__ == "__main__":
    main()
