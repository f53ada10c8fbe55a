"""What the benchmarks that run occgen's own commands on LFW fold 10 share: running a command,
and the arguments (where to write, which pairs, and printing an earlier run's tables)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "lfw-dev-fold10"
OCCGEN = [sys.executable, "-m", "occgen.cli.main"]
#: the method names the benchmarks' tables print
NAMES = {"baseline": "no active perception", "apdc_1": "APDC, 1 step", "apdc_2": "APDC, 2 steps",
         "apdc_3": "APDC, 3 steps", "apdc_mr": "APDC + MR (full method)", "apdc_mr_3": "APDC + MR, up to 3 rounds",
         "oracle": "oracle", "clean": "clean"}


def occgen(*args) -> None:
    """Run one occgen command from the repository, echoing it; its own output is not shown."""
    print("+ occgen", " ".join(str(a) for a in args), flush=True)
    subprocess.run([*OCCGEN, *map(str, args)], cwd=ROOT, check=True, stdout=subprocess.DEVNULL)


def arguments(description: str, out: str) -> argparse.ArgumentParser:
    """--out (default bench-out/OUT), --pairs, --images and --tables."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--out", default=str(ROOT / "bench-out" / out))
    ap.add_argument("--pairs", default=str(DATA / "pairs.txt"))
    ap.add_argument("--images", default=str(DATA / "lfw-deepfunneled"))
    ap.add_argument("--tables", action="store_true", help="print the tables of an earlier run's OUT/summary.json")
    return ap


def printed_earlier(args, tables) -> bool:
    """With --tables, print ``tables(summary)`` of the earlier run in --out, and say so."""
    if args.tables:
        print(tables(json.loads((Path(args.out) / "summary.json").read_text())))
    return args.tables
