"""PyTorch datasets over occgen shard folders, for teams training their own models on them.

* :class:`ShardDataset` (map-style, random access) reads one Parquet row group at a time and
  keeps the last few in a small cache, so memory does not grow with the shards.
* :class:`RowGroupShuffleSampler` shuffles a :class:`ShardDataset` as DataLoader's
  ``shuffle=True`` does, but row group by row group (the row groups in random order, the rows
  within a window of a few groups in random order): every row group is read once an epoch.
* :class:`ShardIterableDataset` streams row groups (shards split among DataLoader workers and
  processes), shuffled through a buffer when ``shuffle_seed`` is given.
* :func:`collate` batches rows whose columns are nullable or vary in size (occluders, objects,
  ratios of ``none`` scenes): such columns stay lists, the rest are stacked as DataLoader does.

Image columns are decoded to ``torch.uint8`` tensors in (C, H, W) order (RGBA objects keep their
four channels), list columns become float tensors, labels and numbers stay Python scalars.  Pass
``columns`` to read only what you need, and ``transform`` to map each decoded row (a dict)::

    from torch.utils.data import DataLoader
    from occgen.formats.dataset import RowGroupShuffleSampler, ShardDataset

    pairs = ShardDataset("pairs/", columns=["image", "next_image", "ratio"],
                         where=lambda row: row["ratio"] is not None)
    loader = DataLoader(pairs, batch_size=64, sampler=RowGroupShuffleSampler(pairs, seed=0), num_workers=2)
"""

from __future__ import annotations

import bisect
from collections import OrderedDict
from typing import Callable, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from torch.utils.data import Dataset, IterableDataset, Sampler, default_collate

from .. import formats, storage
from ..core import imageio
from ..core.errors import InputError
from . import schema as schemas


def _decoder(table: str, columns: list[str], stored: pa.Schema) -> Callable[[dict], dict]:
    """Each row's images decoded to (C, H, W) uint8 tensors, and its numbers in the types the shards
    store them in (``stored``: a float32 ratio stays float32, an int32 index int32, a float16 map
    float16), so that a DataLoader's batches have them too; a null stays None."""
    types = {c["name"]: c["type"] for c in schemas.load(table).columns}
    image_cols = [c for c in columns if types.get(c) == "image"]
    numbers, lists = {}, {}
    for c in columns:
        kind = stored.field(c).type if c in stored.names else None
        if kind is not None and (pa.types.is_integer(kind) or pa.types.is_floating(kind)):
            numbers[c] = np.dtype(kind.to_pandas_dtype()).type
        elif kind is not None and pa.types.is_list(kind) and (pa.types.is_integer(kind.value_type)
                                                              or pa.types.is_floating(kind.value_type)):
            lists[c] = np.dtype(kind.value_type.to_pandas_dtype())

    def decode(row: dict) -> dict:
        for c in image_cols:
            cell = row[c]
            if cell is not None and cell.get("bytes") is not None:
                pixels = imageio.decode_any(cell["bytes"])
                if pixels.ndim == 2:
                    pixels = pixels[:, :, None]
                row[c] = torch.from_numpy(np.ascontiguousarray(pixels.transpose(2, 0, 1)))
        for c, cast in numbers.items():
            if row[c] is not None:
                row[c] = cast(row[c])
        for c, dtype in lists.items():
            if row[c] is not None:
                row[c] = torch.from_numpy(np.asarray(row[c], dtype))
        return row

    return decode


