"""Timing shared by the benchmarks."""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable


def best_of(fn, repeat: int = 3) -> float:
    """The shortest of ``repeat`` wall-clock timings of ``fn()``, in seconds."""
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def interleaved_best(ways: dict[str, Callable[[], int]], rounds: int, expect: int) -> dict[str, float]:
    """The shortest time of each of ``ways`` over ``rounds`` rounds that run them in turn (so that a
    machine's slow moment falls on all of them alike), in seconds; each must return ``expect``
    (the rows it read), or the figure would compare unlike work."""
    best = {name: float("inf") for name in ways}
    for _ in range(rounds):
        for name, read in ways.items():
            t = time.perf_counter()
            got = read()
            assert got == expect, f"{name} read {got}, not {expect}"
            best[name] = min(best[name], time.perf_counter() - t)
    return best


def rates_table(best: dict[str, float], rows: int, of: str = "of the floor") -> list[str]:
    """A markdown table of each way's rows per second and its ratio to the first way's."""
    top = rows / best[next(iter(best))]
    return [f"| read | rows/s | {of} |", "|---|---|---|"] + [
        f"| {name} | {rows / sec:,.0f} | {rows / sec / top:.2f} |" for name, sec in best.items()]


def rows_and_rounds(doc: str, num: int = 2000, rounds: int = 3) -> argparse.Namespace:
    """The reading benches' options: ``--num`` scenes to compose, ``--rounds`` interleaved rounds."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--num", type=int, default=num, help="scenes to compose from the shipped sample")
    ap.add_argument("--rounds", type=int, default=rounds, help="interleaved rounds; each figure is the best")
    return ap.parse_args()


@contextmanager
def scratch(name: str):
    """A temporary folder for a bench's data, removed after it whatever happens."""
    tmp = Path(tempfile.mkdtemp(prefix=f"occgen-bench-{name}-"))
    try:
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
