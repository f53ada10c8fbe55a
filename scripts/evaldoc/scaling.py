"""The training scaling curve: the README's pipeline at more scenes and more people, each point
evaluated on LFW's fold 10 under the whole-crop measure.

Each point composes N scenes from a face set (the shipped sample's 8 training people, or
``lfw-train``'s 1468 people, whom no official pair names), then runs render, embed (dlib, fp32),
``train apdc``, ``render --apdc``, ``train mr`` and ``eval`` at their defaults, seed 0, on the
demo's COCO objects.  It records, per point: the APDC's validation accuracy on its held-out
people, its direction accuracy on the Table II probes, the MR's validation error, each method's
share of the gap at steps 4, 8 and 12 with McNemar p-values, and what the point cost in
minutes of this machine.

    python -m scripts.evaldoc.scaling                      # every point not yet in the results file
    python -m scripts.evaldoc.scaling --points lfw-train:5000
    python -m scripts.evaldoc.scaling --quantiles sample:1500 --levels 0.2,0.35
    python -m scripts.evaldoc.scaling --write              # the docs' tables again, from the results

``--quantiles POINT`` trains that point's MR again for each quantile level (``train mr --quantile``,
the pinball loss) and evaluates each at step 8: the full method's accuracy against its mean travel.

The figures go to ``docs/scaling-results.json`` (with the machine's CPU) and the tables between the
``scaling:table`` and ``scaling:quantiles`` markers of ``docs/eval.md``.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

from occgen.models.device import cpu_description
from scripts.docblock import replace_block

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT.parent / "shared" / "data"
RESULTS = ROOT / "docs" / "scaling-results.json"
WORK = ROOT / "bench-out" / "scaling"
DOC = ROOT / "docs" / "eval.md"
MARKER = re.compile(r"(<!-- scaling:(table|reading|quantiles) -->\n)(.*?)(<!-- /scaling:\2 -->)", re.S)
OCCGEN = [sys.executable, "-m", "occgen.cli.main"]
POINTS = ("sample:1500", "lfw-train:1500", "sample:5000", "lfw-train:5000")
FOLD = DATA / "lfw-dev-fold10"
COMMON = ("--seed", "0")
FP32 = ("--precision", "fp32")


def occgen(*args: str) -> None:
    print("+ occgen", " ".join(args), flush=True)
    subprocess.run([*OCCGEN, *args], cwd=ROOT, check=True, stdout=subprocess.DEVNULL)


def objects(work: Path) -> Path:
    """The demo's COCO objects (train and val splits), extracted once."""
    from occgen.demo import sample_dir

    sample = sample_dir()
    for split in ("train", "val"):
        out = work / f"objects_{split}"
        if not (out / "_manifest.json").is_file():
            occgen("extract", "--annotations", str(sample / "coco" / f"instances_{split}2017.json"), "--images",
                   str(sample / "coco" / "images"), "--split", split, "--out", str(out))
    return work


def faces_of(name: str, work: Path) -> tuple[Path, list[str]]:
    """The face folder of a point and compose's extra options for it (the demo's evaluation people
    excluded from the sample's: :func:`excluded` writes their list)."""
    if name == "lfw-train":
        return DATA / "lfw-train", []
    from occgen.demo import sample_dir

    return sample_dir() / "faces", ["--exclude-identities", str(work / "eval_identities.txt")]


def excluded(work: Path) -> None:
    """The list of the demo's evaluation people, whom the sample's points never train on."""
    from occgen.demo import EVAL_IDENTITIES

    (work / "eval_identities.txt").write_text("\n".join(EVAL_IDENTITIES) + "\n")


def point_dir(point: str, work: Path, recognizer: str = "dlib") -> Path:
    """Where a point's recognizer-dependent outputs go (features, models, the APDC's pairs, the
    report): the point's folder for dlib, a subfolder named by the recognizer for another, beside
    the scenes and pairs that every recognizer shares."""
    out = work / point.replace(":", "-")
    return out if recognizer == "dlib" else out / recognizer