class _Folder:
    """A shard folder's shards and, for each, the row counts of its row groups."""

    def __init__(self, folder: str, columns: list[str] | None):
        manifest = formats.read_manifest(folder)
        self.table = manifest["table"]
        tschema = formats.table_schema(manifest, folder)
        names = tschema.names
        self.columns = list(columns) if columns else names
        unknown = [c for c in self.columns if c not in names]
        if unknown:
            raise InputError(f"{folder} (table {self.table}) has no column(s) {unknown}; it has {names}")
        entries = formats.shard_entries(folder, manifest)
        self.paths = [str(e["path"]) for e in entries]
        self.groups: list[tuple[int, int]] = []  # (shard, row group) in file order
        self.group_rows: list[int] = []
        self.stored = tschema.arrow_schema()  # the types the shards hold: the first shard's, below
        for s, e in enumerate(entries):
            meta = formats.shard_metadata(e)
            held = meta.schema.to_arrow_schema()
            why = tschema.mismatch(held)
            if why:  # a shard of another table under this folder's manifest
                raise storage.NotReadable(f"{e['path']}: not a {self.table} shard ({why[:160]})")
            if s == 0:
                self.stored = held
            for g in range(meta.num_row_groups):
                self.groups.append((s, g))
                self.group_rows.append(meta.row_group(g).num_rows)
        self.rows = [0] * len(self.paths)
        for (s, _), n in zip(self.groups, self.group_rows):
            self.rows[s] += n
        self._files: dict[int, pq.ParquetFile] = {}

    def read_group(self, k: int) -> list[dict]:
        """The undecoded rows of row group ``k`` (in :attr:`groups` order)."""
        return self.read_group_table(k).to_pylist()

    def read_group_table(self, k: int):
        """Row group ``k`` (in :attr:`groups` order) as an Arrow table."""
        s, g = self.groups[k]
        if s not in self._files:
            if len(self._files) >= 4:
                self._files.pop(next(iter(self._files)))
            self._files[s] = pq.ParquetFile(storage.random_access(self.paths[s]))
        with formats.shard_errors(self.paths[s]):
            return self._files[s].read_row_group(g, columns=self.columns)

    def __getstate__(self):  # open files stay with the process that opened them
        return dict(self.__dict__, _files={})


class ShardDataset(Dataset):
    """Random access to the rows of a shard folder (a ``torch.utils.data.Dataset``).

    Rows are read a row group at a time; the last ``cache_groups`` row groups read are kept, so a
    row group is read once when its rows are asked for close together (sequentially, or through
    :class:`RowGroupShuffleSampler`).  ``where(row) -> bool``, if given, keeps only the matching
    rows; it is evaluated once, on the undecoded rows, when the dataset is built.
    """

    def __init__(self, folder: str, columns: list[str] | None = None, transform: Callable | None = None,
                 where: Callable[[dict], bool] | None = None, cache_groups: int = 8):
        self._folder = _Folder(folder, columns)
        self.columns = self._folder.columns
        self.transform = transform
        self.cache_groups = cache_groups
        self._decode = _decoder(self._folder.table, self.columns, self._folder.stored)
        self._cache: OrderedDict[int, list] = OrderedDict()
        starts = np.cumsum([0] + self._folder.group_rows)
        if where is None:
            self._index = None
            self._starts = starts
        else:
            keep = []
            for k in range(len(self._folder.groups)):
                keep += [(k, j) for j, r in enumerate(self._folder.read_group(k)) if where(r)]
            self._index = keep

    def __len__(self) -> int:
        return len(self._index) if self._index is not None else int(self._starts[-1])

    def locate(self, i: int) -> tuple[int, int]:
        """(row group, row within it) of item ``i``."""
        if self._index is not None:
            return self._index[i]
        k = bisect.bisect_right(self._starts, i) - 1
        return k, i - int(self._starts[k])

    def _row(self, k: int, j: int) -> dict:
        """Row ``j`` of row group ``k``, undecoded.  A group read for one row converts that row
        alone to Python; once a second row of it is asked for, the whole group is converted."""
        entry = self._cache.get(k)
        if entry is None:
            entry = self._cache[k] = [self._folder.read_group_table(k), None]
            if len(self._cache) > self.cache_groups:
                self._cache.popitem(last=False)
            return entry[0].slice(j, 1).to_pylist()[0]
        self._cache.move_to_end(k)
        if entry[1] is None:
            entry[1] = entry[0].to_pylist()
        return dict(entry[1][j])

    def __getitem__(self, i: int) -> dict:
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(i)
        k, j = self.locate(i)
        row = self._decode(self._row(k, j))
        return self.transform(row) if self.transform else row


class RowGroupShuffleSampler(Sampler[int]):
    """A shuffled order of a :class:`ShardDataset` that reads each row group once an epoch.

    The row groups come in random order; the rows of each window of ``window`` consecutive (in
    that order) row groups are shuffled together.  With ``window`` no larger than the dataset's
    ``cache_groups``, every row group is read once.  Call :meth:`set_epoch` for a new order.
    """

    def __init__(self, dataset: ShardDataset, seed: int = 0, window: int = 4):
        if window > dataset.cache_groups:
            raise InputError(f"window {window} is larger than the dataset's cache of {dataset.cache_groups} groups")
        self.dataset, self.seed, self.window, self.epoch = dataset, seed, window, 0
        by_group: dict[int, list[int]] = {}
        for i in range(len(dataset)):
            by_group.setdefault(dataset.locate(i)[0], []).append(i)
        self._by_group = [np.asarray(v, dtype=np.int64) for _, v in sorted(by_group.items())]

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.dataset)

    def __iter__(self) -> Iterator[int]:
        rng = np.random.default_rng([self.seed, self.epoch])
        order = rng.permutation(len(self._by_group))
        for start in range(0, len(order), self.window):
            items = np.concatenate([self._by_group[g] for g in order[start:start + self.window]])
            yield from (int(i) for i in items[rng.permutation(len(items))])


