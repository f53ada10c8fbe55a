"""A cost model of the whole pipeline, from rates measured here, and its check by a real run.

    python bench/bench_cost.py [--small 2000] [--large 12000] [--photos 200,2400] [--workers 2] [--work DIR]
                               [--check N] [--check-epochs 1] [--check-from FILE]
                               [--fit-epochs 5] [--reuse] [--rates FILE] [--write]

Every stage runs as its own ``occgen`` command, in the paper's order, on ``lfw-train``'s photos
(``../shared/data``) and the objects of ``coco-tiny``: extract, compose, render, embed, train
apdc, ``render --apdc`` and train mr, with ``--workers`` where a stage takes it and default
settings otherwise.  Each stage's time is fitted to what it does:

* extract: ``a + b * photos`` (an annotation file of the shipped sample's COCO photos repeated,
  seven annotations a photo as in train2017, at two sizes);
* compose: ``a + f * faces aligned + b * scenes``: ``a`` and ``b`` from runs on the shipped
  sample's aligned crops (nothing to align), ``f`` one face's dlib alignment (every lfw-train
  photo, timed in ``--workers`` processes at once, as compose's workers align), and a worker
  aligns each face it draws once (its face cache keeps it).  lfw-train's photos are aligned so;
  the paper's MS-Celeb crops need none;
* render, embed, ``render --apdc``: ``a + b * scenes``;
* train apdc and train mr: ``a + c * scenes + b * scenes * epochs`` (reading and caching the
  inputs once, then each epoch), from runs at two sizes of one epoch and one of ``--fit-epochs``
  at the larger size, each training with its own empty cache.

The model then gives each stage's core-hours at the paper's scale (5,084,127 MS-Celeb faces, one
scene each, 129K COCO train objects from 118K photos, the trainings' default epochs) and the wall
time on this 2-core machine, on one 16-core machine and on a 10-node Ray cluster of 16-core nodes
reading and writing a bucket.  ``--check N`` then runs the whole pipeline at ``N`` scenes
(``--check-epochs`` of each training) and sets each stage's time beside the model's forecast.

``--write`` puts the tables in docs/PERFORMANCE.md (blocks ``cost:model`` and ``cost:check``)
and the fitted rates in docs/cost-model.json.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT / "scripts"))
DATA = ROOT.parent / "shared" / "data"
FACES = DATA / "lfw-train"
COCO = DATA / "coco-tiny"
DOC = ROOT / "docs" / "PERFORMANCE.md"
RATES = ROOT / "docs" / "cost-model.json"

#: the paper's training set: MS-Celeb faces (one scene each), COCO train2017's photos
PAPER = {"faces": 5_084_127, "photos": 118_287}
#: trial moves rendered per scene (render's default), so pairs per scene
TRIALS = 3
STAGES = ("extract", "compose", "render", "embed", "train apdc", "render --apdc", "train mr")
#: the clusters the model is read for: cores per machine and machines
MACHINES = (("this machine (2 cores)", 2, 1), ("one 16-core machine", 16, 1), ("10 Ray nodes of 16 cores", 16, 10))
#: the share of its cores a training keeps busy past the 2 measured here: PyTorch's intra-op
#: threads on small networks, assumed, not measured (no machine with more cores was at hand)
TRAIN_THREAD_EFFICIENCY = 0.5


def run(argv: list, work: Path) -> dict:
    """One ``occgen`` command in a fresh process: its seconds and the tree's peak PSS."""
    from bench_memory import measure_command

    m = measure_command(argv, 4 * 3600, work, ROOT)
    if not m["finished"]:
        raise SystemExit(f"occgen {' '.join(map(str, argv[:2]))} did not finish")
    return m


