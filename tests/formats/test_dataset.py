"""The PyTorch datasets over shard folders (occgen/formats/dataset.py): decoding, stored types,
shuffles, filters, and the split of an epoch among DDP ranks and loader workers."""

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from conftest import compose_sample

torch = pytest.importorskip("torch")

import pyarrow.compute as pc  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402
from torch.utils.data import DataLoader  # noqa: E402

from occgen import formats  # noqa: E402
from occgen.core.errors import InputError  # noqa: E402
from occgen.formats.dataset import (  # noqa: E402
    RowGroupShuffleSampler,
    ShardDataset,
    ShardIterableDataset,
    collate,
)

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture()
def pairs(small_pairs):
    return small_pairs


@pytest.fixture(scope="module")
def one_shard_pairs(sample_objects, tmp_path_factory):
    """Pairs of 60 scenes in one shard: fewer rows than any DDP run has batches to spare."""
    from occgen.stages.render import RenderConfig, render

    root = tmp_path_factory.mktemp("one_shard")
    compose_sample(sample_objects, root / "scenes", num=60, seed=4, samples_per_shard=1000)
    render(RenderConfig(scenes=str(root / "scenes"), seed=4), str(root / "pairs"))
    return root / "pairs"


def _keys(rows):
    return [(int(r["sample_id"]), None if r["trial_index"] is None else int(r["trial_index"])) for r in rows]


def test_torch_datasets_over_shards(pairs):
    trials = ShardDataset(str(pairs), columns=["image", "next_image", "ratio", "label"],
                          where=lambda row: row["ratio"] is not None)
    n_trials = sum(r is not None for r in formats.read_table(pairs, ["ratio"]).column("ratio").to_pylist())
    assert len(trials) == n_trials
    batch = next(iter(DataLoader(trials, batch_size=8, shuffle=True, generator=torch.Generator().manual_seed(0))))
    assert batch["image"].shape == (8, 3, 112, 112) and batch["image"].dtype == torch.uint8
    assert bool(((batch["ratio"] > 0) & (batch["ratio"] <= 1)).all())
    stream = ShardIterableDataset(str(pairs), columns=["sample_id", "trial_index"], shuffle_seed=1)
    seen = [(int(r["sample_id"]), r["trial_index"]) for r in DataLoader(stream, batch_size=None, num_workers=2)]
    assert len(seen) == len(set(seen)) == formats.read_manifest(pairs)["rows"]
    with pytest.raises(ValueError, match="has no column"):
        ShardDataset(str(pairs), columns=["nope"])


def test_the_loaders_keep_each_columns_stored_type(pairs, small_features):
    """A float32 ratio comes out float32 (nn.Linear on it, mse_loss against it, no upcast), an int32
    index int32, a float16 map float16: the types the shards store, as every other reader gives them."""


    trials = ShardDataset(str(pairs), columns=["ratio", "trial_index", "label", "trial_distance"],
                          where=lambda row: row["ratio"] is not None)
    batch = next(iter(DataLoader(trials, batch_size=8)))
    assert batch["ratio"].dtype == torch.float32 and batch["trial_distance"].dtype == torch.float32
    assert batch["trial_index"].dtype == torch.int32 and batch["label"].dtype == torch.int64
    torch.nn.functional.mse_loss(torch.nn.Linear(1, 1)(batch["ratio"][:, None])[:, 0], batch["ratio"])
    stored = pq.read_schema(formats.shard_entries(small_features)[0]["path"])
    maps = ShardDataset(str(small_features), columns=["feature_map", "embedding"])
    row = maps[0]
    assert str(stored.field("feature_map").type.value_type) == "halffloat"  # embed's default map dtype
    assert row["feature_map"].dtype == torch.float16 and row["embedding"].dtype == torch.float32
    stream = next(iter(ShardIterableDataset(str(pairs), columns=["ratio", "trial_index"])))
    assert stream["ratio"] is None or isinstance(stream["ratio"], np.float32)


