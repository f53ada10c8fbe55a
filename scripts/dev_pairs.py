"""LFW's development pairs as one protocol: folds 3 to 9 (``lfw-dev-folds3-9``) and fold 10
(``lfw-dev-fold10``) joined into 4,800 pairs under the header ``8 300``, folds 3-9 first, each
fold's lines unchanged, with one image tree of links to both folders' people (LFW's folds are
person-disjoint, so no name is in both).

    python scripts/dev_pairs.py [OUT]        # default: bench-out/lfw-dev-4800

The 10-fold protocol then splits the 4,800 pairs into 10 folds of 480 in file order; fold 10's
pairs are the last 600 (rows 4,200 to 4,799 of ``pairs.parquet``), so a figure on fold 10 alone
can be read from the same run.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("OCCGEN_SHARED_DATA", ROOT.parent / "shared" / "data"))
PARTS = ("lfw-dev-folds3-9", "lfw-dev-fold10")
#: fold 10's first row in the joined list
FOLD10_START = 4200


def build(out: Path) -> Path:
    """Write ``out/pairs.txt`` and ``out/lfw-deepfunneled`` (links); return ``out``."""
    images = out / "lfw-deepfunneled"
    images.mkdir(parents=True, exist_ok=True)
    lines = []
    for part in PARTS:
        header, *body = (DATA / part / "pairs.txt").read_text().splitlines()
        n_folds, per_fold = (int(h) for h in header.split())
        body = [line for line in body if line.strip()]
        if len(body) != 2 * n_folds * per_fold:
            raise SystemExit(f"{part}/pairs.txt: {len(body)} pair lines, its header {header!r} promises more")
        lines += body
        for person in sorted((DATA / part / "lfw-deepfunneled").iterdir()):
            link = images / person.name
            if link.is_symlink() and link.resolve() != person.resolve():
                raise SystemExit(f"{person.name} is in two parts: LFW's folds should be person-disjoint")
            if not link.is_symlink():
                link.symlink_to(person.resolve(), target_is_directory=True)
    if len(lines) != 4800:
        raise SystemExit(f"{len(lines)} pair lines, not LFW's eight development folds of 600")
    (out / "pairs.txt").write_text("8\t300\n" + "\n".join(lines) + "\n")
    return out


if __name__ == "__main__":
    where = build(Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "bench-out" / "lfw-dev-4800")
    print(where)
