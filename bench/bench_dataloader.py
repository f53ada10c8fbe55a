"""Shuffled against sequential reading of a pairs folder through a PyTorch DataLoader.

    python bench/bench_dataloader.py [--num 2000] [--rounds 3] [--workers 0]

Composes ``--num`` scenes from the shipped sample and renders their pairs (3 trials each), then
reads x_t, x_t+1 and the ratio of every trial row (two JPEG decodes a row), batch 64, in one run:

* sequential: ``ShardDataset`` with ``shuffle=False``: the floor that shuffling is measured by;
* shuffle=True: ``ShardDataset`` with DataLoader's own random permutation (every item can be in
  another row group);
* row-group sampler: ``ShardDataset`` with ``RowGroupShuffleSampler`` (row groups in random order,
  rows shuffled within windows of 4 groups);
* shuffle buffer: ``ShardIterableDataset`` with ``shuffle_seed`` (row groups in random order
  through a 1024-row buffer).

Each figure is rows per second, the best of ``--rounds`` interleaved rounds, with its ratio to
sequential.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SAMPLE = ROOT / "occgen" / "sample"
COLUMNS = ["image", "next_image", "ratio"]


def make_pairs(tmp: Path, num: int, none_fraction: float = 0.0) -> Path:
    from occgen.stages.compose import ComposeConfig, compose
    from occgen.stages.extract import ExtractConfig, extract
    from occgen.stages.render import RenderConfig, render

    extract(ExtractConfig(annotations=str(SAMPLE / "coco" / "instances_train2017.json"),
                          images=str(SAMPLE / "coco" / "images")), str(tmp / "objects"))
    compose(ComposeConfig(faces=str(SAMPLE / "faces"), objects=str(tmp / "objects"), num=num, seed=0,
                          none_fraction=none_fraction, samples_per_shard=500), str(tmp / "scenes"))
    render(RenderConfig(scenes=str(tmp / "scenes"), seed=0), str(tmp / "pairs"))
    return tmp / "pairs"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--workers", type=int, default=0, help="DataLoader workers")
    args = ap.parse_args()

    import torch
    from torch.utils.data import DataLoader

    from occgen.formats.dataset import RowGroupShuffleSampler, ShardDataset, ShardIterableDataset

    torch.set_num_threads(1)
    tmp = Path(tempfile.mkdtemp(prefix="occgen-bench-loader-"))
    try:
        pairs = make_pairs(tmp, args.num)
        keep = lambda r: r["ratio"] is not None  # noqa: E731

        def loaders():
            data = ShardDataset(str(pairs), columns=COLUMNS, where=keep)
            return {
                "sequential": DataLoader(data, batch_size=64, shuffle=False, num_workers=args.workers),
                "shuffle=True": DataLoader(data, batch_size=64, shuffle=True, num_workers=args.workers,
                                           generator=torch.Generator().manual_seed(0)),
                "row-group sampler": DataLoader(data, batch_size=64, num_workers=args.workers,
                                                sampler=RowGroupShuffleSampler(data, seed=0)),
                "shuffle buffer": DataLoader(ShardIterableDataset(str(pairs), columns=COLUMNS, shuffle_seed=0, where=keep),
                                             batch_size=64, num_workers=args.workers,
                                             collate_fn=lambda rows: len(rows)),
            }

        best: dict[str, float] = {}
        for _ in range(args.rounds):
            for name, loader in loaders().items():
                t = time.perf_counter()
                n = 0
                for batch in loader:
                    n += batch if isinstance(batch, int) else len(batch["ratio"])
                rate = n / (time.perf_counter() - t)
                best[name] = max(best.get(name, 0.0), rate)
        rows = len(ShardDataset(str(pairs), columns=["ratio"], where=keep))
        print(f"pairs folder: {args.num} scenes, {rows} trial rows; batch 64, {args.workers} loader workers")
        for name, rate in best.items():
            print(f"  {name:<18} {rate:8.0f} rows/s  {rate / best['sequential']:.2f} of sequential")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
