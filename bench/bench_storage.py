"""What object storage costs: compose and render with every input and output on the local disk,
against every input and output in an S3 bucket (moto's server on 127.0.0.1, a separate process).

    python bench/bench_storage.py [--num 600] [--workers 1,2]

Each case runs the ``occgen`` command in a subprocess, as a user would, and samples its whole
process tree's PSS (not the S3 server's) every 0.2 s.  The server is local, so the figures are
the storage layer's own cost (staging, upload, listing, reading back with sha256 checks, HTTP),
not a network's.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_memory import memory, tree  # noqa: E402

SAMPLE = ROOT / "occgen" / "sample"


def run(args: list[str], env: dict) -> dict:
    started = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "occgen.cli.main", *map(str, args)], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    peak = 0
    while proc.poll() is None:
        peak = max(peak, memory(tree(proc.pid))[1])
        time.sleep(0.2)
    if proc.returncode:
        raise SystemExit(f"occgen {' '.join(map(str, args))} failed:\n{proc.stderr.read()[-2000:]}")
    return {"seconds": round(time.perf_counter() - started, 2), "peak_pss_mb": round(peak / 2**20)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--num", type=int, default=600)
    ap.add_argument("--workers", default="1,2")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="occgen-bench-storage-"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, AWS_ACCESS_KEY_ID="bench", AWS_SECRET_ACCESS_KEY="bench", AWS_DEFAULT_REGION="us-east-1",
               AWS_ENDPOINT_URL=f"http://127.0.0.1:{port}", OCCGEN_PROGRESS="none", OCCGEN_CACHE_DIR=str(tmp / "cache"))
    server = subprocess.Popen([str(Path(sys.executable).with_name("moto_server")), "-p", str(port)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        import boto3

        for _ in range(100):
            try:
                c = boto3.client("s3", endpoint_url=env["AWS_ENDPOINT_URL"], region_name="us-east-1",
                                 aws_access_key_id="bench", aws_secret_access_key="bench")
                c.create_bucket(Bucket="bench")
                break
            except Exception:  # noqa: BLE001 - the server is still starting
                time.sleep(0.1)
        for p in sorted((SAMPLE / "faces").rglob("*")):
            if p.is_file():
                c.put_object(Bucket="bench", Key=f"faces/{p.relative_to(SAMPLE / 'faces').as_posix()}", Body=p.read_bytes())
        extract = ["extract", "--annotations", SAMPLE / "coco" / "instances_train2017.json", "--images",
                   SAMPLE / "coco" / "images"]
        run(extract + ["--out", tmp / "objects"], env)
        run(extract + ["--out", "s3://bench/objects"], env)
        results = []
        for w in [int(x) for x in args.workers.split(",")]:
            for where, faces, objects, out in (("local disk", SAMPLE / "faces", tmp / "objects", str(tmp / f"w{w}")),
                                               ("S3 bucket", "s3://bench/faces", "s3://bench/objects", f"s3://bench/w{w}")):
                compose = run(["compose", "--faces", faces, "--objects", objects, "--num", args.num,
                               "--samples-per-shard", 100, "--workers", w, "--out", f"{out}/scenes"], env)
                render = run(["render", "--scenes", f"{out}/scenes", "--workers", w, "--out", f"{out}/pairs"], env)
                results.append({"where": where, "workers": w, "compose": compose, "render": render})
        for r in results:
            base = next(b for b in results if b["workers"] == r["workers"] and b["where"] == "local disk")
            for stage in ("compose", "render"):
                r[stage]["time_vs_local"] = round(r[stage]["seconds"] / base[stage]["seconds"], 2)
        print(json.dumps({"num": args.num, "results": results}, indent=1))
    finally:
        server.terminate()
        server.wait()
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
