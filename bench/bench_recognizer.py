"""Faces per second of the two dlib paths, and samples per second of both training loops.

    python bench/bench_recognizer.py [--faces 60]

In one run, on the lfw-10x10 photos:

* dlib itself: ``dlib.face_recognition_model_v1.compute_face_descriptor`` on dlib's own chips,
  one face at a time (dlib's Python API), one thread;
* occgen's PyTorch port on the same chips, batched, at 1 and at 2 threads;
* occgen's full recognizer path from the canonical 112 crop (the fixed chip warp included).

Training rates are read from the metrics files that ``occgen demo`` writes (pass ``--demo DIR``).

``--roofline`` adds what bounds the port on this CPU, in the same run: the network's multiply-adds
per face (counted by hooks on every convolution and linear layer, at dlib's 150x150 chip), the
float32 rate one core reaches on a large matrix product (``torch.mm``, the best case for its
vector units), and from the two the most faces a second one core could give at that rate, beside
what the port gives and what 20x dlib would ask.  To see an AVX2-only machine's bound on a CPU
that has AVX-512, hold oneDNN and MKL to AVX2:
``ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2 python bench/bench_recognizer.py --roofline``.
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

from occgen.models.device import cpu_description  # noqa: E402

LFW = ROOT.parent / "shared" / "data" / "lfw-10x10"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--faces", type=int, default=60)
    ap.add_argument("--demo", default=None, help="a demo output folder, for the training rates")
    ap.add_argument("--roofline", action="store_true", help="the port's multiply-adds against one core's float32 "
                                                          "peak on a matrix product")
    args = ap.parse_args()
    import dlib
    import torch

    from occgen.core.imageio import decode_rgb
    from occgen.inputs.faces import align
    from occgen.models.recognizers import load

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
    one, two = (rows[f"occgen torch port on dlib chips, batch 64, {n} thread(s)"] for n in (1, 2))
    print(f"\nport, 1 thread, vs dlib: {one / base:.1f}x; 2 threads vs 1: {two / one:.2f}x")
    if args.roofline:
        torch.set_num_threads(1)
        macs = multiply_adds(rec.net, torch.from_numpy(chips[:1]))
        peak = matmul_gflops()
        port = rows["occgen torch port on dlib chips, batch 64, 1 thread(s)"]
        print(f"\nroofline on {cpu_description()} (torch's kernels: {torch.backends.cpu.get_cpu_capability()}), "
              f"one thread, float32: the port does {macs / 1e9:.3f} G multiply-adds a face; a {MATMUL}x{MATMUL} "
              f"matrix product runs at {peak:.0f} GFLOP/s, so one core gives at most {peak * 1e9 / (2 * macs):.0f} "
              f"faces/s; the port gives {port:.1f} ({2 * macs * port / 1e9:.0f} GFLOP/s, "
              f"{2 * macs * port / 1e9 / peak:.0%} of the product's rate); 20x dlib is {20 * base:.0f} faces/s")
    if args.demo:
        for kind in ("apdc", "mr"):
            m = json.loads((Path(args.demo) / f"{kind}.metrics.json").read_text())
            print(f"train {kind}: {m['samples_per_second']:.0f} samples/s ({m['train_size']} training samples, {m['seconds']:.0f}s)")


MATMUL = 2048


def multiply_adds(net, chip) -> int:
    """The multiply-adds of one forward pass of ``net`` on one chip (HxWx3 uint8, as a batch of
    one), counted on every convolution and linear product it calls: what the arithmetic cannot go
    below."""
    import torch
    import torch.nn.functional as F
    from torch.overrides import TorchFunctionMode

    total = [0]

    class Count(TorchFunctionMode):
        def __torch_function__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            if func in (F.conv2d, F.linear):  # weight: (out, in / groups, kh, kw) or (out, in)
                total[0] += out.numel() * int(np.prod(args[1].shape[1:]))
            return out

    with torch.inference_mode(), Count():
        net(chip.permute(0, 3, 1, 2).float().contiguous(), maps=False)
    return total[0]


def matmul_gflops() -> float:
    """One thread's float32 rate on a large square matrix product (2 flops a multiply-add)."""
    import torch

    a, b = torch.randn(MATMUL, MATMUL), torch.randn(MATMUL, MATMUL)
    seconds = best_of(lambda: torch.mm(a, b), repeat=5)
    return 2 * MATMUL ** 3 / seconds / 1e9


if __name__ == "__main__":
    main()
