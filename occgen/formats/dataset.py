"""PyTorch datasets over occgen shard folders, for teams training their own models on them.

* :class:`ShardDataset` (map-style, random access) reads one Parquet row group at a time and
  keeps the last few in a small cache, so memory does not grow with the shards.
* :class:`RowGroupShuffleSampler` shuffles a :class:`ShardDataset` as DataLoader's
  ``shuffle=True`` does, but row group by row group (the row groups in random order, the rows
  within a window of a few groups in random order): every row group is read once an epoch.  With
  ``rank`` and ``world_size`` it is also what ``DistributedSampler`` is for DDP.
* :class:`ShardIterableDataset` streams row groups, shuffled through a buffer when
  ``shuffle_seed`` is given, its rows split among processes (``rank``, ``world_size``) and their
  DataLoader workers.

Under DDP every rank gets the same number of rows an epoch, whatever the folder's shards and row
groups: an epoch's rows (in the same shuffled order on every rank) are cut into ``world_size``
equal runs of consecutive rows, one a rank, and a rank's run into near-equal runs, one a worker.
As with ``DistributedSampler``, ``drop_last=False`` (the default) pads the last runs with rows from
the start of the epoch, so a few rows are seen twice; ``drop_last=True`` drops the last
``rows % world_size`` rows instead.  :meth:`set_epoch` reshuffles, the same on every rank.

``where`` keeps only some rows.  It is evaluated once, when the dataset is built, and reads only
the columns it names (never the images):

* ``where="trials"``: the rows that have a trial (pairs whose ``label`` is a move; a ``none``
  pair has no trial, and its trial columns are null: ``None`` in a row);
* a pyarrow expression, e.g. ``pc.field("occlusion") > 0.3``, evaluated by Arrow on those columns;
* a Python function of a row (a dict of the non-image columns), for what an expression cannot say.
* :class:`LanceExportDataset` (map-style) gives the rows of a Lance export, decoded the same
  way, a DataLoader batch in one Lance ``take``.
* :func:`collate` batches rows whose columns are nullable or vary in size (occluders, objects,
  ratios of ``none`` scenes): such columns stay lists, the rest are stacked as DataLoader does.

Image columns are decoded to ``torch.uint8`` tensors in (C, H, W) order (RGBA objects keep their
four channels), list columns become float tensors, labels and numbers stay Python scalars.  Pass
``columns`` to read only what you need, and ``transform`` to map each decoded row (a dict)::

    from torch.utils.data import DataLoader
    from occgen.formats.dataset import RowGroupShuffleSampler, ShardDataset

    pairs = ShardDataset("pairs/", columns=["image", "next_image", "ratio"], where="trials")
    loader = DataLoader(pairs, batch_size=64, sampler=RowGroupShuffleSampler(pairs, seed=0), num_workers=2)
"""

from __future__ import annotations

import json
import os
import re
from collections import OrderedDict
from typing import Callable, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch
from torch.utils.data import Dataset, IterableDataset, Sampler, default_collate

from .. import formats, storage
from ..core import imageio
from ..core.errors import InputError
from . import lance as lance_format


def _is_image(kind: pa.DataType) -> bool:
    """Whether a stored column type is an image cell: the struct of ``bytes`` and ``path``."""
    return pa.types.is_struct(kind) and {kind.field(i).name for i in range(kind.num_fields)} == {"bytes", "path"}


