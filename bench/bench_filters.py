"""What a dataset's ``where`` filter costs to build, and the rows each DDP rank gets.

    python bench/bench_filters.py [--num 2000] [--rounds 3]

Composes ``--num`` scenes from the shipped sample (a quarter of them ``none``) and renders their
pairs, then builds ``ShardDataset(pairs, columns=[image, next_image, ratio], where=...)`` in one
run, best of ``--rounds`` interleaved rounds:

* row function over every column: the function tested on each row with all the dataset's columns
  converted to Python, images included (how ``where`` was evaluated before it read only the
  columns a filter names);
* row function: the same function on the non-image columns;
* ``where="trials"``: the word, a pyarrow expression on ``trial_index`` alone.

Then it prints the rows of each rank of ``ShardIterableDataset`` at world sizes 2, 3 and 4 (and
each worker's of two), with and without ``drop_last``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.bench_dataloader import COLUMNS, make_pairs  # noqa: E402
from bench.timing import rows_and_rounds, scratch  # noqa: E402
from occgen.models.device import cpu_description  # noqa: E402


def main() -> None:
    args = rows_and_rounds(__doc__)

    from occgen.formats.dataset import ShardDataset, ShardIterableDataset, _Folder

    with scratch("filters") as tmp:
        pairs = make_pairs(tmp, args.num, none_fraction=0.25)
        keep = lambda r: r["ratio"] is not None  # noqa: E731

        def every_column():  # the filter as it was: each row of every selected column, in Python
            folder = _Folder(str(pairs), COLUMNS)
            kept = [(k, j) for k in range(len(folder.groups)) for j, r in enumerate(folder.read_group(k)) if keep(r)]
            return len(kept)

        ways = {
            "row function over every column (before)": every_column,
            "row function, non-image columns": lambda: len(ShardDataset(str(pairs), columns=COLUMNS, where=keep)),
            'where="trials" (pyarrow expression)': lambda: len(ShardDataset(str(pairs), columns=COLUMNS,
                                                                             where="trials")),
        }
        best = {name: float("inf") for name in ways}
        counts = {}
        for _ in range(args.rounds):
            for name, build in ways.items():
                t = time.perf_counter()
                counts[name] = build()
                best[name] = min(best[name], time.perf_counter() - t)
        rows = ShardDataset(str(pairs), columns=["sample_id"])
        total = len(rows)
        print(f"CPU: {cpu_description()}; {total} pairs rows, {counts[next(iter(counts))]} with a trial")
        base = best[next(iter(best))]
        print("| filter | build (s) | ms a row | speed-up |\n|---|---|---|---|")
        for name, sec in best.items():
            assert counts[name] == counts[next(iter(counts))]
            print(f"| {name} | {sec:.3f} | {1000 * sec / total:.4f} | {base / sec:.1f}x |")

        print("\n| world size | drop_last | rows of each rank | rows of each worker (2 a rank) |\n|---|---|---|---|")
        for world in (2, 3, 4):
            for drop_last in (False, True):
                ranks = [ShardIterableDataset(str(pairs), columns=["sample_id"], where="trials", shuffle_seed=0,
                                              rank=r, world_size=world, drop_last=drop_last) for r in range(world)]
                workers = sorted({len(d.positions(w, 2)) for d in ranks for w in range(2)})
                print(f"| {world} | {drop_last} | {', '.join(str(len(d)) for d in ranks)} | "
                      f"{' or '.join(map(str, workers))} |")



if __name__ == "__main__":
    main()
