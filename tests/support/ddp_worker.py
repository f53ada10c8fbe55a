"""One rank of a real DDP run over shard folders, started by ``torchrun`` from tests/formats/test_dataset.py.

For each folder, each reader (the streaming dataset with two loader workers, and the map-style
dataset through the row-group sampler) and each of ``drop_last`` False and True, it trains a
one-weight DDP model for two epochs.  Every batch's backward pass all-reduces across the ranks, so a
rank with fewer batches than another would hang here.  Rank 0 writes the rows every rank saw, by
epoch, to the JSON file named last on the command line.
"""

import datetime
import json
import multiprocessing
import os
import sys

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from occgen.formats.dataset import RowGroupShuffleSampler, ShardDataset, ShardIterableDataset, collate

WORKERS = multiprocessing.get_context("forkserver")
WORKERS.set_forkserver_preload(["occgen.formats.dataset"])  # imported once, in the server


def main(out: str, folders: list[str]) -> None:
    # a rank that hangs fails within this (the whole run takes about 25 s alone)
    dist.init_process_group("gloo", timeout=datetime.timedelta(seconds=180))
    rank, world = dist.get_rank(), dist.get_world_size()
    torch.manual_seed(0)
    model = torch.nn.parallel.DistributedDataParallel(torch.nn.Linear(1, 1))
    optimiser = torch.optim.SGD(model.parameters(), lr=0.01)
    columns = ["sample_id", "trial_index", "occlusion"]
    seen = {}
    for folder in folders:
        for reader in ("stream", "sampler"):
            for drop_last in (False, True):
                if reader == "stream":
                    data = ShardIterableDataset(folder, columns=columns, shuffle_seed=7, rank=rank, world_size=world,
                                                buffer_rows=16, drop_last=drop_last)
                    # workers forked from a server that runs no threads: forked from a rank that runs
                    # gloo's and pyarrow's, a worker can inherit a lock one of them held, and hang (seen
                    # on loaded 2-core runs)
                    loader = DataLoader(data, batch_size=8, num_workers=2, collate_fn=collate,
                                        multiprocessing_context=WORKERS)
                    epochs = data
                else:
                    data = ShardDataset(folder, columns=columns)
                    epochs = RowGroupShuffleSampler(data, seed=7, rank=rank, world_size=world, drop_last=drop_last)
                    loader = DataLoader(data, batch_size=8, sampler=epochs, collate_fn=collate)
                for epoch in range(2):
                    epochs.set_epoch(epoch)
                    rows = []
                    for batch in loader:
                        x = torch.as_tensor(batch["occlusion"], dtype=torch.float32)[:, None]
                        optimiser.zero_grad()
                        model(x).square().mean().backward()  # all-reduces the gradient across ranks
                        optimiser.step()
                        rows += [[int(s), None if t is None else int(t)]
                                 for s, t in zip(batch["sample_id"], batch["trial_index"])]
                    everyone = [None] * world
                    dist.all_gather_object(everyone, rows)
                    seen[f"{folder}|{reader}|{drop_last}|{epoch}"] = everyone
    if rank == 0:
        with open(out, "w") as f:
            json.dump(seen, f)
    del model, optimiser  # DDP's reducer holds gloo work: let it go while the interpreter is whole
    dist.barrier()
    dist.destroy_process_group()


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main(sys.argv[-1], sys.argv[1:-1])