class _Decoder:
    """Each row's images decoded to (C, H, W) uint8 tensors, and its numbers in the types the shards
    store them in (``stored``: a float32 ratio stays float32, an int32 index int32, a float16 map
    float16), so that a DataLoader's batches have them too; a null stays None.  (A class, not a
    closure: a DataLoader's spawned workers receive it pickled.)"""

    def __init__(self, columns: list[str], stored: pa.Schema):
        self.images = [c for c in columns if c in stored.names and _is_image(stored.field(c).type)]
        self.numbers, self.lists = {}, {}
        for c in columns:
            kind = stored.field(c).type if c in stored.names else None
            if kind is not None and (pa.types.is_integer(kind) or pa.types.is_floating(kind)):
                self.numbers[c] = np.dtype(kind.to_pandas_dtype())
            elif kind is not None and pa.types.is_list(kind) and (pa.types.is_integer(kind.value_type)
                                                                  or pa.types.is_floating(kind.value_type)):
                self.lists[c] = np.dtype(kind.value_type.to_pandas_dtype())

    def __call__(self, row: dict) -> dict:
        for c in self.images:
            cell = row[c]
            if cell is not None and cell.get("bytes") is not None:
                pixels = imageio.decode_any(cell["bytes"])
                if pixels.ndim == 2:
                    pixels = pixels[:, :, None]
                row[c] = torch.from_numpy(np.ascontiguousarray(pixels.transpose(2, 0, 1)))
        for c, dtype in self.numbers.items():
            if row[c] is not None:
                row[c] = dtype.type(row[c])
        for c, dtype in self.lists.items():
            if row[c] is not None:
                row[c] = torch.from_numpy(np.asarray(row[c], dtype))
        return row


#: the filters a word names, by table (``where="trials"``)
WORDS = {"pairs": {"trials": pc.field("trial_index").is_valid()}}


class _Folder:
    """A shard folder's shards and, for each, the row counts of its row groups."""

    def __init__(self, folder: str, columns: list[str] | None):
        manifest = formats.read_manifest(folder)
        self.folder = folder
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
        self.plain = [c for c in names if not _is_image(self.stored.field(c).type)]  # what a filter may read
        self._files: dict[int, pq.ParquetFile] = {}

    def read_group(self, k: int) -> list[dict]:
        """The undecoded rows of row group ``k`` (in :attr:`groups` order)."""
        return self.read_group_table(k).to_pylist()

    def read_group_table(self, k: int, columns: list[str] | None = None):
        """Row group ``k`` (in :attr:`groups` order) as an Arrow table."""
        s, g = self.groups[k]
        if s not in self._files:
            if len(self._files) >= 4:
                self._files.pop(next(iter(self._files)))
            self._files[s] = pq.ParquetFile(storage.random_access(self.paths[s]))
        with formats.shard_errors(self.paths[s]):
            return self._files[s].read_row_group(g, columns=self.columns if columns is None else columns)

    def select(self, where) -> tuple[np.ndarray, np.ndarray]:
        """The (row group, row within it) of each row ``where`` keeps, in file order: every row
        for None.  A filter reads only the columns it names, a row group at a time."""
        if where is None:
            group = np.repeat(np.arange(len(self.group_rows), dtype=np.int64), self.group_rows)
            row = np.concatenate([np.arange(n, dtype=np.int64) for n in self.group_rows] or [np.zeros(0, np.int64)])
            return group, row
        test, columns = row_filter(where, self.table, self.plain)
        groups, rows = [], []
        for k in range(len(self.groups)):
            keep = test(self.read_group_table(k, columns))
            at = np.flatnonzero(keep)
            groups.append(np.full(len(at), k, dtype=np.int64))
            rows.append(at.astype(np.int64))
        if not groups:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        return np.concatenate(groups), np.concatenate(rows)

    def __getstate__(self):  # open files stay with the process that opened them
        return dict(self.__dict__, _files={})


def row_filter(where, table: str, plain: list[str]) -> tuple[Callable[[pa.Table], np.ndarray], list[str]]:
    """``where`` (a word, a pyarrow expression or a function of a row) as a test of a table of
    rows (a boolean array), and which of the ``plain`` (non-image) columns it reads."""
    if isinstance(where, str):
        words = WORDS.get(table, {})
        if where not in words:
            known = f"its words are {', '.join(sorted(words))}" if words else "it has no such words"
            raise InputError(f"where={where!r}: not a filter of {table} folders ({known}); "
                             "pass a pyarrow expression or a function of a row instead")
        where = words[where]
    if isinstance(where, pc.Expression):
        text = str(where)
        columns = [c for c in plain if _names(text, c)] or plain[:1]

        def test(rows: pa.Table) -> np.ndarray:
            try:
                mask = rows.append_column("__occgen_row", pa.array(np.arange(rows.num_rows))).filter(where)
            except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError) as e:
                why = str(e).splitlines()[0].split(" in ")[0]
                raise InputError(f"where={text}: {why} (a filter may name the columns {', '.join(plain)}: "
                                 "not the images)") from None
            keep = np.zeros(rows.num_rows, dtype=bool)
            keep[mask.column("__occgen_row").to_numpy()] = True
            return keep

        return test, columns
    if callable(where):
        return (lambda rows: np.fromiter((bool(where(r)) for r in rows.to_pylist()), dtype=bool,
                                         count=rows.num_rows)), plain
    raise InputError(f"where must be a word ({', '.join(WORDS.get(table, {})) or 'none for this table'}), "
                     f"a pyarrow expression or a function of a row, not {type(where).__name__}")