def distinct_per_worker(scenes: int, faces: int, workers: int) -> float:
    """Faces a worker aligns: the distinct faces among its share of uniform draws (the shards are
    shared among the workers, at most one worker a shard)."""
    from occgen.stages.compose import ComposeConfig

    shard = ComposeConfig.__dataclass_fields__["samples_per_shard"].default  # the unit a worker takes
    busy = min(workers, math.ceil(scenes / shard))
    return faces * (1 - (1 - 1 / faces) ** (scenes / busy))


def _align_some(indices: list[int]) -> float:
    from occgen.inputs.faces import open_faces

    faces = open_faces(str(FACES))
    faces.get(indices[0])  # loading dlib and its models, left out
    t0 = time.perf_counter()
    for i in indices[1:]:
        try:
            faces.get(i)
        except Exception:  # noqa: BLE001 - a photo without a face costs its detection too
            pass
    return (time.perf_counter() - t0) / (len(indices) - 1)


def align_seconds(workers: int, count: int | None = None) -> float:
    """One lfw-train photo's alignment as compose's workers see it: ``count`` photos (by default
    all of them) spread evenly over the folder (some need the CNN detector after the HOG one finds nothing), shared
    among ``workers`` processes aligning at once, as compose's workers do."""
    import multiprocessing

    n = sum(1 for _ in FACES.glob("*/*.jpg"))
    count = min(n, count or n)
    spread = [round(k * (n - 1) / (count - 1)) for k in range(count)]
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        return sum(pool.map(_align_some, [spread[k::workers] for k in range(workers)])) / workers


class Pipeline:
    """The pipeline's commands at one size, in a folder of their own."""

    def __init__(self, work: Path, workers: int):
        self.work, self.w = work, ["--workers", str(workers)]

    def extract(self, photos: int | None) -> dict:
        from bench_memory import coco_file

        if photos is None:  # the real objects every run composes from
            ann, out = COCO / "annotations.json", self.work / "objects"
        else:
            ann, out = coco_file(self.work, photos), self.work / f"objects-{photos}"  # the sample's photos repeated
        images = COCO / "images" if photos is None else ROOT / "occgen" / "sample" / "coco" / "images"
        return run(["extract", "--annotations", ann, "--images", images, "--out", out, *self.w], self.work)

    def compose_aligned(self, scenes: int) -> float:
        """compose on the shipped sample's aligned crops (nothing to align): its seconds."""
        out = self.work / f"aligned-{scenes}"
        shutil.rmtree(out, ignore_errors=True)
        m = run(["compose", "--faces", ROOT / "occgen" / "sample" / "faces", "--objects", self.work / "objects",
                 "--num", scenes, "--out", out, *self.w], self.work)
        print(f"  compose of {scenes} scenes on aligned crops: {m['seconds']} s", flush=True)
        return m["seconds"]

    def stages(self, scenes: int, epochs: int, tag: str) -> dict:
        """compose to train mr at ``scenes`` with ``epochs`` of each training: seconds by stage."""
        d = self.work / tag
        shutil.rmtree(d, ignore_errors=True)
        for cache in ("cache-apdc", "cache-mr"):  # each training's own, empty
            (d / cache).mkdir(parents=True)
        e = ["--epochs", str(epochs)]
        steps = [
            ("compose", ["compose", "--faces", FACES, "--objects", self.work / "objects", "--num", scenes,
                         "--out", d / "scenes", *self.w]),
            ("render", ["render", "--scenes", d / "scenes", "--out", d / "pairs", *self.w]),
            ("embed", ["embed", "--pairs", d / "pairs", "--out", d / "features", *self.w]),
            ("train apdc", ["train", "apdc", "--pairs", d / "pairs", "--features", d / "features", *e,
                            "--cache", d / "cache-apdc", "--out", d / "models"]),
            ("render --apdc", ["render", "--scenes", d / "scenes", "--apdc", d / "models" / "apdc.pt",
                               "--features", d / "features", "--out", d / "pairs_apdc", *self.w]),
            ("train mr", ["train", "mr", "--pairs", d / "pairs_apdc", *e, "--cache", d / "cache-mr",
                          "--out", d / "models"]),
        ]
        out = {}
        for name, argv in steps:
            m = run(argv, self.work)
            out[name] = m
            print(f"  {tag} {name}: {m['seconds']} s, tree PSS {m['peak_pss_mb']} MB", flush=True)
        return out

    def training(self, scenes_tag: str, epochs: int, tag: str) -> dict:
        """Both trainings again on the folders of ``scenes_tag``, at ``epochs``, with fresh caches."""
        d, t = self.work / scenes_tag, self.work / tag
        shutil.rmtree(t, ignore_errors=True)
        for cache in ("cache-apdc", "cache-mr"):
            (t / cache).mkdir(parents=True)
        e = ["--epochs", str(epochs)]
        out = {"train apdc": run(["train", "apdc", "--pairs", d / "pairs", "--features", d / "features", *e,
                                  "--cache", t / "cache-apdc", "--out", t / "models"], self.work),
               "train mr": run(["train", "mr", "--pairs", d / "pairs_apdc", *e, "--cache", t / "cache-mr",
                                "--out", t / "models"], self.work)}
        for name, m in out.items():
            print(f"  {tag} {name}: {m['seconds']} s", flush=True)
        return out


