"""train mr at its defaults: this checkout against a previous one, in one run, on one and two threads.

    git worktree add /tmp/occgen-previous <commit>
    ln -s ../schemas /tmp/occgen-previous/occgen/schemas   # its schemas, not the installed ones
    python bench/bench_mr.py --previous /tmp/occgen-previous [--scenes 600] [--rounds 2] [--seeds 0,1]

The pairs are composed and rendered once from the shipped sample (``--scenes`` scenes, 3 trials
each, as the demo's label pairs).  Each training runs in a fresh process with ``--threads``
threads, in float32, at each checkout's default backbone and epochs, the previous checkout's and
this one's in alternation; the fastest of ``--rounds`` is kept for the speed, and the validation
MAE of each seed is printed.  samples/s counts every sample of every epoch over the whole
command's time, its loading included (the views are decoded into the cache before the first
round, so every timed run reads the cache).  Also printed: the profile of one step of each
backbone (input preparation, forward, backward, optimiser), and the projection to 5M samples.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

TRAIN = """
import json, time, torch
torch.set_num_threads({threads})
from occgen.train import MrConfig, train_mr
t = time.perf_counter()
m = train_mr(MrConfig(data={pairs!r}, precision="fp32", seed={seed}, cache={cache!r}), {out!r})
s = time.perf_counter() - t
cfg = json.load(open({out!r}.replace(".pt", ".metrics.json")))
print(json.dumps({{"seconds": s, "samples_per_s": len(m["loss_per_epoch"]) * m["train_size"] / s,
                  "val_mae": m["val_mae"], "epochs": len(m["loss_per_epoch"]), "train_size": m["train_size"]}}))
"""

PROFILE = """
import json, time, torch
import torch.nn.functional as F
torch.set_num_threads({threads})
from occgen.models import MovementRegressor
for backbone in ("small_cnn", "lean_cnn", "patch_cnn"):
    for layout in ("contiguous", "channels_last"):
        fmt = torch.channels_last if layout == "channels_last" else torch.contiguous_format
        model = MovementRegressor(size=64, width=16, backbone=backbone).to(memory_format=fmt)
        opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
        a = torch.randint(0, 255, (32, 64, 64, 3), dtype=torch.uint8)
        c, r = a.flip(2), torch.rand(32)
        spent = dict(inputs=0.0, forward=0.0, backward=0.0, optimiser=0.0)
        for step in range(28):
            t0 = time.perf_counter(); x = model.inputs(a, c).contiguous(memory_format=fmt)
            t1 = time.perf_counter(); loss = F.smooth_l1_loss(model(x), r, beta=0.05)
            t2 = time.perf_counter(); opt.zero_grad(); loss.backward()
            t3 = time.perf_counter(); opt.step(); t4 = time.perf_counter()
            if step >= 4:
                for k, v in zip(spent, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                    spent[k] += v
        total = sum(spent.values())
        print(json.dumps({{"backbone": backbone, "layout": layout, "samples_per_s": 24 * 32 / total,
                          "shares": {{k: round(v / total, 2) for k, v in spent.items()}}}}))
"""


def run(code: str, checkout: Path, threads: int) -> list[dict]:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=checkout,
                         env=dict(os.environ, PYTHONPATH=str(checkout), OMP_NUM_THREADS=str(threads)))
    if out.returncode:
        raise SystemExit(out.stderr[-3000:])
    return [json.loads(line) for line in out.stdout.strip().splitlines() if line.startswith("{")]


def main() -> None:
    from bench_training import pairs

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--previous", required=True, help="a checkout of the previous code")
    ap.add_argument("--scenes", type=int, default=600)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--threads", default="1,2", help="thread counts to measure, comma-separated")
    ap.add_argument("--work", default=None)
    ap.add_argument("--profile-only", action="store_true", help="only the profile of one step of each backbone")
    args = ap.parse_args()
    if args.profile_only:
        for threads in (int(t) for t in args.threads.split(",")):
            for r in run(PROFILE.format(threads=threads), ROOT, threads):
                print(f"profile, {threads} thread(s): {r['backbone']} {r['layout']}: {r['samples_per_s']:.0f} "
                      f"samples/s a step, shares {r['shares']}")
        return
    work = Path(args.work or tempfile.mkdtemp(prefix="occgen-bench-mr-"))
    data = str(pairs(work, args.scenes))
    checkouts = {"previous": Path(args.previous).resolve(), "this": ROOT}
    seeds = [int(s) for s in args.seeds.split(",")]
    cpu = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")), "?")
    flags = open("/proc/cpuinfo").read()
    print(f"CPU: {cpu}; avx512f {'avx512f' in flags}, amx_bf16 {'amx_bf16' in flags}; pairs: {data}")
    for threads in (int(t) for t in args.threads.split(",")):
        best: dict = {}
        mae: dict = {}
        for _rnd in range(args.rounds):
            for seed in seeds:
                for name, checkout in checkouts.items():
                    (r,) = run(TRAIN.format(threads=threads, pairs=data, seed=seed, cache=str(work / f"cache-{name}"),
                                            out=str(work / f"mr-{name}-{seed}" / "mr.pt")), checkout, threads)
                    mae.setdefault(name, {})[seed] = r["val_mae"]
                    if name not in best or r["samples_per_s"] > best[name]["samples_per_s"]:
                        best[name] = r
        p, t = best["previous"], best["this"]
        print(f"\n{threads} thread(s): | measure | previous | this checkout | this / previous |")
        print("|---|---|---|---|")
        print(f"| samples/s ({p['epochs']} and {t['epochs']} epochs, loading included) | {p['samples_per_s']:.0f} | "
              f"{t['samples_per_s']:.0f} | {t['samples_per_s'] / p['samples_per_s']:.2f}x |")
        print(f"| seconds of one training ({p['train_size']} pairs) | {p['seconds']:.1f} | {t['seconds']:.1f} | "
              f"{p['seconds'] / t['seconds']:.2f}x less |")
        for seed in seeds:
            print(f"| validation MAE, seed {seed} | {mae['previous'][seed]:.4f} | {mae['this'][seed]:.4f} | |")
        mean = {k: sum(v.values()) / len(v) for k, v in mae.items()}
        print(f"| validation MAE, mean | {mean['previous']:.4f} | {mean['this']:.4f} | |")
        hours = {k: 5e6 * b["epochs"] / b["samples_per_s"] / 3600 for k, b in best.items()}
        print(f"| 5M pairs at the default epochs, hours on {threads} thread(s) | {hours['previous']:.1f} | "
              f"{hours['this']:.1f} | |")
        for r in run(PROFILE.format(threads=threads), ROOT, threads):
            print(f"profile, {threads} thread(s): {r['backbone']} {r['layout']}: {r['samples_per_s']:.0f} samples/s "
                  f"a step, shares {r['shares']}")


if __name__ == "__main__":
    main()
