"""Ways to run dlib's network on one core, on real faces: precision, layout, batch size,
torch.compile, ONNX Runtime, and the chip warp's share.

    python bench/bench_embed_options.py [--faces 256] [--repeat 3]

The faces are the shipped sample's aligned crops (repeated to ``--faces``), warped to dlib's chip
once.  Each way runs the network on all of them in batches, held to one thread, best of
``--repeat``; the level3 map is kept, as embed keeps it.  Printed: faces/s, the ratio to float32
as embed ran it before bf16, and the largest descriptor distance to that float32 run.
"""

from __future__ import annotations

import argparse
import copy
import io
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from timing import best_of  # noqa: E402


def best(fn, repeat: int) -> float:
    """The best of ``repeat`` timings of ``fn()`` after one untimed call (a warm-up)."""
    fn()
    return best_of(fn, repeat)


def main() -> None:
    import torch

    from occgen.core import imageio
    from occgen.models.recognizers.dlib import DlibRecognizer, _network, crop_to_chip

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--faces", type=int, default=256)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    photos = sorted((ROOT / "occgen" / "sample" / "faces").rglob("*.jpg"))
    crops = np.stack([imageio.decode_rgb(photos[i % len(photos)].read_bytes()) for i in range(args.faces)])
    chips = crop_to_chip(crops)
    x = torch.from_numpy(chips).permute(0, 3, 1, 2).float()  # NHWC in memory, as embed feeds it
    rows = []

    def run(net, batch, ctx=None, dtype=None, fmt=None):
        outs = []
        with torch.inference_mode():
            for s in range(0, len(x), batch):
                xb = x[s:s + batch]
                xb = xb.contiguous(memory_format=fmt) if fmt is not None else xb
                xb = xb.to(dtype) if dtype is not None else xb
                if ctx is not None:
                    with ctx():
                        d, _ = net(xb)
                else:
                    d, _ = net(xb)
                outs.append(d.float())
        return torch.cat(outs).numpy()

    reference = run(_network("cpu", False), 64)

    def record(name, fn):
        seconds = best(fn, args.repeat)
        rows.append((name, len(x) / seconds, fn))

    bf16 = lambda: torch.autocast("cpu", dtype=torch.bfloat16)  # noqa: E731
    record("fp32 (embed before bf16; --precision fp32)", lambda: run(_network("cpu", False), 64))
    record("fp32, channels-last weights and input", lambda: run(_network("cpu", True), 64,
                                                                fmt=torch.channels_last))
    record("bf16 autocast, NCHW", lambda: run(_network("cpu", False), 64, bf16, fmt=torch.contiguous_format))
    for batch in (16, 32, 64, 128):
        record(f"bf16 autocast, channels-last, batch {batch}" + (" (embed's default)" if batch == 64 else ""),
               lambda batch=batch: run(_network("cpu", True), batch, bf16))
    bf16_weights = copy.deepcopy(_network("cpu", True)).to(torch.bfloat16)
    record("bf16 weights and input (no autocast), channels-last", lambda: run(bf16_weights, 64, dtype=torch.bfloat16))
    t = time.perf_counter()
    compiled = _network("cpu", True, True)
    run(compiled, 64, bf16)
    compile_seconds = time.perf_counter() - t
    record(f"bf16 autocast, channels-last, torch.compile (--compile; {compile_seconds:.0f} s to compile)",
           lambda: run(compiled, 64, bf16))
    try:
        import onnxruntime as ort

        class Descriptor(torch.nn.Module):
            def __init__(self, net):
                super().__init__()
                self.net = net

            def forward(self, inp):
                d, m = self.net(inp)
                return d, m["level3"]

        buf = io.BytesIO()
        torch.onnx.export(Descriptor(_network("cpu", False)), x[:64].contiguous(), buf, input_names=["x"],
                          dynamic_axes={"x": {0: "n"}}, dynamo=False)
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        session = ort.InferenceSession(buf.getvalue(), options, providers=["CPUExecutionProvider"])

        def run_ort():
            return np.concatenate([session.run(None, {"x": x[s:s + 64].contiguous().numpy()})[0]
                                   for s in range(0, len(x), 64)])
        seconds = best(run_ort, args.repeat)
        rows.append(("ONNX Runtime, fp32, the exported port", len(x) / seconds, run_ort))
    except Exception as e:  # noqa: BLE001 - recorded, not fatal
        print(f"ONNX Runtime: not measured ({type(e).__name__}: {str(e)[:200]})")
    warp = best(lambda: crop_to_chip(crops), args.repeat)
    rec = DlibRecognizer()
    whole = best(lambda: rec(crops, ("level3",)), args.repeat)
    base = rows[0][1]
    print(f"{len(x)} faces, one thread; the chip warp (OpenCV, per face) takes {1e3 * warp / len(x):.3f} ms a face, "
          f"{warp / whole:.1%} of the fp32 embed of a batch")
    print("| way | faces/s | vs fp32 | largest descriptor distance to fp32 |")
    print("|---|---|---|---|")
    for name, rate, fn in rows:
        dist = float(np.linalg.norm(fn() - reference, axis=1).max())
        print(f"| {name} | {rate:.1f} | {rate / base:.2f}x | {dist:.2g} |")


if __name__ == "__main__":
    main()
