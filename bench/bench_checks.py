"""What the checks of untrusted inputs cost, each against the same read without it, in one run:

* a shard decoded from memory Arrow owns (the copy that keeps Arrow's threads from letting go of
  Python's bytes at shutdown) against decoding from Python's bytes;
* training's cache read with the sha256 of its files checked against reading it unchecked;
* a checkpoint loaded with every field and weight checked against ``torch.load`` alone.

    python bench/bench_checks.py [--work DIR]

It composes and renders 2,000 scenes of the shipped sample into --work once (reused later), trains
an MR for one epoch and an APDC from the demo's code path, and prints one line per check.
"""

from __future__ import annotations

import argparse
import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import best_of

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "occgen" / "sample"


def occgen(*args):
    subprocess.run([sys.executable, "-m", "occgen.cli.main", *map(str, args)], cwd=ROOT, check=True,
                   capture_output=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/occgen-bench-checks"))
    work = parser.parse_args().work
    if not (work / "pairs" / "_manifest.json").exists():
        work.mkdir(parents=True, exist_ok=True)
        occgen("extract", "--annotations", SAMPLE / "coco" / "instances_train2017.json", "--images",
               SAMPLE / "coco" / "images", "--out", work / "objects")
        occgen("compose", "--faces", SAMPLE / "faces", "--objects", work / "objects", "--out", work / "scenes",
               "--num", 2000, "--seed", 1, "--workers", 2)
        occgen("render", "--scenes", work / "scenes", "--out", work / "pairs", "--workers", 2)
    from occgen import formats, storage
    from occgen.formats.parquet import _arrow_owned

    entries = formats.shard_entries(work / "pairs")
    blobs = [storage.read_member(e["path"], "shard") for e in entries]
    size = sum(map(len, blobs)) / 1e6
    plain = best_of(lambda: [pq.ParquetFile(pa.BufferReader(b)).read() for b in blobs], 5)
    owned = best_of(lambda: [pq.ParquetFile(pa.BufferReader(_arrow_owned(b))).read() for b in blobs], 5)
    print(f"shard decode, {size:.0f} MB in {len(blobs)} shards: from Python's bytes {plain:.3f} s, "
          f"from Arrow's copy {owned:.3f} s ({owned / plain:.2f}x)")

    from occgen.train import arrays
    from occgen.train.mr import load_pairs

    load_pairs(str(work / "pairs"), 64, str(work / "cache"))  # made once
    (folder,) = (work / "cache").iterdir()
    files = sum(p.stat().st_size for p in folder.iterdir()) / 1e6

    def unchecked():
        with np.load(folder / "meta.npz") as meta:
            out = {k: meta[k] for k in meta.files}
        for p in folder.glob("*.npy"):
            out[p.stem] = np.load(p, mmap_mode="r")
        return out

    floor = best_of(unchecked, 5)
    checked = best_of(lambda: arrays._read(folder), 5)
    whole = best_of(lambda: load_pairs(str(work / "pairs"), 64, str(work / "cache")), 5)
    print(f"training cache, {files:.0f} MB: unchecked {floor:.3f} s, with its digest {checked:.3f} s, "
          f"load_pairs with the values checked {whole:.3f} s")

    import torch

    from occgen.models.checkpoints import load_mr
    from occgen.train import MrConfig, train_mr

    if not (work / "models" / "mr.pt").exists():
        train_mr(MrConfig(data=str(work / "pairs"), epochs=1, cache=str(work / "cache")), str(work / "models" / "mr.pt"))
    data = (work / "models" / "mr.pt").read_bytes()
    raw = best_of(lambda: torch.load(io.BytesIO(data), map_location="cpu", weights_only=True), 5)
    full = best_of(lambda: load_mr(str(work / "models" / "mr.pt")), 5)
    print(f"MR checkpoint, {len(data) / 1e6:.1f} MB: torch.load {raw * 1e3:.1f} ms, load_mr (checked, built) "
          f"{full * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
