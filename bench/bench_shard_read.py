"""What checking a shard's sha256 as it is read costs, against reading it without the check.

Makes a pairs folder from the shipped sample (compose + render), then reads every shard's rows the
way render and embed read their input, three ways, interleaved, best of each kept:

* ``floor``: the file's bytes read, nothing else;
* ``plain``: ``pyarrow.parquet.ParquetFile(path)`` and its batches (the reader before the check);
* ``occgen``: :func:`occgen.formats.open_shard` with the recorded sha256 (bytes read once, hashed,
  decoded from memory).

    python bench/bench_shard_read.py [--num 600] [--rounds 5]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from occgen import formats
from occgen.demo import sample_dir
from occgen.stages.compose import ComposeConfig, compose
from occgen.stages.extract import ExtractConfig, extract
from occgen.stages.render import RenderConfig, render


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--num", type=int, default=600)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    sample = sample_dir()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        extract(ExtractConfig(annotations=str(sample / "coco" / "instances_train2017.json"),
                              images=str(sample / "coco" / "images")), str(tmp / "objects"))
        compose(ComposeConfig(faces=str(sample / "faces"), objects=str(tmp / "objects"), num=args.num, seed=0,
                              samples_per_shard=200), str(tmp / "scenes"), cache_dir=str(tmp / "cache"))
        render(RenderConfig(scenes=str(tmp / "scenes"), seed=0), str(tmp / "pairs"))
        entries = formats.shard_entries(tmp / "pairs")
        size = sum(e["bytes"] for e in entries)

        def floor():
            for e in entries:
                e["path"].read_bytes()

        def plain():
            for e in entries:
                for batch in pq.ParquetFile(e["path"]).iter_batches(batch_size=formats.PART_ROWS):
                    _ = batch.num_rows

        def occgen():
            for e in entries:
                for batch in formats.open_shard(e["path"], e["sha256"]).iter_batches(batch_size=formats.PART_ROWS):
                    _ = batch.num_rows

        best = {"floor": float("inf"), "plain": float("inf"), "occgen": float("inf")}
        for _ in range(args.rounds):
            for name, fn in (("floor", floor), ("plain", plain), ("occgen", occgen)):
                t = time.perf_counter()
                fn()
                best[name] = min(best[name], time.perf_counter() - t)
        print(f"pairs folder: {len(entries)} shards, {size / 1e6:.1f} MB")
        for name, seconds in best.items():
            print(f"{name:7s} {seconds * 1000:8.1f} ms  {size / seconds / 1e6:8.0f} MB/s")
        print(f"occgen / plain: {best['occgen'] / best['plain']:.2f}x the time; "
              f"the check costs {(best['occgen'] - best['plain']) * 1e3 / (size / 1e6):.2f} ms per MB")

        # in context: render's shard task over the scenes, reading its input with and without the check
        import dataclasses

        from occgen.stages.render import prepare

        task = prepare(RenderConfig(scenes=str(tmp / "scenes"), seed=0, inputs={"bench": 1}), str(tmp / "again"))
        (tmp / "again").mkdir()
        unchecked = dataclasses.replace(task, hashes=None)
        times = {"checked": float("inf"), "unchecked": float("inf")}
        for _ in range(args.rounds):
            for name, t in (("checked", task), ("unchecked", unchecked)):
                start = time.perf_counter()
                for i in range(t.num_shards):
                    t(i)
                times[name] = min(times[name], time.perf_counter() - start)
        scenes = sum(task.rows_per_shard)
        print(f"render over {scenes} scenes: {scenes / times['unchecked']:.0f} scenes/s reading unchecked, "
              f"{scenes / times['checked']:.0f} checked ({times['checked'] / times['unchecked']:.3f}x the time)")


if __name__ == "__main__":
    main()
