"""Run a stage's pure shard function over shard indices.

A stage describes its work as ``task(index) -> (manifest_entry, counters)``: a picklable callable
that computes shard ``index`` from the configuration alone and writes it through
:func:`occgen.formats.write_shard`.  Local workers are forked from a fork server (or started as
the task's ``start_method`` attribute says), and the task is pickled to each once.  The engine
only decides where those calls run.  Because a shard depends on nothing but the configuration and
its index, output bytes do not depend on the engine or on the number of workers.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import secrets
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import contextmanager
from typing import Callable, Iterable, Iterator

from threadpoolctl import threadpool_limits

from ..core.errors import ConfigError
from ..core.registry import Registry
from ..inputs.objectpack import default_cache_dir
from . import signals

_TASK = None
#: imported once in the fork server, so that no worker pays for them in its first shard.  pandas
#: is there because pyarrow imports it (when installed) the first time it builds an array from
#: Python objects; modules that are not installed are skipped.
PRELOAD = ["occgen.runtime.worker_preload", "numpy", "cv2", "pyarrow.parquet", "pyarrow.compute", "pandas",
           "occgen.formats", "occgen.runtime.stage", "occgen.inputs.coco", "occgen.stages.extract",
           "occgen.stages.compose", "occgen.stages.render"]
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextmanager
def one_thread_per_library():
    """Run the block with NumPy's BLAS and OpenCV on one thread each, as every worker runs.

    The shard functions' matrix products and image operations are small (a 112-pixel face crop).
    BLAS threads only slow them down, and their busy-waiting takes cores from the rest of the
    work: compose + render ran at half speed with two OpenBLAS threads on two cores.  ``occgen``
    sets ``OPENBLAS_NUM_THREADS=1`` when imported before NumPy; this covers the other order.  One
    worker then uses one core, which is what ``--workers`` promises.
    """
    import cv2

    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            yield
    finally:
        cv2.setNumThreads(before)


def _init_worker(task) -> None:
    global _TASK
    _TASK = task
    import cv2

    signals.for_worker()  # Ctrl-C is the main process's, which stops the workers; SIGTERM ends one

    threadpool_limits(limits=1, user_api="blas")  # for the life of the worker
    cv2.setNumThreads(1)


@contextmanager
def _one_thread_in_workers():
    """Start the block's processes with one thread per library (workers are the parallelism), and
    give this process its own environment back afterwards.

    The variables pass to each process started in the block (and to the fork server, which keeps
    them for every worker it forks).  They must not stay in this process: a command or a test that
    runs a pool and then starts another program (or trains in PyTorch, which reads
    ``OMP_NUM_THREADS`` when its thread pool starts) would otherwise run that on one thread, and
    a training's float sums in another order.  An explicit setting in the environment wins."""
    before = {name: os.environ.get(name) for name in _THREAD_VARIABLES}
    for name in _THREAD_VARIABLES:
        os.environ.setdefault(name, "1")
    try:
        yield
    finally:
        for name, value in before.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def _run_index(index: int):
    return _TASK(index)




def _context(task) -> mp.context.BaseContext:
    method = getattr(task, "start_method", "forkserver")
    ctx = mp.get_context(method)
    if method == "forkserver":
        ctx.set_forkserver_preload(PRELOAD)
        from multiprocessing import forkserver, resource_tracker

        # the resource tracker first: starting it unblocks SIGINT (it holds the signal back for its
        # own start only), which would let it through to the fork server's start-up.  It ignores
        # SIGINT and SIGTERM itself; it inherits SIGHUP ignored, so that a closed terminal (SIGHUP to
        # the whole group) does not end it before the main process has stopped the workers
        with signals.sighup_ignored():
            resource_tracker.ensure_running()
        with signals.deferred():  # the server, and every worker forked from it, never sees Ctrl-C
            forkserver.ensure_running()
    return ctx


def run_local(task: Callable[[int], tuple], indices: Iterable[int], workers: int = 1, address: str | None = None
              ) -> Iterator[tuple]:
    """Yield ``task(i)`` for each index, as they finish, in a pool of ``workers`` processes.

    At most ``2 * workers`` shards are in flight, so memory stays bounded however many shards
    there are.  With ``workers <= 1`` the tasks run in this process.  (``address`` is for an
    engine that joins a cluster: there is none to join here.)
    """
    indices = list(indices)
    if workers <= 1 or len(indices) <= 1:
        for i in indices:
            with one_thread_per_library():
                result = task(i)
            yield result
        return
    # Workers come from a fork server, a clean single-threaded process, never from this one: a
    # child forked from a process with running threads (Arrow's allocator and thread pool after a
    # Parquet read, PyTorch's pool, a Ray driver) can deadlock before it starts.  A task may ask
    # for another start method in its ``start_method`` attribute.
    with _one_thread_in_workers():
        yield from _run_pool(task, indices, workers)