def test_row_group_shuffles_visit_every_row_once_and_read_each_group_once(pairs):
    data = ShardDataset(str(pairs), columns=["sample_id", "trial_index", "ratio", "next_image"], cache_groups=4)
    reads = []
    original = data._folder.read_group_table
    data._folder.read_group_table = lambda k: reads.append(k) or original(k)
    sampler = RowGroupShuffleSampler(data, seed=3, window=4)
    order = list(sampler)
    assert sorted(order) == list(range(len(data))) and order != list(range(len(data)))
    seen = [(int(r["sample_id"]), r["trial_index"]) for r in (data[i] for i in order)]
    assert len(set(seen)) == len(data) == formats.read_manifest(pairs)["rows"]
    assert sorted(reads) == list(range(len(data._folder.groups)))  # each row group read once
    sampler.set_epoch(1)
    assert list(sampler) != order

    # the shuffle buffer yields every kept row once, in an order that depends on seed and epoch
    keep = lambda r: r["ratio"] is not None  # noqa: E731
    stream = ShardIterableDataset(str(pairs), columns=["sample_id", "trial_index", "ratio"], shuffle_seed=5,
                                  buffer_rows=50, where=keep)
    first = [(int(r["sample_id"]), r["trial_index"]) for r in stream]
    expected = {(int(r["sample_id"]), r["trial_index"]) for r in formats.iter_rows(pairs, ["sample_id", "trial_index", "ratio"])
                if keep(r)}
    assert len(first) == len(set(first)) and set(first) == expected
    stream.set_epoch(1)
    assert [(int(r["sample_id"]), r["trial_index"]) for r in stream] != first

    # collate keeps nullable and variable-size columns as lists, stacks the rest
    scenes = ShardDataset(str(pairs.parent / "scenes"), columns=["sample_id", "occluder", "label"])
    batch = next(iter(DataLoader(scenes, batch_size=16, collate_fn=collate)))
    assert isinstance(batch["sample_id"], torch.Tensor) and batch["sample_id"].shape == (16,)
    assert isinstance(batch["occluder"], list) and len(batch["occluder"]) == 16
    batch = next(iter(DataLoader(data, batch_size=16, collate_fn=collate)))
    assert isinstance(batch["ratio"], (list, torch.Tensor))


def test_a_filter_reads_only_the_columns_it_names_and_the_word_trials_keeps_the_moves(pairs):
    everything = formats.read_table(pairs, ["sample_id", "trial_index", "ratio", "label", "occlusion"]).to_pylist()
    columns = ["sample_id", "trial_index", "ratio"]
    trials = ShardDataset(str(pairs), columns=columns, where="trials")
    expected = [r for r in everything if r["trial_index"] is not None]
    assert 0 < len(trials) == len(expected) < len(everything)
    assert _keys(trials[i] for i in range(len(trials))) == _keys(expected)
    assert all(trials[i]["ratio"] is not None for i in range(len(trials)))

    reads = []
    data = ShardDataset.__new__(ShardDataset)  # watch the reads the filter makes while it is built
    original = formats.dataset._Folder.read_group_table
    formats.dataset._Folder.read_group_table = lambda self, k, columns=None: (
        reads.append(columns) or original(self, k, columns))
    try:
        data.__init__(str(pairs), columns=columns + ["image"], where=pc.field("occlusion") > 0.3)
    finally:
        formats.dataset._Folder.read_group_table = original
    assert reads and all(c == ["occlusion"] for c in reads)  # neither the images nor the other columns
    assert _keys(data[i] for i in range(len(data))) == _keys(r for r in everything if r["occlusion"] > 0.3)

    stream = ShardIterableDataset(str(pairs), columns=columns, where="trials", shuffle_seed=2)
    assert sorted(_keys(stream), key=str) == sorted(_keys(expected), key=str) and len(stream) == len(expected)
    with pytest.raises(InputError, match="not a filter of scenes folders"):
        ShardDataset(str(pairs.parent / "scenes"), where="trials")
    with pytest.raises(InputError, match="not the images"):
        ShardDataset(str(pairs), where=pc.field("next_image").is_valid())
    with pytest.raises(InputError, match="rank must be one of 0 to 1"):
        ShardIterableDataset(str(pairs), rank=2, world_size=2)


@pytest.mark.parametrize("world", [2, 3])
def test_every_rank_and_worker_gets_an_equal_share_whatever_the_shards(pairs, one_shard_pairs, world):
    """Without a run of its own: the streaming dataset's and the sampler's shares, for every rank
    and two loader workers, on a one-shard and a many-shard folder."""
    for folder in (one_shard_pairs, pairs):
        n = formats.read_manifest(folder)["rows"]
        for drop_last in (False, True):
            per = n // world if drop_last else -(-n // world)
            seen = Counter()
            for rank in range(world):
                stream = ShardIterableDataset(str(folder), columns=["sample_id", "trial_index"], shuffle_seed=1,
                                              rank=rank, world_size=world, drop_last=drop_last, buffer_rows=8)
                rows = _keys(stream)
                workers = [len(stream.positions(w, 2)) for w in range(2)]
                assert len(rows) == len(stream) == per and sum(workers) == per and abs(workers[0] - workers[1]) <= 1
                seen.update(rows)
                sampler = RowGroupShuffleSampler(ShardDataset(str(folder), columns=["sample_id"]), seed=1,
                                                 rank=rank, world_size=world, drop_last=drop_last)
                assert len(list(sampler)) == len(sampler) == per
            assert sum(seen.values()) == per * world
            assert len(seen) == (per * world if drop_last else n)  # padding repeats, dropping loses the rest
    assert len(formats.shard_entries(one_shard_pairs)) == 1 < len(formats.shard_entries(pairs))