def point_steps(point: str, work: Path, recognizer: str = "dlib") -> list[tuple[Path, list[str]]]:
    """The point's pipeline: each step's output and its occgen command."""
    name, num = point.split(":")
    out, rec = work / point.replace(":", "-"), point_dir(point, work, recognizer)
    faces, extra = faces_of(name, work)
    return [
        (out / "scenes", ["compose", "--faces", str(faces), "--objects", str(work / "objects_train"), "--num", num,
                          *COMMON, "--out", str(out / "scenes"), *extra]),
        (out / "pairs", ["render", "--scenes", str(out / "scenes"), *COMMON, "--out", str(out / "pairs")]),
        (rec / "features", ["embed", "--data", str(out / "pairs"), "--recognizer", recognizer, *FP32, "--out",
                            str(rec / "features")]),
        (rec / "models/apdc.pt", ["train", "apdc", "--pairs", str(out / "pairs"), "--features",
                                  str(rec / "features"), *COMMON, *FP32, "--out", str(rec / "models")]),
        (rec / "pairs_apdc", ["render", "--scenes", str(out / "scenes"), "--apdc", str(rec / "models"),
                              "--features", str(rec / "features"), *COMMON, "--out", str(rec / "pairs_apdc")]),
        (rec / "models/mr.pt", ["train", "mr", "--pairs", str(rec / "pairs_apdc"), *COMMON, *FP32, "--out",
                                str(rec / "models")]),
        (rec / "fold10", ["eval", "--protocol", "lfw", "--pairs", str(FOLD / "pairs.txt"), "--images",
                          str(FOLD / "lfw-deepfunneled"), "--objects", str(work / "objects_val"), "--apdc",
                          str(rec / "models" / "apdc.pt"), "--mr", str(rec / "models" / "mr.pt"), "--occlusion-of",
                          "image", *COMMON, *FP32, "--out", str(rec / "fold10")]),
    ]


def run_point(point: str, work: Path, recognizer: str = "dlib") -> dict:
    """Run the point's pipeline (each step that has no output yet) and read its figures."""
    name = point.split(":")[0]
    out, rec = work / point.replace(":", "-"), point_dir(point, work, recognizer)
    started = time.time()
    objects(work)
    excluded(work)
    minutes = {}
    for target, command in point_steps(point, work, recognizer):
        made = str(target.relative_to(out))
        done = (target / "_manifest.json").is_file() or (target / "report.json").is_file() or target.is_file()
        if not done:
            t = time.time()
            occgen(*command)
            minutes[made] = round((time.time() - t) / 60, 2)
    report = json.loads((rec / "fold10" / "report.json").read_text())
    apdc = json.loads((rec / "models" / "apdc.metrics.json").read_text())
    mr = json.loads((rec / "models" / "mr.metrics.json").read_text())
    scenes = json.loads((out / "scenes" / "_manifest.json").read_text())
    people = len(set(apdc["train_identities"]) | set(apdc["val_identities"]))
    shares = {}
    for step, rows in report["table2"].items():
        pick = {m: rows[m] for m in ("apdc_1", "apdc_3", "apdc_mr", "apdc_mr_3", "oracle") if m in rows}
        shares[step] = {m: {"accuracy": r["mean"], "gap_recovered": r["gap_recovered"]} for m, r in pick.items()}
        pairwise = report["pairwise"][step]
        shares[step]["p_full_vs_apdc_3"] = _p(pairwise, "apdc_mr", "apdc_3")
        shares[step]["p_full_vs_apdc_1"] = _p(pairwise, "apdc_mr", "apdc_1")
    return {"point": point, "recognizer": recognizer, "cpu": cpu_description(), "faces": name, "scenes": scenes["rows"], "people": people,
            "apdc_val_accuracy": apdc["val_accuracy"], "apdc_direction_accuracy": report["apdc_direction_accuracy"],
            "mr_train_pairs": mr["train_size"], "mr_val_mae": mr["val_mae"], "mr_stops_short": mr["val_stops_short"],
            "baseline": report["table2"]["8"]["baseline"]["mean"], "clean": report["table2"]["8"]["clean"]["mean"],
            "steps": shares, "misses": {k: v["counts"] for k, v in report["table2_misses"]["steps"].items()},
            "minutes": minutes, "total_minutes": round((time.time() - started) / 60, 2)}