class ShardIterableDataset(IterableDataset):
    """Streams the rows of a shard folder a row group at a time (a ``torch.utils.data.IterableDataset``).

    Shards are divided among DataLoader workers (and, with ``rank``/``world_size``, among
    processes).  ``shuffle_seed`` shuffles the order of the row groups and passes the rows through
    a shuffle buffer of ``buffer_rows`` rows; call :meth:`set_epoch` for a new order.  ``where(row)``
    keeps only the matching rows (evaluated on the undecoded row).
    """

    def __init__(self, folder: str, columns: list[str] | None = None, transform: Callable | None = None,
                 shuffle_seed: int | None = None, rank: int = 0, world_size: int = 1, buffer_rows: int = 1024,
                 where: Callable[[dict], bool] | None = None):
        self.where = where
        self._folder = _Folder(folder, columns)
        self.columns = self._folder.columns
        self.transform = transform
        self.shuffle_seed = shuffle_seed
        self.rank, self.world_size = rank, world_size
        self.buffer_rows = buffer_rows
        self._decode = _decoder(self._folder.table, self.columns, self._folder.stored)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Use a different shuffle for each epoch."""
        self.epoch = epoch

    def __len__(self) -> int:
        """Rows of this process's shards (before ``where``)."""
        return sum(self._folder.rows[s] for s in self._my_shards())

    def _my_shards(self, worker: int = 0, workers: int = 1) -> list[int]:
        order = list(range(len(self._folder.paths)))
        if self.shuffle_seed is not None:
            order = [int(s) for s in np.random.default_rng([self.shuffle_seed, self.epoch]).permutation(len(order))]
        return order[self.rank * workers + worker::self.world_size * workers]

    def _rows(self, worker: int, workers: int) -> Iterator[dict]:
        shards = set(self._my_shards(worker, workers))
        groups = [k for k, (s, _) in enumerate(self._folder.groups) if s in shards]
        if self.shuffle_seed is None:
            for k in groups:
                yield from self._folder.read_group(k)
            return
        rng = np.random.default_rng([self.shuffle_seed, self.epoch, self.rank * workers + worker])
        buffer: list[dict] = []
        for k in rng.permutation(groups) if groups else []:
            for row in self._folder.read_group(int(k)):
                if len(buffer) < self.buffer_rows:
                    buffer.append(row)
                    continue
                j = int(rng.integers(len(buffer)))
                buffer[j], row = row, buffer[j]
                yield row
        for j in rng.permutation(len(buffer)):
            yield buffer[j]

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        worker, workers = (info.id, info.num_workers) if info else (0, 1)
        for row in self._rows(worker, workers):
            if self.where is not None and not self.where(row):
                continue
            row = self._decode(row)
            yield self.transform(row) if self.transform else row


def collate(rows: list[dict]) -> dict:
    """Batch decoded rows: a column whose values are all present and of one shape is stacked as
    DataLoader's default does; a column with a ``None`` or with values of different shapes
    (occluders, RGBA objects, the ratio of a ``none`` scene) stays a list of its values."""
    if not rows or not all(isinstance(r, dict) for r in rows):
        raise InputError("collate takes a non-empty list of rows (dicts), as a ShardDataset gives them")
    names = list(rows[0])
    for k, r in enumerate(rows):
        if set(r) != set(names):
            odd = sorted(set(r) ^ set(names))
            raise InputError(f"collate: row {k} has other columns than row 0 ({', '.join(map(str, odd[:5]))}); "
                             "rows of one batch come from one folder with the same columns")
    out = {}
    for name in names:
        values = [r[name] for r in rows]
        if any(v is None for v in values) or (
                isinstance(values[0], torch.Tensor) and any(v.shape != values[0].shape for v in values)):
            out[name] = values
        else:
            out[name] = default_collate(values)
    return out
