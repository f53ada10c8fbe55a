"""Run extract, compose, render, embed and export (WebDataset) on the shipped sample and print the
sha256 of every file they write, one line per file, then one digest of the whole listing.  In the
metadata files the times and input fingerprints (which follow the files' modification times) are
masked first; shards and tars are hashed as they are.

A refactor that promises "behaviour and bytes stay" runs this before and after on one machine and
compares the two listings (floating-point outputs may differ between CPU kinds, so such listings
are never stored in the test suite).

    python scripts/output_digests.py [WORK_DIR]
"""

from __future__ import annotations

import hashlib
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

SAMPLE = Path(__file__).resolve().parents[1] / "occgen" / "sample"


def occgen(*args: str) -> None:
    subprocess.run([str(Path(sys.executable).with_name("occgen")), "--progress", "none", *args], check=True,
                   stdout=subprocess.DEVNULL)


#: what a metadata file records of the moment it was written: the time, and the fingerprints of
#: input folders (each over its shards' modification times); masked before the digest
_MOMENT = re.compile(rb'("updated": |"(?:objects|scenes|data|source)_sha256": )"[^"]*"')


def _stable(path: Path) -> bytes:
    data = path.read_bytes()
    return data if path.suffix in (".parquet", ".tar") else _MOMENT.sub(rb'\1"-"', data)


def main() -> None:
    # manifests record their inputs' paths: compare listings made in the same WORK_DIR
    work = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.gettempdir()) / "occgen-digests"
    if work.exists():
        shutil.rmtree(work)
    coco = SAMPLE / "coco"
    occgen("extract", "--annotations", str(coco / "instances_train2017.json"), "--images", str(coco / "images"),
           "--out", str(work / "objects"))
    occgen("compose", "--faces", str(SAMPLE / "faces"), "--objects", str(work / "objects"), "--num", "120",
           "--seed", "0", "--samples-per-shard", "40", "--cache-dir", str(work / "cache"), "--out", str(work / "scenes"))
    occgen("render", "--scenes", str(work / "scenes"), "--trials", "2", "--out", str(work / "pairs"))
    occgen("embed", "--pairs", str(work / "pairs"), "--recognizer", "dlib", "--precision", "fp32",
           "--out", str(work / "features"))
    occgen("export", str(work / "pairs"), "--out", str(work / "wds"), "--samples-per-shard", "100")
    listing = []
    for stage in ("objects", "scenes", "pairs", "features", "wds"):
        for path in sorted((work / stage).rglob("*")):
            if path.is_file() and path.name != ".occgen.lock":  # the lock records the pid and time
                digest = hashlib.sha256(_stable(path)).hexdigest()
                listing.append(f"{digest}  {path.relative_to(work)}")
    print("\n".join(listing))
    whole = hashlib.sha256("\n".join(listing).encode()).hexdigest()
    print(f"# {len(listing)} files, listing sha256 {whole}")


if __name__ == "__main__":
    main()
