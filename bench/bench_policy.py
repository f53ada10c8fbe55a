"""How long the robot's policy takes to decide, on one core.

    python bench/bench_policy.py [--models DIR] [--repeat 30]

Trains nothing: it needs the models of a demo (``occgen demo --quick --out DIR`` makes some in
seconds; the default is ``demo-out``).  On one thread (``torch.set_num_threads(1)``), median of
``--repeat`` calls each:

* the face search and alignment on a VGA frame (640x480, the face at 224x224 in it): dlib's
  detector (the frame doubled once first, as the pipeline aligns photos, and not at all), its
  landmarks and the warp to the template;
* ``decide`` on the aligned crop (the recognizer's embedding and map, the APDC), in fp32 and, where
  the CPU computes it natively, bf16;
* ``decide`` on the VGA frame, face search included;
* ``after_trial`` on two aligned crops (the MR);
* the same networks exported to ONNX (``occgen export-models``) on onnxruntime, one thread.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.timing import scratch  # noqa: E402


def median_ms(fn, repeat: int) -> float:
    fn()  # warm
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="demo-out")
    ap.add_argument("--repeat", type=int, default=30)
    args = ap.parse_args()

    import cv2
    import numpy as np
    import torch

    import occgen
    from occgen.core import imageio
    from occgen.models.device import cpu_description, cpu_has_bf16
    from occgen.robot import ActivePolicy
    from occgen.robot.onnx import ExportModelsConfig, OnnxPolicy

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    face = imageio.decode_rgb(sorted((ROOT / "occgen" / "sample" / "faces").glob("*/*.jpg"))[0].read_bytes())
    frame = np.full((480, 640, 3), 90, np.uint8)
    frame[100:324, 300:524] = cv2.resize(face, (224, 224), interpolation=cv2.INTER_LINEAR)
    def measure(precision: str) -> tuple[list, str]:
        policy = ActivePolicy(args.models, precision=precision)
        quick = ActivePolicy(args.models, precision=precision, upsample=0)
        crop, _ = policy.aligned(frame)
        assert crop is not None and quick.aligned(frame)[0] is not None, "no face found in the bench's frame"
        shifted = np.roll(crop, 4, axis=1)
        rows = [("face search and alignment, VGA frame, upsample 1", "",
                 median_ms(lambda: policy.aligned(frame), args.repeat)),
                ("face search and alignment, VGA frame, upsample 0", "",
                 median_ms(lambda: quick.aligned(frame), args.repeat))]
        rows.append(("decide, aligned crop", precision, median_ms(lambda: policy.decide(crop), args.repeat)))
        rows.append(("decide, VGA frame, upsample 1 (face search included)", precision,
                     median_ms(lambda: policy.decide(frame), args.repeat)))
        rows.append(("decide, VGA frame, upsample 0 (face search included)", precision,
                     median_ms(lambda: quick.decide(frame), args.repeat)))
        rows.append(("after_trial, two aligned crops", precision,
                     median_ms(lambda: policy.after_trial(crop, shifted), args.repeat)))
        return rows, policy.recognizer.id

    rows, recognizer = measure("fp32")
    if cpu_has_bf16():
        rows += measure("bf16")[0][2:]
    with scratch("policy") as tmp:  # the same networks exported to ONNX, on onnxruntime's one thread
        occgen.run(ExportModelsConfig(models=args.models), str(tmp / "onnx"))
        onnx, quick = OnnxPolicy(str(tmp / "onnx")), OnnxPolicy(str(tmp / "onnx"), upsample=0)
        crop = onnx.aligned(frame)[0]
        shifted = np.roll(crop, 4, axis=1)
        rows.append(("decide, aligned crop", "onnxruntime", median_ms(lambda: onnx.decide(crop), args.repeat)))
        rows.append(("decide, VGA frame, upsample 0 (face search included)", "onnxruntime",
                     median_ms(lambda: quick.decide(frame), args.repeat)))
        rows.append(("after_trial, two aligned crops", "onnxruntime",
                     median_ms(lambda: onnx.after_trial(crop, shifted), args.repeat)))
    print(f"CPU: {cpu_description()}; one thread; median of {args.repeat}; recognizer {recognizer}")
    print("| call | precision | ms |\n|---|---|---|")
    for name, precision, ms in rows:
        print(f"| {name} | {precision} | {ms:.1f} |")


if __name__ == "__main__":
    main()