def fit(args) -> dict:
    """Measure each stage at two sizes (the trainings at two epoch counts too) and fit the model.
    The seconds measured are kept in ``--work`` (fit-seconds.json); ``--reuse`` measures only
    what that file lacks."""
    work = Path(args.work)
    kept = work / "fit-seconds.json"
    raw = json.loads(kept.read_text()) if args.reuse and kept.is_file() else {}
    p = Pipeline(work, args.workers)
    small, large, more = args.small, args.large, args.fit_epochs

    def measured(key, how):
        if key not in raw:
            raw[key] = how()
            kept.write_text(json.dumps(raw, indent=1))
        return raw[key]

    def seconds(stages: dict) -> dict:
        return {k: v["seconds"] for k, v in stages.items()}

    if not (work / "objects" / "_manifest.json").is_file():
        p.extract(None)
    ex = {int(n): t for n, t in measured(f"extract {args.photos}",
                                         lambda: {n: p.extract(n)["seconds"] for n in args.photos}).items()}
    align = measured("align", lambda: align_seconds(args.workers))
    print(f"one face's alignment: {align * 1e3:.1f} ms", flush=True)
    # compose's own work, apart from aligning: on the shipped sample's aligned crops
    crops = measured(f"compose aligned {small},{large}", lambda: {n: p.compose_aligned(n) for n in (small, large)})
    s = measured(f"n{small}", lambda: seconds(p.stages(small, 1, f"n{small}")))
    big = measured(f"n{large}", lambda: seconds(p.stages(large, 1, f"n{large}")))
    two = measured(f"n{large}-e{more}", lambda: seconds(p.training(f"n{large}", more, f"n{large}-e{more}")))

    def line(t1, t2, n1, n2):
        b = (t2 - t1) / (n2 - n1)
        return {"a": t1 - b * n1, "b": b}

    (n1, n2), (e1, e2) = sorted(ex), (small, large)
    model = {"extract": dict(line(ex[n1], ex[n2], n1, n2), unit="photo")}
    crops = {int(n): t for n, t in crops.items()}  # keys kept as JSON strings
    model["compose"] = dict(line(crops[small], crops[large], e1, e2), unit="scene", align=align)
    for name in ("render", "embed", "render --apdc"):
        model[name] = dict(line(s[name], big[name], e1, e2), unit="scene")
    for name in ("train apdc", "train mr"):
        per_epoch = (two[name] - big[name]) / (e2 * (more - 1))  # b: a scene's share of an epoch
        once = line(s[name] - per_epoch * e1, big[name] - per_epoch * e2, e1, e2)  # a + c * scenes
        model[name] = {"a": once["a"], "c": once["b"], "b": per_epoch, "unit": "scene-epoch"}
    from occgen.models.device import cpu_description

    return {"measured": datetime.date.today().isoformat(), "cpu": cpu_description(), "workers": args.workers,
            "sizes": [small, large], "lfw_train_faces": sum(1 for _ in FACES.glob("*/*.jpg")), "stages": model,
            "seconds": raw}