def _names(text: str, column: str) -> bool:
    """Whether an expression's text names ``column`` (as a whole word)."""
    return re.search(rf"(?<![A-Za-z0-9_]){re.escape(column)}(?![A-Za-z0-9_])", text) is not None


def _check_split(rank: int, world_size: int) -> None:
    if not isinstance(world_size, int) or isinstance(world_size, bool) or world_size < 1:
        raise InputError(f"world_size must be a whole number of processes, 1 or more, not {world_size!r}")
    if not isinstance(rank, int) or isinstance(rank, bool) or not 0 <= rank < world_size:
        raise InputError(f"rank must be one of 0 to {world_size - 1} (world_size {world_size}), not {rank!r}")


def rank_share(order: np.ndarray, rank: int, world_size: int, drop_last: bool) -> np.ndarray:
    """The rank's run of an epoch's ``order``: the ``rank``-th of ``world_size`` equal runs of
    consecutive items.  Without ``drop_last`` the order is first padded, cyclically from its start,
    to a multiple of ``world_size`` (as ``DistributedSampler`` pads); with it, the remainder is
    dropped.  Every rank gets the same number of items."""
    n = len(order)
    per = n // world_size if drop_last else -(-n // world_size)
    if not drop_last and per * world_size > n and n:
        order = np.resize(order, per * world_size)
    return order[rank * per:(rank + 1) * per]


def _epoch_order(group: np.ndarray, row: np.ndarray, seed: int | None, epoch: int) -> np.ndarray:
    """The kept rows' positions in an epoch's order: by row group (shuffled by ``seed`` and
    ``epoch`` when a seed is given, the same on every rank), file order within a group."""
    if seed is None or not len(group):
        return np.arange(len(group))
    place = np.empty(int(group.max()) + 1, dtype=np.int64)
    place[np.random.default_rng([seed, epoch]).permutation(len(place))] = np.arange(len(place))
    return np.lexsort((row, place[group]))


class ShardDataset(Dataset):
    """Random access to the rows of a shard folder (a ``torch.utils.data.Dataset``).

    Rows are read a row group at a time; the last ``cache_groups`` row groups read are kept, so a
    row group is read once when its rows are asked for close together (sequentially, or through
    :class:`RowGroupShuffleSampler`).  ``where`` (a word, a pyarrow expression or a function of a
    row: see the module) keeps only the matching rows; it is evaluated once, when the dataset is
    built, on the columns it names.
    """

    def __init__(self, folder: str, columns: list[str] | None = None, transform: Callable | None = None,
                 where=None, cache_groups: int = 8):
        self._folder = _Folder(folder, columns)
        self.columns = self._folder.columns
        self.transform = transform
        self.cache_groups = cache_groups
        self._decode = _Decoder(self.columns, self._folder.stored)
        self._cache: OrderedDict[int, list] = OrderedDict()
        self._group, self._row = self._folder.select(where)

    def __len__(self) -> int:
        return len(self._group)

    def locate(self, i: int) -> tuple[int, int]:
        """(row group, row within it) of item ``i``."""
        return int(self._group[i]), int(self._row[i])

    def _row_of(self, k: int, j: int) -> dict:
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
        row = self._decode(self._row_of(k, j))
        return self.transform(row) if self.transform else row


