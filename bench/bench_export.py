"""export --format webdataset: samples/s on one core, and the tar shards' bytes against the Parquet
source.

    python bench/bench_export.py [--num 300] [--repeat 3]

Composes ``--num`` scenes from the shipped sample and renders their pairs (slim rows, 3 trials),
then exports, in one process: the scenes, the slim pairs, and the pairs joined with their scenes
(``--join-scenes``). Each export is run ``--repeat`` times and the best kept. The tar members are
the stored image bytes as they are: the raw PNG mask and occluder columns, which the Parquet
shards compress with zstd, are stored uncompressed in the tar.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from occgen import formats  # noqa: E402
from occgen.runtime.engine import one_thread_per_library  # noqa: E402
from occgen.stages.compose import ComposeConfig, compose  # noqa: E402
from occgen.stages.export import export as export_webdataset  # noqa: E402
from occgen.stages.extract import ExtractConfig, extract  # noqa: E402
from occgen.stages.render import RenderConfig, render  # noqa: E402

SAMPLE = ROOT / "occgen" / "sample"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--num", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    try:
        extract(ExtractConfig(annotations=str(SAMPLE / "coco" / "instances_train2017.json"),
                              images=str(SAMPLE / "coco" / "images")), str(tmp / "objects"))
        compose(ComposeConfig(faces=str(SAMPLE / "faces"), objects=str(tmp / "objects"), num=args.num,
                              samples_per_shard=100), str(tmp / "scenes"), cache_dir=str(tmp / "cache"))
        render(RenderConfig(scenes=str(tmp / "scenes")), str(tmp / "pairs"))
        result = {}
        for name, folder, join in (("scenes", tmp / "scenes", None), ("pairs (slim)", tmp / "pairs", None),
                                   ("pairs joined with their scenes", tmp / "pairs", tmp / "scenes")):
            times = []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                record = export_webdataset(str(folder), str(tmp / "out"), "webdataset", 1000, str(join) if join else None,
                                           overwrite=True)
                times.append(time.perf_counter() - t0)
            parquet = sum(e["bytes"] for e in formats.read_manifest(folder)["shards"])
            if join:
                parquet += sum(e["bytes"] for e in formats.read_manifest(join)["shards"])
            result[name] = {"samples": record["samples"], "samples_per_s": round(record["samples"] / min(times), 1),
                            "tar_bytes": record["bytes"], "parquet_bytes": parquet,
                            "tar_over_parquet": round(record["bytes"] / parquet, 2)}
        print(json.dumps(result, indent=1))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    with one_thread_per_library():
        import webdataset  # noqa: F401  (its import, which loads PyTorch, is not the export's cost)
        main()
