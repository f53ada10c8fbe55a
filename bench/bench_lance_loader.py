"""Random access to a Lance export through ``occgen.LanceExportDataset``, against a scan of it.

    python bench/bench_lance_loader.py [--num 2000] [--rounds 3]

Composes ``--num`` scenes from the shipped sample, renders their pairs (3 trials each), exports
them with ``occgen export --format lance``, then reads x_t, x_t+1 and the ratio of every row, each
row's two JPEGs decoded to (C, H, W) uint8 tensors the same way, batch 64, no loader workers, in one
run (best of ``--rounds`` interleaved rounds):

* scan: Lance's own sequential scan (``to_batches``), each row decoded: the floor;
* sequential: ``LanceExportDataset`` through a DataLoader with ``shuffle=False``;
* random: the same with ``shuffle=True`` (each batch one ``take`` of 64 rows from anywhere);
* random, one take a row: ``dataset[i]`` in a random order, without the batched take.

Each figure is rows per second with its ratio to the scan.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.bench_dataloader import COLUMNS, make_pairs  # noqa: E402
from bench.timing import interleaved_best, rates_table, rows_and_rounds, scratch  # noqa: E402
from occgen.models.device import cpu_description  # noqa: E402


def main() -> None:
    args = rows_and_rounds(__doc__)

    import lance
    import numpy as np
    import pyarrow as pa
    import torch
    from torch.utils.data import DataLoader

    from occgen.formats.dataset import LanceExportDataset, _Decoder
    from occgen.stages.export import export

    torch.set_num_threads(1)
    with scratch("lance") as tmp:
        pairs = make_pairs(tmp, args.num)
        export(str(pairs), str(tmp / "lance"), format="lance")
        path = str(tmp / "lance")
        data = LanceExportDataset(path, columns=COLUMNS)
        decode = _Decoder(COLUMNS, lance.dataset(path).schema)
        rows = len(data)

        def scan():
            n = 0
            for batch in lance.dataset(path).to_batches(columns=COLUMNS, batch_size=64):
                for row in pa.Table.from_batches([batch]).to_pylist():
                    decode(row)
                    n += 1
            return n

        def loader(shuffle):
            def read():
                return sum(len(b["ratio"]) for b in DataLoader(
                    data, batch_size=64, shuffle=shuffle, generator=torch.Generator().manual_seed(0),
                    collate_fn=lambda batch: {"ratio": [r["ratio"] for r in batch]}))
            return read

        def one_take_a_row():
            order = np.random.default_rng(0).permutation(rows)
            return sum(1 for i in order if data[int(i)] is not None)

        ways = {"scan (Lance to_batches, each row decoded)": scan, "sequential (shuffle=False)": loader(False),
                "random (shuffle=True, one take a batch)": loader(True), "random, one take a row": one_take_a_row}
        best = interleaved_best(ways, args.rounds, rows)
        print(f"CPU: {cpu_description()}; {rows} pairs rows (x_t, x_t+1, ratio), batch 64, 0 loader workers")
        print("\n".join(rates_table(best, rows, "of the scan")))


if __name__ == "__main__":
    main()