class RowGroupShuffleSampler(Sampler[int]):
    """A shuffled order of a :class:`ShardDataset` that reads each row group once an epoch.

    The row groups come in random order; the rows of each window of ``window`` consecutive (in
    that order) row groups are shuffled together.  With ``window`` no larger than the dataset's
    ``cache_groups``, every row group is read once.  Call :meth:`set_epoch` for a new order.

    Under DDP, give each process its ``rank`` and the ``world_size`` (in place of
    ``DistributedSampler``, which would make every read a random one): each rank gets an equal
    run of the epoch's order, padded (or, with ``drop_last``, cut) as ``DistributedSampler`` does.
    """

    def __init__(self, dataset: ShardDataset, seed: int = 0, window: int = 4, rank: int = 0, world_size: int = 1,
                 drop_last: bool = False):
        if window > dataset.cache_groups:
            raise InputError(f"window {window} is larger than the dataset's cache of {dataset.cache_groups} groups")
        _check_split(rank, world_size)
        self.dataset, self.seed, self.window, self.epoch = dataset, seed, window, 0
        self.rank, self.world_size, self.drop_last = rank, world_size, drop_last

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        n = len(self.dataset)
        return n // self.world_size if self.drop_last else -(-n // self.world_size)

    def __iter__(self) -> Iterator[int]:
        group, row = self.dataset._group, self.dataset._row
        mine = rank_share(_epoch_order(group, row, self.seed, self.epoch), self.rank, self.world_size,
                          self.drop_last)
        rng = np.random.default_rng([self.seed, self.epoch, self.rank])
        # windows of `window` consecutive row groups of this rank's run, each shuffled
        change = np.flatnonzero(np.diff(group[mine])) + 1
        starts = np.concatenate([[0], change[self.window - 1::self.window], [len(mine)]]) if len(mine) else []
        for a, b in zip(starts[:-1], starts[1:]):
            yield from (int(i) for i in mine[a:b][rng.permutation(b - a)])