def forecast(model: dict, name: str, scenes: int, epochs: int, *, photos: int = 0, aligned_faces: float = 0.0) -> float:
    """The model's seconds for stage ``name`` on this machine."""
    m = model["stages"][name]
    if name == "extract":
        return m["a"] + m["b"] * photos
    if name == "compose":
        return m["a"] + m["align"] * aligned_faces + m["b"] * scenes
    if name.startswith("train"):
        return m["a"] + m["c"] * scenes + m["b"] * scenes * epochs
    return m["a"] + m["b"] * scenes


def default_epochs() -> dict:
    from occgen.train import ApdcConfig, MrConfig

    return {"train apdc": ApdcConfig.__dataclass_fields__["epochs"].default,
            "train mr": MrConfig.__dataclass_fields__["epochs"].default}


def model_table(model: dict) -> str:
    """Each stage at the paper's scale: its rate, core-hours, and wall time on each machine."""
    cores_here = model["workers"]
    epochs = default_epochs()
    n, photos = PAPER["faces"], PAPER["photos"]
    rows, totals = [], [0.0] * (1 + len(MACHINES))
    for name in STAGES:
        m = model["stages"][name]
        e = epochs.get(name, 1)
        work_s = max(1e-9, forecast(model, name, n, e, photos=photos) - m["a"])  # the per-unit work, start-up apart
        core_h = work_s * cores_here / 3600
        units = photos if name == "extract" else n * (e if name.startswith("train") else 1)
        rate = units / (work_s * cores_here)
        walls = []
        for _, cores, nodes in MACHINES:
            if name.startswith("train"):  # one process: its threads on one machine, whatever the nodes
                speedup = 1 + (cores - cores_here) / cores_here * TRAIN_THREAD_EFFICIENCY if cores > cores_here else 1
                walls.append(work_s / speedup)
            else:  # shards spread over every core of every node
                walls.append(work_s * cores_here / (cores * nodes))
        totals[0] += core_h
        for i, w in enumerate(walls):
            totals[i + 1] += w
        unit = m["unit"] + "s"
        rows.append(f"| {name} | {rate:,.0f} {unit}/s | {units:,} {unit} | {core_h:,.1f} | "
                    + " | ".join(_hours(w) for w in walls) + " |")
    head = ("| stage | rate per core | work | core-hours | " + " | ".join(m[0] for m in MACHINES) + " |\n"
            + "|---|---|---|---|" + "---|" * len(MACHINES) + "\n")
    total = f"| all | | | {totals[0]:,.1f} | " + " | ".join(_hours(w) for w in totals[1:]) + " |"
    lines = [f"*Generated by `python bench/bench_cost.py` on {model['measured']}: rates fitted from runs of "
             f"{model['sizes'][0]:,} and {model['sizes'][1]:,} lfw-train scenes with {model['workers']} workers, "
             f"{model['cpu']}, 2 cores. The paper's scale: {n:,} MS-Celeb faces (aligned crops: no alignment), "
             f"one scene each, {TRIALS} trials a scene, COCO train2017's {photos:,} photos, "
             f"{epochs['train apdc']} epochs of the APDC and {epochs['train mr']} of the MR.*", "",
             head + "\n".join(rows) + "\n" + total]
    return "\n".join(lines)


def _hours(seconds: float) -> str:
    if seconds < 60:
        return f"{seconds:.0f} s"
    return f"{seconds / 3600:,.1f} h" if seconds >= 3600 else f"{seconds / 60:,.0f} min"