def _p(pairwise: dict, a: str, b: str) -> float | None:
    """McNemar's p of methods ``a`` and ``b`` from a report's pairwise block."""
    names = pairwise["methods"]
    return pairwise["p"][names.index(a)][names.index(b)] if a in names and b in names else None


def table(results: dict) -> str:
    made = results.get("made", {})
    lines = [f"*Generated by `python -m scripts.evaldoc.scaling`, last on {made.get('time', '?')}: dlib, fp32, seed 0, "
             "occlusion of the crop, the 600 pairs of fold 10; each row's CPU (2 cores) beside it.*", "",
             "| faces | scenes | people | APDC val acc. | APDC direction on probes | MR val MAE | full method's "
             "share of the gap, steps 4 / 8 / 12 | APDC 3 steps, 4 / 8 / 12 | p full vs 3 steps, step 8 | "
             "closed loop, 4 / 8 / 12 | the full method's misses at step 8: wrong way / too short / recognizer | "
             "minutes | CPU |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for point in results["points"]:
        s = point["steps"]

        def share(method: str, s=s) -> str:
            if method not in s["8"]:
                return "-"
            return " / ".join(f"{100 * s[k][method]['gap_recovered']:.0f}%" if s[k][method]["gap_recovered"]
                              is not None else "-" for k in ("4", "8", "12"))

        misses = (point.get("misses") or {}).get("8")
        missed = " / ".join(str(misses[c]) for c in ("wrong_direction", "too_short", "recognizer")) if misses else "-"

        p = s["8"]["p_full_vs_apdc_3"]
        lines.append(f"| {point['faces']} | {point['scenes']:,} | {point['people']:,} | "
                     f"{point['apdc_val_accuracy']:.3f} | {100 * point['apdc_direction_accuracy']:.1f}% | "
                     f"{point['mr_val_mae']:.4f} | {share('apdc_mr')} | {share('apdc_3')} | "
                     f"{'-' if p is None else f'{p:.2f}'} | {share('apdc_mr_3')} | {missed} | {point['total_minutes']:.0f} | "
                     f"{point.get('cpu', '?')} |")
    return "\n".join(lines) + "\n" + cost_notes(results)


WHOSE = {"sample": "the shipped sample's", "lfw-train": "lfw-train's"}


def reading(results: dict) -> str:
    """What the table says, in sentences made from the same figures."""
    def pct(x):
        return f"{100 * x:.0f}%"

    out = []
    for faces in ("sample", "lfw-train"):
        pts = sorted((p for p in results["points"] if p["faces"] == faces), key=lambda p: p["scenes"])
        if len(pts) < 2:
            continue
        a, b = pts[0], pts[-1]
        shares = [p["steps"]["8"]["apdc_mr"]["gap_recovered"] for p in pts]
        growing = shares[-1] - shares[0] > 1.5 / (600 * (a["clean"] - a["baseline"]))  # more than one pair
        out.append(f"From {a['scenes']:,} to {b['scenes']:,} scenes of {WHOSE[faces]} faces, the MR's validation error "
                   f"falls from {a['mr_val_mae']:.4f} to {b['mr_val_mae']:.4f} and the APDC's direction accuracy on "
                   f"the probes moves from {pct(a['apdc_direction_accuracy'])} to "
                   f"{pct(b['apdc_direction_accuracy'])}, yet the full method's share of the gap at step 8 "
                   + (f"grows from {pct(shares[0])} to {pct(shares[-1])}." if growing else
                      f"stays where it was ({', '.join(pct(x) for x in shares)}): it stops growing by "
                      f"{a['scenes']:,} scenes, while three APDC steps reach "
                      f"{', '.join(pct(p['steps']['8']['apdc_3']['gap_recovered']) for p in pts)}."))
    lfw = [p for p in results["points"] if p["faces"] == "lfw-train"]
    if lfw:
        best = max(lfw, key=lambda p: (p["steps"]["8"]["apdc_mr"]["gap_recovered"], p["scenes"]))
        s8 = best["steps"]["8"]
        p3, p1 = s8.get("p_full_vs_apdc_3"), s8.get("p_full_vs_apdc_1")
        line = (f"The best lfw-train models ({best['scenes']:,} scenes of {best['people']:,} people) recover "
                f"{pct(s8['apdc_mr']['gap_recovered'])} of the gap at step 8 with the full method, against the target "
                f"of 97%: " + ("reached" if s8["apdc_mr"]["gap_recovered"] >= 0.97 else "not reached")
                + f"; one APDC step recovers {pct(s8['apdc_1']['gap_recovered'])} (McNemar p = {p1:.2g} against the "
                f"full method) and three steps {pct(s8['apdc_3']['gap_recovered'])} (p = {p3:.2g}).")
        misses = (best.get("misses") or {}).get("8")
        if misses:
            total = sum(misses.values())
            line += (f" Of the {total} pairs the oracle gets right and the full method wrong at step 8, "
                     f"{misses['wrong_direction']} went the wrong way, {misses['too_short']} stopped short and "
                     f"{misses['recognizer']} moved far enough and were still missed")
            if misses["wrong_direction"] * 2 > total:
                line += (": at this point the direction classifier, not the distance, is what the full method "
                         "lacks. Three fixed steps ask the APDC again from each new view; the full method asks it "
                         "once" + (f", and the closed loop, which may ask again for up to 3 rounds, recovers "
                                   f"{pct(s8['apdc_mr_3']['gap_recovered'])}" if "apdc_mr_3" in s8 else ""))
            line += "."
        out.append(line)
    return "\n\n".join(out) + "\n" if out else ""


def train_quantile(point: str, level: float, work: Path) -> Path:
    """The point's MR trained for the ``level`` quantile of the ratio (once): its models folder."""
    out = work / point.replace(":", "-")
    models = out / f"models-q{level:g}"
    if not (models / "mr.pt").is_file():
        occgen("train", "mr", "--pairs", str(out / "pairs_apdc"), "--quantile", f"{level:g}", *COMMON, *FP32,
               "--out", str(models))
    return models


def run_quantile(point: str, level: float, work: Path) -> dict:
    """The point's MR trained for the ``level`` quantile of the ratio, then the full method at step 8."""
    out = work / point.replace(":", "-")
    models, report_dir = train_quantile(point, level, work), out / f"fold10-q{level:g}"
    if not (report_dir / "report.json").is_file():
        occgen("eval", "--protocol", "lfw", "--pairs", str(FOLD / "pairs.txt"), "--images",
               str(FOLD / "lfw-deepfunneled"), "--objects", str(work / "objects_val"), "--apdc",
               str(out / "models" / "apdc.pt"), "--mr", str(models / "mr.pt"), "--occlusion-of", "image", "--steps",
               "8", "--mr-rounds", "1", *COMMON, *FP32, "--out", str(report_dir))
    return _mr_row(f"{level:g}", models / "mr.metrics.json", report_dir / "report.json")


def _mr_row(level: str, metrics: Path, report: Path) -> dict:
    mr, rows = json.loads(metrics.read_text()), json.loads(report.read_text())["table2"]["8"]
    return {"level": level, "mr_val_mae": mr["val_mae"], "val_stops_short": mr["val_stops_short"],
            "accuracy": rows["apdc_mr"]["mean"], "travel": rows["apdc_mr"]["travel"],
            "gap_recovered": rows["apdc_mr"]["gap_recovered"], "oracle_travel": rows["oracle"]["travel"]}


def quantile_table(results: dict) -> str:
    lines = []
    for point, rows in sorted((results.get("quantiles") or {}).items()):
        lines += [f"Point {point}, step 8 (the paper's loss: the symmetric one, the default):", "",
                  "| MR trained for | MR val MAE | validation pairs it stops short on | full method's accuracy | "
                  "share of the gap | mean travel | the oracle's travel |", "|---|---|---|---|---|---|---|"]
        for r in rows:
            name = "the paper's loss" if r["level"] == "paper" else f"quantile {r['level']}"
            lines.append(f"| {name} | {r['mr_val_mae']:.4f} | {100 * r['val_stops_short']:.0f}% | "
                         f"{100 * r['accuracy']:.2f} | {100 * r['gap_recovered']:.0f}% | {r['travel']:.1f} | "
                         f"{r['oracle_travel']:.1f} |")
        lines.append("")
    return "\n".join(lines)


def rendered(text: str, results: dict) -> str:
    """``text`` (docs/eval.md) with its three scaling blocks written from ``results``."""
    if len(MARKER.findall(text)) != 3:
        raise SystemExit(f"{DOC} needs the scaling:table, scaling:reading and scaling:quantiles markers")
    make = {"table": table, "reading": reading, "quantiles": quantile_table}
    return MARKER.sub(lambda m: m.group(1) + make[m.group(2)](results) + m.group(4), text)


PERFORMANCE = ROOT / "docs" / "PERFORMANCE.md"
#: a point's steps as the cost table names them, in its order
COST_STEPS = (("scenes", "compose"), ("pairs", "render"), ("features", "embed"), ("models/apdc.pt", "train apdc"),
              ("pairs_apdc", "render --apdc"), ("models/mr.pt", "train mr"), ("fold10", "eval"))


def cost_table(results: dict) -> str:
    """Each point's minutes a step (docs/PERFORMANCE.md), from the stored figures."""
    lines = ["| point | CPU | " + " | ".join(name for _, name in COST_STEPS) + " | all |",
             "|---" * (len(COST_STEPS) + 3) + "|"]
    for point in results["points"]:
        steps = point.get("minutes") or {}
        cells = " | ".join(f"{steps[k]:.2f}" if k in steps else "" for k, _ in COST_STEPS)
        lines.append(f"| {point['faces']}, {point['scenes']:,} scenes | {point.get('cpu', '?')} | {cells} | "
                     f"{point['total_minutes']:.2f} |")
    return "\n".join(lines) + "\n" + cost_notes(results)


def cost_notes(results: dict) -> str:
    """What a point's minutes do not say (its ``note``), as a list below a table, or nothing."""
    notes = [f"- {p['faces']}, {p['scenes']:,} scenes: {p['note']}" for p in results["points"] if p.get("note")]
    return "\n" + "\n".join(notes) + "\n" if notes else ""


def write_doc(results: dict) -> None:
    DOC.write_text(rendered(DOC.read_text(), results))
    replace_block(PERFORMANCE, "scaling:cost", cost_table(results))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", default=",".join(POINTS), help="FACES:SCENES, comma-separated (faces: sample or "
                                                               "lfw-train)")
    ap.add_argument("--work", default=str(WORK))
    ap.add_argument("--quantiles", help="POINT: train its MR again at each of --levels and evaluate each")
    ap.add_argument("--levels", default="0.2,0.35", help="quantile levels for --quantiles, comma-separated")
    ap.add_argument("--write", action="store_true", help="write the docs' tables from the stored results only")
    args = ap.parse_args()
    results = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {"points": []}
    if args.quantiles:
        work, point = Path(args.work), args.quantiles
        out = work / point.replace(":", "-")
        rows = [_mr_row("paper", out / "models" / "mr.metrics.json", out / "fold10" / "report.json")]
        rows += [run_quantile(point, float(level), work) for level in args.levels.split(",")]
        results.setdefault("quantiles", {})[point] = rows
        RESULTS.write_text(json.dumps(results, indent=1) + "\n")
        print(quantile_table(results), flush=True)
    elif not args.write:
        work = Path(args.work)
        work.mkdir(parents=True, exist_ok=True)
        for point in args.points.split(","):
            figures = run_point(point, work)
            before = next((p for p in results["points"] if p["point"] == point), None)
            if before and not figures["minutes"]:  # nothing ran again: the cost (and CPU) it was made at
                figures.update({k: before[k] for k in ("cpu", "minutes", "total_minutes", "note") if k in before})
            results["points"] = [p for p in results["points"] if p["point"] != point] + [figures]
            results["points"].sort(key=lambda p: (p["faces"] != "sample", p["scenes"]))
            results["made"] = {"cpu": cpu_description(), "time": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
            RESULTS.write_text(json.dumps(results, indent=1) + "\n")
            print(table(results), flush=True)
    write_doc(results)


if __name__ == "__main__":
    main()
