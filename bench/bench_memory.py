"""Memory of extract and compose at 1, 2 and 4 workers, on COCO-sized and MS1M-sized inputs.

    python bench/bench_memory.py [--images 10000,118000] [--keys 200000,5800000] [--workers 1,2,4]
                                 [--seconds 60] [--code DIR]

Inputs, generated once into ``--work`` from the shipped sample:

* an annotation file of ``N`` images: the sample's COCO train file repeated (new image and
  annotation ids, the same photos), about 7 annotations an image as in train2017;
* a RecordIO of 200,000 face records (the sample's aligned faces repeated, one identity per
  source photo) and an index of ``K`` keys over it (key ``k`` points at record ``k mod 200,000``),
  the shape of MS1M's 5.8M-key index; compose draws from every key.

Each run is a fresh ``python -c`` process running the stage (extract of the whole file, or compose
of ``--num`` samples), stopped after ``--seconds``.  The whole process tree (the main process, the
fork server and every worker) is sampled every 0.2 s: the sum of RSS over the tree, and the sum of
PSS (proportional set size: a page shared by k processes counts 1/k in each; RSS counts it in
every one).  Printed: peak tree RSS and PSS per run, and the ratio of 4 workers to 1.

``--code DIR`` runs the stages from another checkout (say, a ``git worktree`` of an older commit)
to compare.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SAMPLE = ROOT / "occgen" / "sample"
RECORDS = 200_000


def coco_file(out: Path, images: int) -> Path:
    path = out / f"instances-{images}.json"
    if path.is_file():
        return path
    src = json.loads((SAMPLE / "coco" / "instances_train2017.json").read_text())
    anns_of: dict[int, list] = {}
    for a in src["annotations"]:
        anns_of.setdefault(a["image_id"], []).append(a)
    base = [im for im in src["images"] if im["id"] in anns_of]
    per_image = 7  # train2017: 860K annotations on 118K images
    out_images, out_anns, next_ann = [], [], 1
    for i in range(images):
        im = base[i % len(base)]
        out_images.append(dict(im, id=i + 1))
        for a in (anns_of[im["id"]] * per_image)[:per_image]:
            out_anns.append(dict(a, id=next_ann, image_id=i + 1))
            next_ann += 1
    data = {"images": out_images, "annotations": out_anns, "categories": src["categories"]}
    path.write_text(json.dumps(data))
    return path


def recordio(out: Path, keys: int) -> Path:
    from occgen.inputs.faces.recordio import IRHeader, pack_item, pack_record

    folder = out / f"rec-{keys}"
    if (folder / "train.idx").is_file():
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    base = out / "rec-base"
    if not (base / "offsets.txt").is_file():
        base.mkdir(parents=True, exist_ok=True)
        photos = sorted(p for p in (SAMPLE / "faces").rglob("*.jpg"))
        offsets = []
        with open(base / "train.rec", "wb") as f:
            for k in range(RECORDS):
                offsets.append(f.tell())
                f.write(pack_record(pack_item(IRHeader(0, float(k % len(photos)), k, 0),
                                              photos[k % len(photos)].read_bytes())))
        (base / "offsets.txt").write_text("\n".join(map(str, offsets)))
    offsets = (base / "offsets.txt").read_text().split("\n")
    (folder / "train.rec").unlink(missing_ok=True)
    os.link(base / "train.rec", folder / "train.rec")
    with open(folder / "train.idx", "w") as f:
        for k in range(keys):
            f.write(f"{k}\t{offsets[k % RECORDS]}\n")
    return folder


def objects(out: Path) -> Path:
    from occgen.stages.extract import ExtractConfig, extract

    folder = out / "objects"
    if not (folder / "_manifest.json").is_file():
        extract(ExtractConfig(annotations=str(SAMPLE / "coco" / "instances_train2017.json"),
                              images=str(SAMPLE / "coco" / "images")), str(folder))
    return folder


def tree(pid: int) -> list[int]:
    """``pid`` and all its descendants."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                ppid = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += children.get(p, [])
    return out


def memory(pids: list[int]) -> tuple[int, int]:
    """(sum of RSS, sum of PSS) over ``pids``, in bytes."""
    rss = pss = 0
    for p in pids:
        try:
            for line in Path(f"/proc/{p}/smaps_rollup").read_text().splitlines():
                if line.startswith("Rss:"):
                    rss += int(line.split()[1]) * 1024
                elif line.startswith("Pss:"):
                    pss += int(line.split()[1]) * 1024
        except OSError:
            continue
    return rss, pss


