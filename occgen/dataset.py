"""PyTorch datasets over occgen shard folders, for teams training their own models on them.

:class:`ShardDataset` (map-style, random access) and :class:`ShardIterableDataset` (streams
whole shards; shards are split among DataLoader workers) read any occgen output folder.  Image
columns are decoded to ``torch.uint8`` tensors in (C, H, W) order (RGBA objects keep their four
channels), list columns become float tensors, labels and numbers stay Python scalars.  Pass
``columns`` to read only what you need, and ``transform`` to map each decoded row (a dict)::

    from torch.utils.data import DataLoader
    from occgen.dataset import ShardDataset

    pairs = ShardDataset("pairs/", columns=["image", "next_image", "ratio"],
                         where=lambda row: row["ratio"] is not None)
    loader = DataLoader(pairs, batch_size=64, shuffle=True, num_workers=2)
"""

from __future__ import annotations

import bisect
from typing import Callable

import numpy as np
import pyarrow.parquet as pq
import torch
from torch.utils.data import Dataset, IterableDataset

from . import imageio, schema as schemas, store


def _decoder(table: str, columns: list[str]) -> Callable[[dict], dict]:
    types = {c["name"]: c["type"] for c in schemas.load(table).columns}
    image_cols = [c for c in columns if types.get(c) == "image"]
    list_cols = [c for c in columns if types.get(c, "").startswith("list<")]

    def decode(row: dict) -> dict:
        for c in image_cols:
            cell = row[c]
            if cell is not None and cell.get("bytes") is not None:
                pixels = imageio.decode_any(cell["bytes"])
                if pixels.ndim == 2:
                    pixels = pixels[:, :, None]
                row[c] = torch.from_numpy(np.ascontiguousarray(pixels.transpose(2, 0, 1)))
        for c in list_cols:
            if row[c] is not None:
                row[c] = torch.tensor(row[c], dtype=torch.float32)
        return row

    return decode


class _Folder:
    def __init__(self, folder: str, columns: list[str] | None):
        manifest = store.read_manifest(folder)
        self.table = manifest["table"]
        names = schemas.load(self.table).names
        self.columns = list(columns) if columns else names
        unknown = [c for c in self.columns if c not in names]
        if unknown:
            raise ValueError(f"{folder} (table {self.table}) has no column(s) {unknown}; it has {names}")
        self.paths = [str(p) for p in store.shard_paths(folder)]
        entries = sorted(manifest["shards"], key=lambda e: e["index"])
        self.rows = [e["rows"] for e in entries]


class ShardDataset(Dataset):
    """Random access to the rows of a shard folder (a ``torch.utils.data.Dataset``).

    ``where(row) -> bool``, if given, keeps only the matching rows; it is evaluated once, on the
    undecoded rows, when the dataset is built.
    """

    def __init__(self, folder: str, columns: list[str] | None = None, transform: Callable | None = None,
                 where: Callable[[dict], bool] | None = None):
        self._folder = _Folder(folder, columns)
        self.columns = self._folder.columns
        self.transform = transform
        self._decode = _decoder(self._folder.table, self.columns)
        self._cache: tuple[int, list] | None = None
        if where is None:
            self._index = None
            self._starts = np.cumsum([0] + self._folder.rows)
        else:
            keep = []
            for s, path in enumerate(self._folder.paths):
                rows = pq.read_table(path, columns=self.columns).to_pylist()
                keep += [(s, i) for i, r in enumerate(rows) if where(r)]
            self._index = keep

    def __len__(self) -> int:
        return len(self._index) if self._index is not None else int(self._starts[-1])

    def _locate(self, i: int) -> tuple[int, int]:
        if self._index is not None:
            return self._index[i]
        s = bisect.bisect_right(self._starts, i) - 1
        return s, i - int(self._starts[s])

    def __getitem__(self, i: int) -> dict:
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(i)
        s, j = self._locate(i)
        if self._cache is None or self._cache[0] != s:  # one shard's rows at a time
            self._cache = (s, pq.read_table(self._folder.paths[s], columns=self.columns).to_pylist())
        row = self._decode(dict(self._cache[1][j]))
        return self.transform(row) if self.transform else row


class ShardIterableDataset(IterableDataset):
    """Streams the rows of a shard folder, shard by shard (a ``torch.utils.data.IterableDataset``).

    Shards are divided among DataLoader workers (and, with ``rank``/``world_size``, among
    processes); ``shuffle_seed`` shuffles the shard order and the rows within each shard.
    """

    def __init__(self, folder: str, columns: list[str] | None = None, transform: Callable | None = None,
                 shuffle_seed: int | None = None, rank: int = 0, world_size: int = 1, batch_rows: int = 256):
        self._folder = _Folder(folder, columns)
        self.columns = self._folder.columns
        self.transform = transform
        self.shuffle_seed = shuffle_seed
        self.rank, self.world_size = rank, world_size
        self.batch_rows = batch_rows
        self._decode = _decoder(self._folder.table, self.columns)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Use a different shuffle for each epoch."""
        self.epoch = epoch

    def __len__(self) -> int:
        return sum(self._folder.rows[s] for s in self._my_shards())

    def _my_shards(self, worker: int = 0, workers: int = 1) -> list[int]:
        order = list(range(len(self._folder.paths)))
        if self.shuffle_seed is not None:
            order = list(np.random.default_rng([self.shuffle_seed, self.epoch]).permutation(len(order)))
        return order[self.rank * workers + worker::self.world_size * workers]

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        worker, workers = (info.id, info.num_workers) if info else (0, 1)
        for s in self._my_shards(worker, workers):
            pf = pq.ParquetFile(self._folder.paths[s])
            if self.shuffle_seed is None:
                batches = pf.iter_batches(batch_size=self.batch_rows, columns=self.columns)
                rows = (r for b in batches for r in b.to_pylist())
            else:
                rows = pf.read(columns=self.columns).to_pylist()
                rng = np.random.default_rng([self.shuffle_seed, self.epoch, int(s)])
                rows = [rows[k] for k in rng.permutation(len(rows))]
            for row in rows:
                row = self._decode(row)
                yield self.transform(row) if self.transform else row
