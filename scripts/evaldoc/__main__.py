"""The evaluation figures of the docs, regenerated from the commands the docs show.

    python -m scripts.evaldoc            # run every documented command, store the figures, write the docs
    python -m scripts.evaldoc --write    # write the docs again from the stored figures only
    python -m scripts.evaldoc --check    # fail if a doc's tables differ from the stored figures
    python -m scripts.evaldoc --cheap    # run the default demo and eval on 40 of the pairs, and fail if
                                         # any of their per-pair figures differ from the stored run's

Every run is float32 with seed 0, on LFW's fold 10 (``../shared/data/lfw-dev-fold10``, 600 pairs).
The figures are stored in ``docs/eval-results.json``, with the commit, the time and the commands
that made them; the docs' tables sit between ``<!-- eval-doc:NAME -->`` and
``<!-- /eval-doc:NAME -->`` markers and are written from that file alone, so a table is never
typed.  ``--check`` and ``--cheap`` are what the tests run.  The full run takes about 35 minutes
on two cores (the SFace runs are most of it); ``--runs`` picks some of the runs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .blocks import check_docs, write_docs
from .drift import cheap
from .runs import run_all, run_moves
from .settings import BEFORE_DEMO, BEFORE_RUN, CHEAP_PAIRS, DATA, LFW_RUNS, RESULTS, ROOT, RUNS


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--write", action="store_true", help="write the docs from the stored figures only")
    mode.add_argument("--check", action="store_true", help="fail if the docs differ from the stored figures")
    mode.add_argument("--cheap", action="store_true", help="rerun the default run on a few pairs and compare")
    ap.add_argument("--work", default=str(ROOT / "bench-out" / "eval-doc"), help="folder for the runs' outputs")
    ap.add_argument("--runs", default=",".join([*RUNS, BEFORE_RUN, *LFW_RUNS, "moves"]),
                    help="which runs, comma-separated: " + ", ".join(RUNS) + f", {BEFORE_RUN} (the "
                         f"{BEFORE_DEMO} demo under the crop's measure, after {BEFORE_DEMO}), "
                         + ", ".join(LFW_RUNS) + " (lfw-train points of scripts/evaldoc/scaling.py, by recognizer), "
                         "moves (the move sets and several occluders, after dlib-image)")
    ap.add_argument("--pairs", default=str(DATA / "pairs.txt"))
    ap.add_argument("--images", default=str(DATA / "lfw-deepfunneled"))
    args = ap.parse_args()
    work, pairs, images = Path(args.work), Path(args.pairs), Path(args.images)
    if args.check or args.write:
        results = json.loads(RESULTS.read_text())
        if args.write:
            write_docs(results)
            return
        stale = check_docs(results)
        if stale:
            sys.exit("the docs' evaluation figures differ from docs/eval-results.json (run python "
                     "scripts/evaldoc --write): " + "; ".join(stale))
        return
    if args.cheap:
        differ, note = cheap(work, json.loads(RESULTS.read_text()), pairs, images)
        if note:
            print(note)
        if differ:
            sys.exit("the documented run's per-pair figures are not what the code computes now: " + ", ".join(differ)
                     + "; regenerate them: python -m scripts.evaldoc")
        print(f"the {CHEAP_PAIRS} pairs' figures match the documented run")
        return
    runs = args.runs.split(",")
    known = [*RUNS, BEFORE_RUN, *LFW_RUNS, "moves"]
    unknown = [r for r in runs if r not in known]
    if unknown:
        sys.exit(f"unknown runs {unknown}; known: {', '.join(known)}")
    results = run_all(work, [r for r in runs if r != "moves"], pairs, images)
    if "moves" in runs:  # after the default run, whose demo and evaluation it reads
        results = run_moves(work, pairs, images, results)
    write_docs(results)


if __name__ == "__main__":
    main()