def measure(code: str, seconds: float, cwd: Path, path: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(path))
    started = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=cwd, env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    peak_rss = peak_pss = 0
    procs = 0
    while proc.poll() is None and time.perf_counter() - started < seconds:
        pids = tree(proc.pid)
        rss, pss = memory(pids)
        peak_rss, peak_pss, procs = max(peak_rss, rss), max(peak_pss, pss), max(procs, len(pids))
        time.sleep(0.2)
    finished = proc.poll() is not None
    if not finished:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    if finished and proc.returncode:
        raise SystemExit(f"the run failed:\n{proc.stderr.read()[-2000:]}")
    return {"peak_rss_mb": round(peak_rss / 2**20), "peak_pss_mb": round(peak_pss / 2**20), "processes": procs,
            "seconds": round(time.perf_counter() - started, 1), "finished": finished}


def measure_command(argv: list, seconds: float, cwd: Path, path: Path) -> dict:
    """:func:`measure` of one ``occgen`` command (its arguments ``argv``) in a fresh process."""
    code = "import sys; from occgen.cli.main import cli; sys.argv = ['occgen'] + %r; cli()" % [str(a) for a in argv]
    return measure(code, seconds, cwd, path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--images", default="10000,118000")
    ap.add_argument("--keys", default="200000,5800000")
    ap.add_argument("--workers", default="1,2,4")
    ap.add_argument("--num", type=int, default=4000, help="compose samples a run")
    ap.add_argument("--seconds", type=float, default=60)
    ap.add_argument("--work", default="/tmp/occgen-bench-memory")
    ap.add_argument("--code", default=str(ROOT), help="checkout whose occgen runs the stages")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    workers = [int(w) for w in args.workers.split(",")]
    results = []

    def run_stage(stage: str, size: int, call: str) -> None:
        """``call`` (the stage's function call, with ``{out}`` and ``{workers}``) at every worker count."""
        for w in workers:
            out = work / f"out-{stage}-{size}-{w}"
            code = (f"import shutil; shutil.rmtree({str(out)!r}, ignore_errors=True)\n"
                    f"from occgen.{stage} import *\n" + call.format(out=repr(str(out)), workers=w))
            m = measure(code, args.seconds, work, Path(args.code))
            results.append({"stage": stage, "size": size, "workers": w, **m})
            print(f"{stage:8} {size:>9} {w} workers: tree RSS {m['peak_rss_mb']:6} MB, tree PSS "
                  f"{m['peak_pss_mb']:6} MB, {m['processes']} processes, {m['seconds']} s"
                  f"{'' if m['finished'] else ' (stopped)'}", flush=True)

    for images in [int(v) for v in args.images.split(",") if v]:
        ann = coco_file(work, images)
        run_stage("extract", images, f"extract(ExtractConfig(annotations={str(ann)!r}, "
                                     f"images={str(SAMPLE / 'coco' / 'images')!r}), {{out}}, workers={{workers}})")
    if args.keys:
        objs = objects(work)
    for keys in [int(v) for v in args.keys.split(",") if v]:
        rec = recordio(work, keys)
        run_stage("compose", keys, f"compose(ComposeConfig(faces={str(rec)!r}, objects={str(objs)!r}, "
                                   f"num={args.num}, samples_per_shard=250), {{out}}, workers={{workers}})")
    print()
    print("| stage | input | tree RSS 1 / 2 / 4 workers (MB) | tree PSS 1 / 2 / 4 workers (MB) | PSS 4 / 1 | RSS 4 / 1 |")
    print("|---|---|---|---|---|---|")
    for stage, size in dict.fromkeys((r["stage"], r["size"]) for r in results):
        rs = {r["workers"]: r for r in results if r["stage"] == stage and r["size"] == size}
        def ratio(k, rs=rs):
            return f"{rs[4][k] / rs[1][k]:.2f}" if 1 in rs and 4 in rs else ""

        print(f"| {stage} | {size:,} | {' / '.join(str(rs[w]['peak_rss_mb']) for w in sorted(rs))} | "
              f"{' / '.join(str(rs[w]['peak_pss_mb']) for w in sorted(rs))} | {ratio('peak_pss_mb')} | "
              f"{ratio('peak_rss_mb')} |")


if __name__ == "__main__":
    main()
