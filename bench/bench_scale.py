"""Worker scaling, peak memory, and shard read throughput into a PyTorch loop.

    python bench/bench_scale.py [--num 4000] [--rounds 3] [--memory 2000,10000] [--objects N]

In one run, on the shipped sample's faces and train objects:

* compose + render of ``--num`` samples with 1 and with 2 local workers (wall time, best of
  ``--rounds`` interleaved rounds; the ratio is the scaling), and for each run how many cores
  were busy and the CPU time a sample took (the whole machine's, from /proc/stat);
* peak RSS of the whole process tree (the largest process, and the sum of the main process and
  its largest worker) for compose + render runs of each ``--memory`` size, one worker each, run
  in fresh subprocesses;
* samples per second decoded by a PyTorch DataLoader over the pairs shards (x_t and x_t+1 as
  uint8 tensors), with 0 and 2 loader workers.
"""

from __future__ import annotations

import argparse
import atexit
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SAMPLE = ROOT / "occgen" / "sample"


def objects(tmp: Path) -> Path:
    from occgen.stages.extract import ExtractConfig, extract

    out = tmp / "objects"
    extract(ExtractConfig(annotations=str(SAMPLE / "coco" / "instances_train2017.json"),
                          images=str(SAMPLE / "coco" / "images")), str(out))
    return out


def many_objects(src: Path, out: Path, count: int) -> Path:
    """An objects folder of ``count`` train objects: the sample's objects repeated under new ids,
    to measure compose's memory with a COCO-sized object bank."""
    from occgen import formats
    from occgen.runtime import output as outputs
    from occgen.runtime.stage import stage_of_table

    rows = [r for r in formats.read_table(src).to_pylist() if r["split"] == "train"]
    per_shard = 2000
    shards = (count + per_shard - 1) // per_shard
    output = outputs.open_output(out, stage_of_table("objects"), {"replicated_from": str(src), "count": count}, shards)
    for i in range(shards):
        part = [dict(rows[j % len(rows)], object_id=f"train-copy-{j}") for j in range(i * per_shard, min(count, (i + 1) * per_shard))]
        output.record(formats.write_shard(out, i, "objects", part), {"kept": len(part)})
    return out


def compose_render(objects_dir: Path, out: Path, num: int, workers: int) -> float:
    from occgen.stages.compose import ComposeConfig, compose
    from occgen.stages.render import RenderConfig, render

    t = time.perf_counter()
    compose(ComposeConfig(faces=str(SAMPLE / "faces"), objects=str(objects_dir), num=num, samples_per_shard=250),
            str(out / "scenes"), workers=workers)
    render(RenderConfig(scenes=str(out / "scenes")), str(out / "pairs"), workers=workers)
    return time.perf_counter() - t


def machine_busy_seconds() -> float | None:
    """CPU time the whole machine has spent busy (user, nice, system, interrupts), from
    /proc/stat; None where there is none.  Counts the pool's workers, which are not this
    process's children (they come from the fork server)."""
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except OSError:
        return None
    return (fields[0] + fields[1] + fields[2] + fields[5] + fields[6]) / os.sysconf("SC_CLK_TCK")


def memory_child(objects_dir: str, out: str, num: int) -> None:
    compose_render(Path(objects_dir), Path(out), num, 1)
    print(json.dumps({"max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--num", type=int, default=4000)
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds of the scaling runs")
    ap.add_argument("--memory", default="2000,10000")
    ap.add_argument("--objects", type=int, default=0,
                    help="measure memory with a bank of this many objects (the sample's, repeated)")
    ap.add_argument("--child", nargs=3)
    args = ap.parse_args()
    if args.child:
        memory_child(args.child[0], args.child[1], int(args.child[2]))
        return
    tmp = Path(tempfile.mkdtemp())
    atexit.register(shutil.rmtree, tmp, True)  # several GB of shards at --num 24000
    objs = objects(tmp)
    if args.num:
        # interleaved rounds, the best of each kept: this shared machine's speed drifts by up to 2x
        # within minutes, and a slow spell then hits both worker counts alike
        t1 = t2 = float("inf")
        for r in range(args.rounds):
            for w in (1, 2):
                out = tmp / f"w{w}" if r == 0 else Path(tempfile.mkdtemp(dir=tmp))
                busy = machine_busy_seconds()
                t = compose_render(objs, out, args.num, w)
                if busy is not None:
                    busy = machine_busy_seconds() - busy
                    print(f"  round {r + 1}, {w} worker(s): {t:.1f}s, cores busy {busy / t:.2f}, "
                          f"CPU {busy / args.num * 1e3:.2f} ms a sample")
                t1, t2 = (min(t1, t), t2) if w == 1 else (t1, min(t2, t))
                if r:
                    shutil.rmtree(out)
        print(f"compose + render of {args.num} samples, best of {args.rounds}: 1 worker {t1:.1f}s "
              f"({args.num / t1:.0f}/s), 2 workers {t2:.1f}s ({args.num / t2:.0f}/s): {t1 / t2:.2f}x")
    if args.objects:
        objs = many_objects(objs, tmp / "many_objects", args.objects)
        size = sum(p.stat().st_size for p in objs.glob("part-*.parquet")) / 1e6
        print(f"object bank: {args.objects} objects, {size:.0f} MB of shards")
    for n in (int(v) for v in args.memory.split(",") if v):
        proc = subprocess.run([sys.executable, __file__, "--child", str(objs), str(tmp / f"m{n}"), str(n)],
                              capture_output=True, text=True, check=True)
        rss = json.loads(proc.stdout.strip().splitlines()[-1])["max_rss_mb"]
        print(f"peak RSS, compose + render of {n} samples: {rss:.0f} MB")
    if not args.num:
        return

    from torch.utils.data import DataLoader

    from occgen.formats.dataset import ShardDataset

    data = ShardDataset(str(tmp / "w1" / "pairs"), columns=["image", "next_image", "ratio"],
                        where=lambda r: r["ratio"] is not None)
    for workers in (0, 2):
        loader = DataLoader(data, batch_size=64, shuffle=False, num_workers=workers)
        t = time.perf_counter()
        n = sum(len(batch["ratio"]) for batch in loader)
        dt = time.perf_counter() - t
        print(f"DataLoader over pairs, {workers} loader workers: {n / dt:.0f} pairs/s ({n} pairs, two JPEGs each)")


if __name__ == "__main__":
    main()