@pytest.mark.parametrize("world", [2, 3])
def test_a_real_ddp_run_sees_every_row_once_an_epoch(pairs, one_shard_pairs, world, tmp_path):
    """torchrun, the gloo backend and ``world`` CPU processes: a DDP model trained a few steps
    over each folder, each reader, padded and dropped.  No rank hangs on an all-reduce, and the
    ranks together see every row once an epoch (with ``drop_last``: no row twice, at most
    ``world - 1`` rows left out), the epochs in different orders."""
    out = tmp_path / "seen.json"
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={world}",
                           str(ROOT / "tests" / "support" / "ddp_worker.py"), str(one_shard_pairs), str(pairs),
                           str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    seen = json.loads(out.read_text())
    for folder in (one_shard_pairs, pairs):
        every = set(_keys(formats.read_table(folder, ["sample_id", "trial_index"]).to_pylist()))
        for reader in ("stream", "sampler"):
            for drop_last in (False, True):
                orders = []
                for epoch in range(2):
                    ranks = seen[f"{folder}|{reader}|{drop_last}|{epoch}"]
                    assert len({len(r) for r in ranks}) == 1  # the same number of rows on every rank
                    rows = [tuple(x) for r in ranks for x in r]
                    if drop_last:
                        assert len(rows) == len(set(rows)) and len(every) - len(rows) < world
                        assert set(rows) <= every
                    else:
                        assert set(rows) == every and len(rows) - len(every) < world
                    orders.append(rows)
                assert orders[0] != orders[1]


def test_a_lance_export_reads_as_the_shards_do_a_batch_in_one_take(pairs, tmp_path):
    pytest.importorskip("lance")
    from occgen.formats.dataset import LanceExportDataset
    from occgen.stages.export import export

    export(str(pairs), str(tmp_path / "lance"), format="lance", samples_per_shard=200)
    columns = ["sample_id", "trial_index", "image", "next_image", "ratio"]
    shards = ShardDataset(str(pairs), columns=columns)
    data = LanceExportDataset(str(tmp_path / "lance"), columns=columns)
    assert len(data) == len(shards)
    for i in (0, 1, len(data) // 2, len(data) - 1):
        got, want = data[i], shards[i]
        assert torch.equal(got["image"], want["image"]) and got["image"].dtype == torch.uint8
        assert got["trial_index"] is None or isinstance(got["trial_index"], np.int32)
        assert (got["next_image"] is None) == (want["next_image"] is None)
        assert _keys([got]) == _keys([want])
    nulls = [data[i] for i in range(len(data)) if data[i]["trial_index"] is None]
    assert nulls and all(r["ratio"] is None and r["next_image"] is None for r in nulls)  # not NaN

    takes = []
    original = type(data._dataset()).take
    type(data._dataset()).take = lambda self, *a, **k: takes.append(len(a[0])) or original(self, *a, **k)
    try:
        batches = list(DataLoader(data, batch_size=32, shuffle=True, collate_fn=collate,
                                  generator=torch.Generator().manual_seed(0)))
    finally:
        type(data._dataset()).take = original
    assert len(takes) == len(batches) and sum(takes) == len(data)  # one take a batch
    seen = [k for b in batches for k in zip(b["sample_id"].tolist(), b["trial_index"])]
    assert len(set(seen)) == len(data)

    trials = LanceExportDataset(str(tmp_path / "lance"), columns=["sample_id", "trial_index"], where="trials")
    assert _keys(trials[i] for i in range(len(trials))) == _keys(
        ShardDataset(str(pairs), columns=["sample_id", "trial_index"], where="trials"))
    every = set(_keys(shards[i] for i in range(len(shards))))
    for world in (2, 3):
        ranks = [LanceExportDataset(str(tmp_path / "lance"), columns=["sample_id", "trial_index"], rank=r,
                                    world_size=world) for r in range(world)]
        assert len({len(d) for d in ranks}) == 1 and len(ranks[0]) == -(-len(every) // world)
        rows = [k for d in ranks for b in DataLoader(d, batch_size=16, shuffle=True, collate_fn=lambda rows: rows)
                for k in _keys(b)]
        assert set(rows) == every and len(rows) - len(every) < world  # padded as DistributedSampler pads
    with pytest.raises(InputError, match="not a Lance dataset"):
        LanceExportDataset(str(tmp_path))


def test_the_datasets_go_to_spawned_loader_workers(pairs, tmp_path):
    """Spawned (and forkserver) workers receive a dataset pickled: its decoder and filter too.
    Lance is not safe to fork, so spawn is how its export is read with workers."""
    pytest.importorskip("lance")
    from occgen.formats.dataset import LanceExportDataset
    from occgen.stages.export import export

    export(str(pairs), str(tmp_path / "lance"), format="lance")
    columns = ["sample_id", "trial_index", "image"]
    want = sorted(_keys(ShardDataset(str(pairs), columns=columns, where="trials")), key=str)
    for data in (ShardIterableDataset(str(pairs), columns=columns, where="trials", shuffle_seed=0),
                 LanceExportDataset(str(tmp_path / "lance"), columns=columns, where="trials")):
        batches = list(DataLoader(data, batch_size=16, num_workers=2, multiprocessing_context="spawn",
                                  collate_fn=collate))
        assert all(b["image"].dtype == torch.uint8 for b in batches)
        assert sorted([k for b in batches for k in zip(b["sample_id"].tolist(), b["trial_index"].tolist())],
                      key=str) == want
