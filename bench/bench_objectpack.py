"""What checking an object pack costs: a pack found in the cache folder is read whole and its body
hashed (sha256) against the digest its maker wrote, before compose or eval uses it.

    python bench/bench_objectpack.py [--objects 129000] [--scenes 200] [--repeat 3]

The pack is made from the shipped sample's real objects (extracted here), repeated until it holds
``--objects`` of them: COCO train2017 gives about 129K, so the default is a pack of the paper's
size.  Measured in one run, on one core, with the pack in the page cache (a pack compose has just
made, or read once, is):

* open: the header and the offsets, which is all compose read before the check;
* verify: the whole body read and hashed (the check), in seconds and in MB/s;
* make: writing the pack from the objects' PNG bytes, which a failed check costs (plus reading the
  objects' shards, not counted);
* compose: one scene of compose on the sample (its shard function, Parquet included), so the check
  reads as a number of scenes.

* planner: the bank's ``open_pack`` as the process that plans a run calls it (the check included);
* worker: the same call in a copy of the bank, as a worker on the same node makes it: the file is
  the one its planner checked (same inode, size and times), so it is not read again.

So a run pays one check per node, whatever its number of workers.
"""

from __future__ import annotations

import argparse
import atexit
import dataclasses
import hashlib
import itertools
import json
import pickle
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from timing import best_of  # noqa: E402

from occgen.inputs.objectpack import ObjectPack, write_pack  # noqa: E402
from occgen.inputs.objects import ObjectBank  # noqa: E402
from occgen.models.device import cpu_description  # noqa: E402
from occgen.runtime import output  # noqa: E402
from occgen.runtime.engine import one_thread_per_library  # noqa: E402
from occgen.runtime.stage import stage_of_table  # noqa: E402
from occgen.stages.compose import ComposeConfig  # noqa: E402
from occgen.stages.compose import prepare as prepare_compose  # noqa: E402
from occgen.stages.extract import ExtractConfig, extract  # noqa: E402

SAMPLE = ROOT / "occgen" / "sample"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--objects", type=int, default=129_000, help="objects in the pack (COCO train2017: about 129K)")
    ap.add_argument("--scenes", type=int, default=200, help="scenes of compose timed, for the comparison")
    ap.add_argument("--repeat", type=int, default=3, help="timings of each measure; the best is kept")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    atexit.register(shutil.rmtree, tmp, True)
    with one_thread_per_library():
        extract(ExtractConfig(annotations=str(SAMPLE / "coco" / "instances_train2017.json"),
                              images=str(SAMPLE / "coco" / "images")), str(tmp / "objects"))
        cfg = ComposeConfig(faces=str(SAMPLE / "faces"), objects=str(tmp / "objects"), num=args.scenes,
                            samples_per_shard=args.scenes)
        task = prepare_compose(cfg, str(tmp / "scenes"))
        bank = task.objects
        bank.open_pack(tmp)
        pngs = [bank.png(j) for j in range(len(bank))]
        out = output.open_output(tmp / "scenes", stage_of_table("scenes"), cfg.to_dict(), 1)

        def one_compose():
            entry, _ = task(0)
            out.record(entry, {})

        compose_s = best_of(one_compose, args.repeat) / args.scenes

        big = ObjectBank(ids=[f"o{j}" for j in range(args.objects)], categories=["x"] * args.objects,
                         folder=str(tmp / "objects"), split="train", fingerprint=hashlib.sha256(b"bench").digest())
        path = big.pack_path(tmp)
        blobs = lambda: itertools.islice(itertools.cycle(pngs), args.objects)  # noqa: E731
        make_s = best_of(lambda: write_pack(path, big.fingerprint, args.objects, blobs()), args.repeat)
        size = path.stat().st_size
        open_s = best_of(lambda: ObjectPack(path).close(), args.repeat)
        pack = ObjectPack(path)
        verify_s = best_of(pack.verify, args.repeat)
        pack.close()
        planner_s = best_of(lambda: dataclasses.replace(big, checked=None).open_pack(tmp), args.repeat)
        big.open_pack(tmp)
        worker_s = best_of(lambda: pickle.loads(pickle.dumps(big)).open_pack(tmp), args.repeat)
    result = {
        "cpu": cpu_description(),
        "objects": args.objects,
        "pack_mb": round(size / 1e6, 1),
        "mean_object_kb": round(size / args.objects / 1e3, 1),
        "open_s": round(open_s, 4),
        "verify_s": round(verify_s, 3),
        "verify_mb_per_s": round(size / 1e6 / verify_s),
        "make_s": round(make_s, 3),
        "planner_open_s": round(planner_s, 3),
        "worker_open_s": round(worker_s, 4),
        "compose_scene_s": round(compose_s, 5),
        "verify_in_scenes": round(verify_s / compose_s),
    }
    print(json.dumps(result, indent=1))
    print(f"checking a pack of {args.objects:,} objects ({size / 1e6:,.0f} MB) takes {verify_s:.2f} s on one core "
          f"({size / 1e6 / verify_s:,.0f} MB/s), where opening it without the check takes {open_s * 1e3:.1f} ms: "
          f"as long as composing {verify_s / compose_s:,.0f} scenes ({compose_s * 1e3:.1f} ms each); "
          f"making the pack again takes {make_s:.2f} s. A run's planner opens it in {planner_s:.2f} s (the check), "
          f"each worker on its node in {worker_s * 1e3:.1f} ms (the file it checked)")


if __name__ == "__main__":
    main()