def _run_pool(task, indices: list[int], workers: int) -> Iterator[tuple]:
    ctx = _context(task)
    # the task reaches each worker once, when it starts, not with every shard
    with signals.deferred():
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker, initargs=(task,))
    with pool:
        pending = set()
        queue = iter(indices)
        try:
            for i in queue:
                with signals.deferred():  # a submit may start a worker
                    pending.add(pool.submit(_run_index, i))
                if len(pending) >= 2 * workers:
                    finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for f in finished:
                        yield f.result()
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in finished:
                    yield f.result()
        except BaseException:  # Ctrl-C, or a shard that failed: stop the workers now
            _stop(pool, pending)
            raise


def _stop(pool: ProcessPoolExecutor, pending) -> None:
    """Cancel what is queued and end the workers at once; a shard they were writing leaves only a
    temporary file, which the next run removes."""
    for f in pending:
        f.cancel()
    processes = list((getattr(pool, "_processes", None) or {}).values())
    manager = getattr(pool, "_executor_manager_thread", None)
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        if p.is_alive():
            p.terminate()
    for p in processes:
        p.join(timeout=5)
    if manager is not None:  # it notices the ended workers and closes the pool's pipes
        manager.join(timeout=5)


def _ray_call(task, index: int):
    _init_worker(task)  # one thread per library in each Ray worker, as in the local pool
    return task(index)


def local_cluster_token() -> None:
    """Ray (2.61 on) authenticates every connection to a cluster with a token, and a local cluster
    it starts would write one into the user's home (``~/.ray/auth_token``).  occgen keeps it in its
    own cache folder instead: ``RAY_AUTH_TOKEN_PATH`` is pointed at ``ray-auth-token`` there
    (made once, readable by its owner only), unless the user set ``RAY_AUTH_TOKEN`` or
    ``RAY_AUTH_TOKEN_PATH`` already.  A cluster started by hand (``--ray-address``) uses the token
    its nodes were started with: docs/pipeline.md's cluster recipe."""
    if os.environ.get("RAY_AUTH_TOKEN") or os.environ.get("RAY_AUTH_TOKEN_PATH"):
        return
    path = default_cache_dir() / "ray-auth-token"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(32))
        os.replace(tmp, path)
    os.environ["RAY_AUTH_TOKEN_PATH"] = str(path)


def run_ray(task: Callable[[int], tuple], indices: Iterable[int], workers: int = 1,
            address: str | None = None) -> Iterator[tuple]:
    """Yield ``task(i)`` for each index, as they finish, as Ray tasks.

    Connects to the cluster at ``address`` (or ``RAY_ADDRESS``), or starts a local one with
    ``workers`` CPUs.  At most ``2 * workers`` shards are in flight.  Shards are written by the
    workers straight into the output folder, which must be on storage that they all see.
    """
    try:
        import ray
    except ImportError:
        raise ImportError("--engine ray needs Ray: pip install 'occgen[ray]'") from None
    indices = list(indices)
    if not indices:
        return
    started = not ray.is_initialized()
    if started:
        address = address or os.environ.get("RAY_ADDRESS")
        options = {"address": address} if address else {"num_cpus": workers}
        if not address:
            local_cluster_token()
        ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False, **options)
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(_ray_call)
        task_ref = ray.put(task)
        pending, queue = [], iter(indices)
        for i in queue:
            pending.append(remote.remote(task_ref, i))
            if len(pending) >= 2 * workers:
                done, pending = ray.wait(pending, num_returns=1)
                yield ray.get(done[0])
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    finally:
        if started:
            ray.shutdown()


#: the engines by name, each ``engine(task, indices, workers=..., address=...) -> iterator`` of
#: ``(manifest entry, counters)`` as shards finish; an installed package adds one through the
#: ``occgen.engines`` entry-point group.  ``address`` is the cluster to join, for an engine that
#: joins one (None: the engine's own default)
ENGINES = Registry("engine", "occgen.engines", {"local": "occgen.runtime.engine:run_local",
                                                "ray": "occgen.runtime.engine:run_ray"})


def run(task: Callable[[int], tuple], indices: Iterable[int], workers: int = 1,
        engine: str = "local", **options) -> Iterator[tuple]:
    """Run ``task`` over ``indices`` on ``engine`` (a name in :data:`ENGINES`)."""
    if not isinstance(engine, str) or engine not in ENGINES.names():
        raise ConfigError("engine", engine, f"must be one of {', '.join(ENGINES.names())}")
    return ENGINES.get(engine)(task, indices, workers=workers, **options)