class ShardIterableDataset(IterableDataset):
    """Streams the rows of a shard folder a row group at a time (a ``torch.utils.data.IterableDataset``).

    An epoch's rows are divided among processes (``rank``/``world_size``: equal runs, padded or,
    with ``drop_last``, cut as ``DistributedSampler`` does) and, within a process, among its
    DataLoader workers.  ``shuffle_seed`` shuffles the order of the row groups (the same on every
    rank) and passes each worker's rows through a shuffle buffer of ``buffer_rows`` rows; call
    :meth:`set_epoch` for a new order.  ``where`` keeps only the matching rows (see the module).
    """

    def __init__(self, folder: str, columns: list[str] | None = None, transform: Callable | None = None,
                 shuffle_seed: int | None = None, rank: int = 0, world_size: int = 1, buffer_rows: int = 1024,
                 where=None, drop_last: bool = False):
        _check_split(rank, world_size)
        self._folder = _Folder(folder, columns)
        self.columns = self._folder.columns
        self.transform = transform
        self.shuffle_seed = shuffle_seed
        self.rank, self.world_size, self.drop_last = rank, world_size, drop_last
        self.buffer_rows = buffer_rows
        self._decode = _Decoder(self.columns, self._folder.stored)
        self._group, self._row = self._folder.select(where)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Use a different shuffle for each epoch (the same on every rank)."""
        self.epoch = epoch

    def __len__(self) -> int:
        """Rows this process yields an epoch (all its workers together)."""
        n = len(self._group)
        return n // self.world_size if self.drop_last else -(-n // self.world_size)

    def positions(self, worker: int = 0, workers: int = 1) -> np.ndarray:
        """The kept rows (their places in the folder's order) that ``worker`` of ``workers`` of this
        rank reads this epoch, before the shuffle buffer."""
        mine = rank_share(_epoch_order(self._group, self._row, self.shuffle_seed, self.epoch), self.rank,
                          self.world_size, self.drop_last)
        return np.array_split(mine, workers)[worker]

    def _rows(self, worker: int, workers: int) -> Iterator[dict]:
        mine = self.positions(worker, workers)
        group, row = self._group[mine], self._row[mine]
        bounds = np.concatenate([[0], np.flatnonzero(np.diff(group)) + 1, [len(mine)]]) if len(mine) else []
        rows = (r for a, b in zip(bounds[:-1], bounds[1:])
                for r in self._folder.read_group_table(int(group[a])).take(pa.array(row[a:b])).to_pylist())
        if self.shuffle_seed is None:
            yield from rows
            return
        rng = np.random.default_rng([self.shuffle_seed, self.epoch, self.rank, worker])
        buffer: list[dict] = []
        for r in rows:
            if len(buffer) < self.buffer_rows:
                buffer.append(r)
                continue
            j = int(rng.integers(len(buffer)))
            buffer[j], r = r, buffer[j]
            yield r
        for j in rng.permutation(len(buffer)):
            yield buffer[j]

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        worker, workers = (info.id, info.num_workers) if info else (0, 1)
        for row in self._rows(worker, workers):
            row = self._decode(row)
            yield self.transform(row) if self.transform else row


class LanceExportDataset(Dataset):
    """Random access to the rows of a Lance export (``occgen export --format lance``), decoded as
    :class:`ShardDataset` decodes them (a ``torch.utils.data.Dataset``, the ``lance`` extra).

    A DataLoader asks for a batch's rows in one call (``__getitems__``), which is one Lance
    ``take``: random batches read at nearly the speed of a scan.  With ``rank`` and
    ``world_size`` the dataset holds only its rank's equal run of the (filtered) rows, padded or
    cut as ``DistributedSampler`` does; shuffle within it with the DataLoader's ``shuffle=True``.
    ``where`` is as for :class:`ShardDataset` (see the module), evaluated once on the columns it
    names.  Integers stay integers and nulls ``None`` (Lance's own torch reader gives a column
    with a null as float64 with NaN).  Lance is not safe to fork: give a DataLoader with workers
    ``multiprocessing_context="spawn"`` (or ``"forkserver"``).
    """

    def __init__(self, path: str, columns: list[str] | None = None, transform: Callable | None = None,
                 where=None, rank: int = 0, world_size: int = 1, drop_last: bool = False):
        _check_split(rank, world_size)
        self.path = str(path)
        self._lance = lance_format.library()
        ds = self._dataset()
        stored = ds.schema
        self.columns = list(columns) if columns else stored.names
        unknown = [c for c in self.columns if c not in stored.names]
        if unknown:
            raise InputError(f"{path} has no column(s) {unknown}; it has {stored.names}")
        plain = [c for c in stored.names if not _is_image(stored.field(c).type)]
        kept = np.arange(ds.count_rows(), dtype=np.int64)
        if where is not None:
            test, needed = row_filter(where, self._table(), plain)
            keep = [test(pa.Table.from_batches([b])) for b in ds.to_batches(columns=needed)]
            kept = kept[np.concatenate(keep)] if keep else kept[:0]
        self._rows = rank_share(kept, rank, world_size, drop_last)
        self.transform = transform
        self._decode = _Decoder(self.columns, stored)

    def _table(self) -> str:
        """The table the export was made from, read from its ``_export.json``."""
        try:
            return str(json.loads(storage.folder(self.path).read("_export.json", "manifest"))["table"])
        except (OSError, ValueError, KeyError, TypeError, storage.StorageError):
            return ""

    def _dataset(self):
        if getattr(self, "_ds", None) is None or self._pid != os.getpid():  # a loader worker opens its own
            try:
                self._ds, self._pid = self._lance.dataset(self.path), os.getpid()
            except (OSError, ValueError) as e:
                raise InputError(f"{self.path}: not a Lance dataset ({str(e).splitlines()[0][:200]})") from None
        return self._ds

    def __getstate__(self):  # each loader worker opens the dataset itself
        return dict(self.__dict__, _ds=None, _lance=None)

    def __setstate__(self, state):
        self.__dict__.update(state, _lance=lance_format.library())

    def __len__(self) -> int:
        return len(self._rows)

    def __getitems__(self, items: list[int]) -> list[dict]:
        at = []
        for i in items:
            i = int(i) + (len(self) if int(i) < 0 else 0)
            if not 0 <= i < len(self):
                raise IndexError(i)
            at.append(i)
        offsets = self._rows[at]
        order = np.argsort(offsets, kind="stable")  # one take, in storage order, given back as asked
        table = self._dataset().take(offsets[order], columns=self.columns)
        rows: list = [None] * len(at)
        for k, row in zip(order, table.to_pylist()):
            row = self._decode(row)
            rows[k] = self.transform(row) if self.transform else row
        return rows

    def __getitem__(self, i: int) -> dict:
        return self.__getitems__([i])[0]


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
