"""Run a stage's pure shard function over shard indices.

A stage describes its work as ``task(index) -> (manifest_entry, counters)``: a picklable callable
that computes shard ``index`` from the configuration alone and writes it through
:func:`occgen.store.write_shard`.  Workers are forked, unless the task names another
multiprocessing start method in its ``start_method`` attribute.  The engine only decides where those calls run.  Because a shard
depends on nothing but the configuration and its index, output bytes do not depend on the engine
or on the number of workers.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Callable, Iterable, Iterator


_TASK = None


def _init_worker(task) -> None:
    global _TASK
    _TASK = task
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover
        pass
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def _run_index(index: int):
    return _TASK(index)


def run_local(task: Callable[[int], tuple], indices: Iterable[int], workers: int = 1
              ) -> Iterator[tuple]:
    """Yield ``task(i)`` for each index, as they finish, in a pool of ``workers`` processes.

    At most ``2 * workers`` shards are in flight, so memory stays bounded however many shards
    there are.  With ``workers <= 1`` the tasks run in this process.
    """
    indices = list(indices)
    if workers <= 1 or len(indices) <= 1:
        for i in indices:
            yield task(i)
        return
    # a task may ask for fresh interpreters (``start_method = "spawn"``): a forked child of a
    # process that has run PyTorch's thread pool can hang
    ctx = mp.get_context(getattr(task, "start_method", "fork"))
    # the task reaches each worker once, when the pool forks, not with every shard
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                             initargs=(task,)) as pool:
        pending = set()
        queue = iter(indices)
        try:
            for i in queue:
                pending.add(pool.submit(_run_index, i))
                if len(pending) >= 2 * workers:
                    finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for f in finished:
                        yield f.result()
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in finished:
                    yield f.result()
        except BaseException:
            for f in pending:
                f.cancel()
            raise


def run(task: Callable[[int], tuple], indices: Iterable[int], workers: int = 1,
        engine: str = "local", **options) -> Iterator[tuple]:
    if engine == "local":
        return run_local(task, indices, workers)
    raise ValueError(f"unknown engine {engine!r} (available: local)")
