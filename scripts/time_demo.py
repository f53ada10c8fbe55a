"""Time `make demo`'s command from a fresh environment and write the figure the README states.

    python scripts/time_demo.py [--runs 3]   # runs the demo RUNS times (a few minutes), then writes both files
    python scripts/time_demo.py --one-core   # the same, every process held to the machine's first core
    python scripts/time_demo.py --render     # rewrites the README's sentence from the stored timing

The demo runs as `occgen demo --out DIR` in a fresh folder with a fresh cache folder
(``OCCGEN_CACHE_DIR``), as on a machine that has just installed occgen (the install itself is not
timed), ``--runs`` times one after another.  The median run's seconds of each step and its wall
time, the range of the runs' wall times, the CPU and its core count go to
docs/demo-timing.json; the README's sentence between its ``demo-time`` markers is
rendered from that file, and tests/docs/test_docs.py checks that it is.

``--one-core`` times the same demo with every process held to one core (Linux's CPU affinity):
the same work and the same workers on half of a 2-core machine.  It is kept beside the figure
(``one_core``), and the README states both.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from occgen.models.device import cpu_description

ROOT = Path(__file__).resolve().parents[1]
TIMING = ROOT / "docs" / "demo-timing.json"
README = ROOT / "README.md"
MARKER = re.compile(r"(<!-- demo-time -->)(.*?)(<!-- /demo-time -->)", re.S)


def _first_core() -> None:
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


def measure_once(one_core: bool = False) -> dict:
    with tempfile.TemporaryDirectory(prefix="occgen-demo-time-") as work:
        env = dict(os.environ, OCCGEN_CACHE_DIR=str(Path(work) / "cache"), OCCGEN_PROGRESS="none")
        command = [sys.executable, "-m", "occgen.cli.main", "demo", "--out", str(Path(work) / "demo-out")]
        started = time.perf_counter()
        proc = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True,
                              preexec_fn=_first_core if one_core else None)
        wall = time.perf_counter() - started
    if proc.returncode != 0:
        raise SystemExit(proc.stderr[-3000:])
    line = next(x for x in proc.stdout.splitlines() if x.startswith("seconds by step: "))
    steps = {}
    for part in line[len("seconds by step: "):].split(", "):
        name, _, value = part.rpartition(" ")
        steps[name] = float(value)
    return {"seconds": round(wall, 1), "steps": steps}


def measure(runs: int, one_core: bool = False) -> dict:
    done = sorted((measure_once(one_core) for _ in range(runs)), key=lambda r: r["seconds"])
    median = done[len(done) // 2]
    return {"command": "occgen demo --out demo-out", "seconds": median["seconds"], "steps": median["steps"],
            "runs": runs, "range": [done[0]["seconds"], done[-1]["seconds"]], "cpu": cpu_description(),
            "cores": os.cpu_count(), "measured": time.strftime("%Y-%m-%d"),
            "how": "python scripts/time_demo.py (a fresh output folder and cache folder each run; the install not "
                   "timed; nothing else running)"}


def _clock(seconds: float) -> str:
    minutes, seconds = divmod(round(seconds), 60)
    return f"{minutes} min {seconds:02d} s" if minutes else f"{seconds} s"


def sentence(timing: dict) -> str:
    longest = sorted(timing["steps"].items(), key=lambda kv: -kv[1])[:3]
    steps = ", ".join(f"{name} {value:.0f} s" for name, value in longest)
    spread = ""
    if timing.get("runs", 1) > 1:
        lo, hi = timing["range"]
        spread = f" ({_clock(lo)} to {_clock(hi)} over {timing['runs']} runs)"
    slow = ""
    if "one_core" in timing:
        one = timing["one_core"]
        slow = (f"; with every process held to one of those cores, {_clock(one['seconds'])}"
                + (f" ({_clock(one['range'][0])} to {_clock(one['range'][1])})" if one.get("runs", 1) > 1 else ""))
    return (f"It took {_clock(timing['seconds'])}{spread} on {timing['cores']} cores of an {timing['cpu']} on "
            f"{timing['measured']}, from a fresh environment with the install done (the longest steps: {steps}"
            f"{slow}; measured by `scripts/time_demo.py`)")


def render(timing: dict) -> None:
    text = README.read_text()
    new, count = MARKER.subn(lambda m: m.group(1) + sentence(timing) + m.group(3), text)
    if count != 1:
        raise SystemExit("README.md has no <!-- demo-time --> ... <!-- /demo-time --> markers")
    README.write_text(new)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--render", action="store_true", help="only rewrite the README from the stored timing")
    ap.add_argument("--runs", type=int, default=3, help="demo runs, one after another (the median is stated)")
    ap.add_argument("--one-core", action="store_true", help="hold every process to one core; kept as one_core")
    args = ap.parse_args()
    if args.one_core:
        timing = json.loads(TIMING.read_text())
        one = measure(args.runs, one_core=True)
        timing["one_core"] = {k: one[k] for k in ("seconds", "steps", "runs", "range", "measured")}
        TIMING.write_text(json.dumps(timing, indent=2) + "\n")
    elif not args.render:
        TIMING.write_text(json.dumps(measure(args.runs), indent=2) + "\n")
    render(json.loads(TIMING.read_text()))


if __name__ == "__main__":
    main()