def check(model: dict, args) -> str:
    """Run the whole pipeline at ``--check`` scenes (or take runs measured before) and set each
    stage beside the forecast, one column a run."""
    from occgen.models.device import cpu_description

    n, e = args.check, args.check_epochs
    if args.check_from:  # runs measured before, set beside this model
        runs = [json.loads(Path(f).read_text()) for f in args.check_from.split(",")]
    else:
        started = time.perf_counter()
        stages = Pipeline(Path(args.work), args.workers).stages(n, e, f"check-{n}")
        runs = [dict(stages, wall=time.perf_counter() - started, cpu=cpu_description(),
                     date=datetime.date.today().isoformat())]
        (Path(args.work) / f"check-{n}-e{e}.json").write_text(json.dumps(runs[0], indent=1))
    aligned = distinct_per_worker(n, model["lfw_train_faces"], args.workers)
    rows, within = [], [0] * len(runs)
    for name in STAGES[1:]:
        f = forecast(model, name, n, e, aligned_faces=aligned)
        cells = []
        for k, measured in enumerate(runs):
            t = measured[name]["seconds"]
            within[k] += abs(t / f - 1) <= 0.2
            cells.append(f"{t:,.0f} ({t / f - 1:+.0%})")
        pss = max(measured[name]["peak_pss_mb"] for measured in runs)
        rows.append(f"| {name} | {f:,.0f} | " + " | ".join(cells) + f" | {pss:,} |")
    head = ("| stage | forecast s | " + " | ".join(f"run {k + 1}: measured s (against forecast)" for k in range(len(runs)))
            + " | peak tree PSS MB |\n|---|---|" + "---|" * len(runs) + "---|\n")
    told = "; ".join(f"run {k + 1} {r['wall'] / 60:.0f} minutes in all, {within[k]} of {len(rows)} stages within 20%"
                     for k, r in enumerate(runs))
    return (f"*Generated by `python bench/bench_cost.py --check {n} --check-epochs {e}` (runs measured before: "
            f"`--check-from`) against the model fitted on "
            f"{model['measured']}: {n:,} lfw-train scenes, {e} epoch(s) of each training, {args.workers} workers, "
            f"{runs[0]['cpu']}, 2 cores, each run on {', '.join(r['date'] for r in runs)}; {told}.*\n\n"
            + head + "\n".join(rows))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--small", type=int, default=2000, help="scenes of the smaller fitting run")
    ap.add_argument("--large", type=int, default=12000, help="scenes of the larger fitting run")
    ap.add_argument("--photos", type=lambda v: tuple(int(x) for x in v.split(",")), default=(200, 2400),
                    help="photos of extract's two fitting runs (A,B)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--work", default="/tmp/occgen-bench-cost")
    ap.add_argument("--rates", default=None, help="read the fitted model from this file instead of measuring")
    ap.add_argument("--check", type=int, default=0, help="scenes of the checking run (0: none)")
    ap.add_argument("--check-epochs", type=int, default=1)
    ap.add_argument("--check-from", default=None, help="checking runs' saved seconds (check-N-eE.json in --work), "
                    "comma-separated, to set beside the model instead of running again")
    ap.add_argument("--fit-epochs", type=int, default=5, help="epochs of the trainings' second fitting run")
    ap.add_argument("--reuse", action="store_true", help="take the fitting runs' seconds kept in --work, "
                    "measuring only those it lacks")
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    Path(args.work).mkdir(parents=True, exist_ok=True)
    model = json.loads(Path(args.rates).read_text()) if args.rates else fit(args)
    (Path(args.work) / "cost-model.json").write_text(json.dumps(model, indent=1))  # kept, whatever follows
    table = model_table(model)
    print(table)
    if args.write:
        from docblock import replace_block

        RATES.write_text(json.dumps(model, indent=1) + "\n")
        replace_block(DOC, "cost:model", table + "\n")
    if args.check:
        result = check(model, args)
        print(result)
        if args.write:
            replace_block(DOC, "cost:check", result + "\n")


if __name__ == "__main__":
    main()
