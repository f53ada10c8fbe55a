"""embed and train mr on one core or more: this checkout beside a previous one, in one run.

    git worktree add /tmp/occgen-previous <commit>
    ln -s ../schemas /tmp/occgen-previous/occgen/schemas   # its schemas, not the installed ones
    python bench/bench_training.py --previous /tmp/occgen-previous [--scenes 600] [--epochs 4] [--rounds 2]

The pairs are composed and rendered once from the shipped sample (``--scenes`` scenes, 3 trials
each).  Each measure runs in a fresh process held to one thread (``torch.set_num_threads(1)``,
one worker), the previous checkout's and this one's in alternation, ``--rounds`` times; the best
of each is kept; embed runs twice in its process and the second run is timed (the first of a
``--compile`` run builds its kernels).  Printed: embed faces/s (each scene embedded twice, as itself and mirrored) and
train mr samples/s (``--epochs`` epochs, the first run of this checkout's decoding its views into
the cache, later ones reading it), with the ratios, the validation MAE of both MRs and the size of
each features folder.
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
SAMPLE = ROOT / "occgen" / "sample"


def pairs(work: Path, scenes: int) -> Path:
    from occgen.stages.compose import ComposeConfig, compose
    from occgen.stages.extract import ExtractConfig, extract
    from occgen.stages.render import RenderConfig, render

    if not (work / "pairs" / "_manifest.json").is_file():
        extract(ExtractConfig(annotations=str(SAMPLE / "coco" / "instances_train2017.json"),
                              images=str(SAMPLE / "coco" / "images")), str(work / "objects"))
        compose(ComposeConfig(faces=str(SAMPLE / "faces"), objects=str(work / "objects"), num=scenes),
                str(work / "scenes"))
        render(RenderConfig(scenes=str(work / "scenes")), str(work / "pairs"))
    return work / "pairs"


EMBED = """
import json, shutil, time, torch
torch.set_num_threads({threads})
from pathlib import Path
from occgen.stages.embed import EmbedConfig, embed  # noqa: E402
out = Path({out!r}); shutil.rmtree(out, ignore_errors=True)
t = time.perf_counter()
m = embed(EmbedConfig(data={pairs!r}{extra}), str(out))
s = time.perf_counter() - t
rows = sum(e["rows"] for e in m["shards"])
# the compiled network's kernels are built on its first batches: timed apart, on a second run
t = time.perf_counter()
shutil.rmtree(out); embed(EmbedConfig(data={pairs!r}{extra}), str(out))
again = time.perf_counter() - t
print(json.dumps({{"seconds": again, "first_run_seconds": s, "faces_per_s": 2 * rows / again,
                  "bytes": sum(e["bytes"] for e in m["shards"])}}))
"""

TRAIN = """
import json, shutil, time, torch
torch.set_num_threads({threads})
from pathlib import Path
from occgen.train import MrConfig, train_mr
out = Path({out!r}); shutil.rmtree(out / "mr.pt", ignore_errors=True)
t = time.perf_counter()
m = train_mr(MrConfig(data={pairs!r}, epochs={epochs}{extra}), str(out / "mr.pt"))
s = time.perf_counter() - t
print(json.dumps({{"seconds": s, "samples_per_s": {epochs} * m["train_size"] / s, "val_mae": m["val_mae"]}}))
"""


def run(code: str, checkout: Path, threads: int) -> dict:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=checkout,
                         env=dict(os.environ, PYTHONPATH=str(checkout), OMP_NUM_THREADS=str(threads)))
    if out.returncode:
        raise SystemExit(out.stderr[-3000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--previous", required=True, help="a checkout of the previous code")
    ap.add_argument("--scenes", type=int, default=600)
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1, help="PyTorch threads of each run")
    ap.add_argument("--work", default=None)
    args = ap.parse_args()
    work = Path(args.work or tempfile.mkdtemp(prefix="occgen-bench-training-"))
    data = str(pairs(work, args.scenes))
    previous = Path(args.previous).resolve()
    variants = {
        "previous": (previous, ""),
        "fp32": (ROOT, ", precision='fp32', map_dtype='float32'"),
        "default": (ROOT, ""),
        "compiled": (ROOT, ", compile=True"),
    }
    best: dict = {}
    for _ in range(args.rounds):
        for name, (checkout, extra) in variants.items():
            r = run(EMBED.format(out=str(work / f"features-{name}"), pairs=data, extra=extra, threads=args.threads),
                    checkout, args.threads)
            if name not in best.setdefault("embed", {}) or r["seconds"] < best["embed"][name]["seconds"]:
                best["embed"][name] = r
            if name == "compiled":  # the MR has no compiled variant
                continue
            mr_extra = ", precision='fp32'" if name == "fp32" else ""
            r = run(TRAIN.format(out=str(work / f"mr-{name}"), pairs=data, epochs=args.epochs, extra=mr_extra,
                                 threads=args.threads), checkout, args.threads)
            if name not in best.setdefault("mr", {}) or r["seconds"] < best["mr"][name]["seconds"]:
                best["mr"][name] = r
    e, m = best["embed"], best["mr"]
    cores = f"{args.threads} thread{'s' if args.threads > 1 else ''}"
    print(f"pairs: {data}; {cores} a run")
    print("| measure | previous | this checkout, fp32 | this checkout, default | default / previous |")
    print("|---|---|---|---|---|")
    print(f"| embed, faces/s on {cores} | {e['previous']['faces_per_s']:.1f} | {e['fp32']['faces_per_s']:.1f} | "
          f"{e['default']['faces_per_s']:.1f} | {e['default']['faces_per_s'] / e['previous']['faces_per_s']:.2f}x |")
    print(f"| embed with --compile, faces/s on {cores} (its first run, compiling included: "
          f"{e['compiled']['first_run_seconds']:.1f} s) | | | {e['compiled']['faces_per_s']:.1f} | "
          f"{e['compiled']['faces_per_s'] / e['previous']['faces_per_s']:.2f}x |")
    print(f"| features folder, MB | {e['previous']['bytes'] / 2**20:.1f} | {e['fp32']['bytes'] / 2**20:.1f} | "
          f"{e['default']['bytes'] / 2**20:.1f} | {e['default']['bytes'] / e['previous']['bytes']:.2f}x |")
    print(f"| train mr, samples/s on {cores} ({args.epochs} epochs, loading included) | "
          f"{m['previous']['samples_per_s']:.1f} | {m['fp32']['samples_per_s']:.1f} | {m['default']['samples_per_s']:.1f} | "
          f"{m['default']['samples_per_s'] / m['previous']['samples_per_s']:.2f}x |")
    print(f"| train mr, validation MAE | {m['previous']['val_mae']:.4f} | {m['fp32']['val_mae']:.4f} | "
          f"{m['default']['val_mae']:.4f} | |")


if __name__ == "__main__":
    main()
