"""SIGTERM at random moments of a Lance export, many times: how often the process ends other than
with its one line and exit 143 (an interpreter that aborts as it shuts down exits 134).

    python scripts/stress_signals.py --rounds 60

It composes and renders 2,000 scenes of the shipped sample once (into --work), then, each round,
starts ``occgen export --format lance`` on them and sends SIGTERM after a random delay drawn so that
most signals land while Lance writes.  It prints how many rounds ended with each exit status.
"""

from __future__ import annotations

import argparse
import collections
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "occgen" / "sample"


def occgen(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "occgen.cli.main", *map(str, args)], cwd=ROOT, check=True,
                          capture_output=True, text=True, **kwargs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=60)
    parser.add_argument("--work", type=Path, default=Path("/tmp/occgen-stress-signals"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    work = args.work
    if not (work / "pairs" / "_manifest.json").exists():
        work.mkdir(parents=True, exist_ok=True)
        occgen("extract", "--annotations", SAMPLE / "coco" / "instances_train2017.json", "--images",
               SAMPLE / "coco" / "images", "--out", work / "objects")
        occgen("compose", "--faces", SAMPLE / "faces", "--objects", work / "objects", "--out", work / "scenes",
               "--num", 2000, "--seed", 1, "--workers", 2)
        occgen("render", "--scenes", work / "scenes", "--out", work / "pairs", "--workers", 2)
    start = time.perf_counter()
    occgen("export", work / "pairs", "--format", "lance", "--out", work / "timed", "--overwrite")
    took = time.perf_counter() - start  # startup and the whole write: the signals land within it
    rng = random.Random(args.seed)
    seen = collections.Counter()
    for k in range(args.rounds):
        out = work / "lance"
        shutil.rmtree(out, ignore_errors=True)
        proc = subprocess.Popen([sys.executable, "-m", "occgen.cli.main", "export", str(work / "pairs"), "--format",
                                 "lance", "--out", str(out)], cwd=ROOT, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True)
        time.sleep(rng.uniform(0.3 * took, 1.1 * took))  # to just past the end, where the aborts were
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate()
        seen[proc.returncode] += 1
        if proc.returncode not in (0, 143):
            print(f"round {k}: exit {proc.returncode}: {err.strip().splitlines()[-1:]}")
    print(f"{args.rounds} rounds, an export taking {took:.1f} s: " +
          ", ".join(f"exit {code}: {n}" for code, n in sorted(seen.items())))


if __name__ == "__main__":
    main()
