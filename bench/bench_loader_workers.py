"""occgen's PyTorch datasets through a DataLoader with 0 and 2 workers, against the decode floor.

    python bench/bench_loader_workers.py [--num 2000] [--rounds 3]

Composes ``--num`` scenes from the shipped sample and renders their pairs (3 trials each), then
reads x_t, x_t+1 and the ratio of every trial row, batch 64, in one run (best of ``--rounds``
interleaved rounds):

* floor: the same rows' bytes already in memory, decoded in a loop by the datasets' own decoder
  (two JPEGs a row to uint8 (C, H, W) tensors, the ratio as float32), then batched;
* ``ShardDataset`` in file order, and ``ShardIterableDataset``, each with 0 and 2 loader workers;
* what the handover costs: ``ShardDataset`` with a ``collate_fn`` that keeps the decoded views in
  the worker and hands over a count only, at 0 and 2 workers, and 2 workers under torch's
  ``file_system`` sharing strategy.

Each figure is rows per second, with its ratio to the floor and, for 2 workers, to 0.  Run it on
an otherwise idle machine: workers share its cores with everything else.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.bench_dataloader import COLUMNS, make_pairs  # noqa: E402
from bench.timing import interleaved_best, rows_and_rounds, scratch  # noqa: E402
from occgen.models.device import cpu_description  # noqa: E402


def main() -> None:
    args = rows_and_rounds(__doc__)

    import torch
    from torch.utils.data import DataLoader, default_collate

    from occgen import formats
    from occgen.formats.dataset import ShardDataset, ShardIterableDataset, _Decoder

    torch.set_num_threads(1)
    with scratch("workers") as tmp:
        pairs = make_pairs(tmp, args.num)
        table = formats.read_table(pairs, COLUMNS)
        held = [r for r in table.to_pylist() if r["ratio"] is not None]
        decode = _Decoder(COLUMNS, table.schema)
        rows = len(held)

        def floor():
            n = 0
            for start in range(0, rows, 64):
                batch = default_collate([decode(dict(r)) for r in held[start:start + 64]])
                n += len(batch["ratio"])
            return n

        def loader(data, workers, collate=None, strategy="file_descriptor"):
            def read():
                torch.multiprocessing.set_sharing_strategy(strategy)
                try:
                    batches = DataLoader(data, batch_size=64, num_workers=workers, collate_fn=collate)
                    return sum(b if isinstance(b, int) else len(b["ratio"]) for b in batches)
                finally:
                    torch.multiprocessing.set_sharing_strategy("file_descriptor")
            return read

        def count(batch):  # the views decoded, then kept in the worker
            return len(batch)

        mapped = ShardDataset(str(pairs), columns=COLUMNS, where="trials")
        stream = ShardIterableDataset(str(pairs), columns=COLUMNS, where="trials")
        ways = {"floor (bytes in memory, decoded in a loop)": floor,
                "ShardDataset, 0 workers": loader(mapped, 0), "ShardDataset, 2 workers": loader(mapped, 2),
                "ShardIterableDataset, 0 workers": loader(stream, 0),
                "ShardIterableDataset, 2 workers": loader(stream, 2),
                "ShardDataset, views kept in the worker, 0 workers": loader(mapped, 0, count),
                "ShardDataset, views kept in the worker, 2 workers": loader(mapped, 2, count),
                "ShardDataset, file_system sharing, 2 workers": loader(mapped, 2, None, "file_system")}
        best = interleaved_best(ways, args.rounds, rows)
        print(f"CPU: {cpu_description()}; {rows} trial rows (x_t, x_t+1, ratio), batch 64")
        top = rows / best[next(iter(best))]
        print("| read | rows/s | of the floor | 2 workers / 0 |\n|---|---|---|---|")
        for name, sec in best.items():
            ratio = ""
            if name.endswith("2 workers"):
                zero = name.replace("2 workers", "0 workers").replace(", file_system sharing", "")
                ratio = f"{best[zero] / sec:.2f}x"
            print(f"| {name} | {rows / sec:,.0f} | {rows / sec / top:.2f} | {ratio} |")


if __name__ == "__main__":
    main()
