"""The lfw-train models judged on LFW's 4,800 development pairs (folds 3-10, scripts/dev_pairs.py):
the paper's method and the APDC's mirrored read (``eval --apdc-mirror``), side by side, each share
of the gap with its interval.

    python scripts/dev_eval.py [--point lfw-train:15000]    # runs each eval that has no report yet
    python scripts/dev_eval.py --curve lfw-train:1500,lfw-train:5000,lfw-train:15000,lfw-train:50000
    python scripts/dev_eval.py --recognizers lfw-train:5000 # dlib and SFace (its models: scripts/evaldoc)
    python scripts/dev_eval.py --quantiles lfw-train:5000   # the quantile MRs beside the paper's
    python scripts/dev_eval.py --trials lfw-train:5000      # the signed MR (a trial that tells) beside it
    python scripts/dev_eval.py --write                      # the docs' tables again, from the stored figures

The models are scripts/evaldoc/scaling.py's point (its work folder).  Each share of the gap comes
with a 95% interval from 2,000 bootstrap resamples of the pairs (each resample recomputes the
method's, the baseline's and the clean probe's accuracy on the same pairs).  Fold 10's 600 pairs
(the last 600 rows) are also shown apart: no setting here was chosen on them.  The figures go to
``docs/dev-results.json`` and the table between the ``dev:table`` markers of docs/eval.md.

``--recognizers POINT`` judges that lfw-train point with each recognizer (dlib's models are the
point's, SFace's those ``python -m scripts.evaldoc --runs lfw-sface-5000`` made on the same scenes)
into the ``dev:recognizers`` table: Table I's accuracy by level, the gap, and the paper's method.
``--quantiles POINT`` evaluates the point's MR trained for each quantile of ``--levels``
(``train mr --quantile``, made once by scripts/evaldoc/scaling.py) against its paper MR, with the
same APDC, into the ``dev:quantiles`` table.

``--trials POINT`` judges a trial that tells: the point's signed MR (``train mr --signed`` on its
scenes rendered again with ``render --wrong-trials``), its sign alone (``eval --no-axis-retry``) and
with the second look off an axis that does not clear, against its paper MR with the same APDC and
probes, into the ``dev:trials`` table.

``--curve`` judges each point of the scaling curve (scripts/evaldoc/scaling.py: each point it has
not made yet is made first) by the paper's method on the same 4,800 pairs, into the ``dev:curve``
table: the scaling curve on pairs with the power to tell the points apart.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scripts.dev_pairs import FOLD10_START, build  # noqa: E402
from scripts.docblock import replace_block  # noqa: E402
from scripts.evaldoc import scaling  # noqa: E402
from scripts.evaldoc.blocks import RECOGNIZER_NAMES, p_text  # noqa: E402

RESULTS = ROOT / "docs" / "dev-results.json"
DOC = ROOT / "docs" / "eval.md"
#: each eval of the point: its extra options, the models folder its APDC comes from, its words in the table
MODES = {"paper": ([], "models", "paper (one read)"),
         "mirror": (["--apdc-mirror"], "models", "mirrored (`--apdc-mirror`)"),
         "val-objects": ([], "models-val-objects", "paper, the APDC trained with `--val-objects 0.25`")}
METHODS = ("apdc_1", "apdc_3", "apdc_mr", "apdc_mr_3", "oracle")
STEP = "8"


RECOGNIZERS = ("dlib", "sface")
LEVELS = ("0", "0.3", "0.4", "0.5", "0.6")  # Table I's occlusion levels, as the report names them


def command(point: Path, dev: Path, mode: str) -> list[str]:
    return eval_command(point / MODES[mode][1] / "apdc.pt", point / "models" / "mr.pt", dev,
                        point / f"dev4800-{mode}", *MODES[mode][0])


def eval_command(apdc: Path, mr: Path, dev: Path, out: Path, *extra: str) -> list[str]:
    """eval on the 4,800 pairs with these models (the recognizer is the one the APDC was trained on)."""
    return ["eval", "--protocol", "lfw", "--pairs", str(dev / "pairs.txt"), "--images", str(dev / "lfw-deepfunneled"),
            "--objects", str(scaling.WORK / "objects_val"), "--apdc", str(apdc), "--mr", str(mr), "--occlusion-of",
            "image", "--seed", "0", "--precision", "fp32", "--workers", "2", "--out", str(out), "--overwrite", *extra]


def gap_interval(right: dict, method: str, rows: np.ndarray, rng: np.random.Generator, n: int = 2000) -> list:
    """The 95% bootstrap interval of ``method``'s share of the gap over ``rows``."""
    m, b, c = (right[k][rows].astype(float) for k in (method, "baseline", "clean"))
    picks = rng.integers(0, len(rows), (n, len(rows)))
    am, ab, ac = m[picks].mean(1), b[picks].mean(1), c[picks].mean(1)
    share = (am - ab) / np.where(ac - ab > 1e-9, ac - ab, np.nan)
    return [float(np.nanpercentile(share, 2.5)), float(np.nanpercentile(share, 97.5))]


def correct(report_dir: Path) -> tuple[dict, object]:
    """Each method's per-pair correctness at the step (and the clean probe's), and the pairs' table."""
    import pyarrow.parquet as pq

    from occgen.evaluation.names import method_prefix

    table = pq.read_table(report_dir / "pairs.parquet").to_pandas()
    right = {m: table[f"{method_prefix(float(STEP), m)}_correct"].to_numpy() for m in (*METHODS, "baseline")}
    right["clean"] = table["t2_clean_correct"].to_numpy()
    return right, table


def figures(report_dir: Path) -> dict:
    from occgen.evaluation.statistics import mcnemar_exact

    report = json.loads((report_dir / "report.json").read_text())
    right, table = correct(report_dir)
    every, fold10 = np.arange(len(table)), np.arange(FOLD10_START, len(table))
    rng = np.random.default_rng(0)
    out = {"direction_accuracy": report["apdc_direction_accuracy"], "seconds": report["seconds"],
           "wrong_by_kind": report["apdc_confusion"]["wrong_by_kind"], "methods": {},
           "table1": {level: report["table1"][level]["mean"] for level in LEVELS if level in report["table1"]},
           "travel": {m: report["table2"][STEP][m]["travel"] for m in METHODS if m in report["table2"][STEP]},
           "recognizer": report["recognizer"], "gap_pairs": int(right["clean"].sum() - right["baseline"].sum())}
    for rows, key in ((every, "all"), (fold10, "fold10")):
        base, clean = right["baseline"][rows].mean(), right["clean"][rows].mean()
        block = {"baseline": float(base), "clean": float(clean), "pairs": int(len(rows))}
        for m in METHODS:
            acc = right[m][rows].mean()
            block[m] = {"accuracy": float(acc), "gap": float((acc - base) / (clean - base)),
                        "gap_ci95": gap_interval(right, m, rows, rng),
                        "p_vs_apdc_3": float(mcnemar_exact(right[m][rows], right["apdc_3"][rows]))}
        out["methods"][key] = block
    chosen, labels = table["t2_apdc_choice"], table["t2_way_out"]
    out["fold10_direction_accuracy"] = float((chosen[fold10] == labels[fold10]).mean())
    out["misses"] = misses(report, right, chosen.to_numpy(), labels.to_numpy())
    return out


#: the full method's misses that the oracle gets right, by what went wrong: its first call's kind of
#: wrong direction, or a right direction that stopped short or moved far enough for the recognizer
MISSES = ("none_for_a_move", "opposite_side", "other_axis", "too_short", "recognizer")


def misses(report: dict, right: dict, chosen: np.ndarray, labels: np.ndarray) -> dict:
    """The full method's misses at the step that the oracle gets right, by kind (:data:`MISSES`):
    the report's breakdown, its wrong directions split by the kind of the APDC's one call."""
    from occgen.evaluation.direction import kind_of
    from occgen.sim import moves

    move_set = moves.of_config(report["config"])
    counts = dict.fromkeys(MISSES, 0)
    for i in np.flatnonzero(~right["apdc_mr"].astype(bool) & right["oracle"].astype(bool)):
        kind = kind_of(move_set.names.index(labels[i]), move_set.names.index(chosen[i]), move_set.vectors)
        if kind is not None:
            counts[kind] += 1
    stated = report["table2_misses"]["steps"][STEP]["counts"]
    if sum(counts[k] for k in MISSES[:3]) != stated["wrong_direction"]:
        raise SystemExit(f"the report's {stated['wrong_direction']} wrong-way misses are not its pairs' "
                         f"{sum(counts[k] for k in MISSES[:3])}")
    counts.update(too_short=stated["too_short"], recognizer=stated["recognizer"])
    return counts


def misses_cell(r: dict) -> str:
    return " / ".join(str(r["misses"][k]) for k in MISSES) if "misses" in r else "-"


def _share(b: dict, m: str) -> str:
    """Method ``m``'s share of the gap in block ``b``, with its interval."""
    lo, hi = b[m]["gap_ci95"]
    return f"{100 * b[m]['gap']:.0f}% ({100 * lo:.0f}-{100 * hi:.0f})"


def _method_cells(b: dict) -> str:
    """The cells APDC 1 step ... oracle (each share of the gap) and p full vs 3 steps of block ``b``."""
    return " | ".join([*(_share(b, m) for m in METHODS), p_text(b["apdc_mr"]["p_vs_apdc_3"])])


def table(results: dict) -> str:
    made = results["made"]
    lines = [f"*Generated by `python scripts/dev_eval.py` on {made['time']}: the `{made['point']}` models (dlib fp32, "
             f"seed 0), step {STEP}, the crop's measure; {made['cpu']}, 2 cores; each eval's minutes beside it.*", "",
             "| APDC read | pairs | APDC direction right | APDC 1 step | APDC 3 steps | full method | closed loop | "
             "oracle | p full vs 3 steps | minutes |", "|---|---|---|---|---|---|---|---|---|---|"]
    for mode, r in results["modes"].items():
        for key, label in (("all", "folds 3-10, 4,800"), ("fold10", "fold 10 apart, 600")):
            b = r["methods"][key]
            direction = r["direction_accuracy"] if key == "all" else r["fold10_direction_accuracy"]
            minutes = f"{r['seconds'] / 60:.1f}" if key == "all" else ""
            lines.append(f"| {MODES[mode][2]} | {label} | "
                         f"{100 * direction:.1f}% | {_method_cells(b)} | {minutes} |")
    return "\n".join(lines) + "\n"


def curve_table(results: dict) -> str:
    made = results["curve_made"]
    lines = [f"*Generated by `python scripts/dev_eval.py --curve` on {made['time']}: dlib fp32, seed 0, step {STEP}, "
             "the crop's measure, the paper's one read, folds 3-10 (4,800 pairs); each row's CPU (2 cores) and the "
             "minutes its pipeline (as the scaling table gives them, with its notes) and its eval took.*", "",
             "| scenes | people | APDC val acc. | APDC direction right on the probes | APDC 1 step | APDC 3 steps | "
             "full method | closed loop | oracle | p full vs 3 steps | the full method's misses: none / opposite side / "
             "other axis / too short / recognizer | minutes: pipeline / eval | CPU |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(results["curve"].values(), key=lambda r: r["scenes"]):
        b = r["methods"]["all"]
        lines.append(f"| {r['scenes']:,} | {r['people']:,} | {r['apdc_val_accuracy']:.3f} | "
                     f"{100 * r['direction_accuracy']:.1f}% | {_method_cells(b)} | {misses_cell(r)} | "
                     f"{r['pipeline_minutes']:.0f} / {r['seconds'] / 60:.1f} | {r['cpu']} |")
    return "\n".join(lines) + "\n"


def recognizers_table(results: dict) -> str:
    made = results["recognizers_made"]
    rows = results["recognizers"]
    lines = [f"*Generated by `python scripts/dev_eval.py --recognizers {made['point']}` on {made['time']}: the same "
             f"scenes, the same 4,800 pairs (folds 3-10) and probes, fp32, seed 0, step {STEP}, the crop's measure, "
             "the paper's one read; each recognizer's CPU (2 cores) and the minutes its pipeline and its eval took.*",
             "", "| | " + " | ".join(RECOGNIZER_NAMES.get(r, r) for r in rows) + " |", "|---" * (len(rows) + 1) + "|"]

    def line(name, cell):
        lines.append(f"| {name} | " + " | ".join(cell(r) for r in rows.values()) + " |")
    for level in LEVELS:
        line(f"Table I, {100 * float(level):.0f}%", lambda r, level=level: f"{100 * r['table1'][level]:.2f}")
    line("no movement (Table II)", lambda r: f"{100 * r['methods']['all']['baseline']:.2f}")
    line("clean (Table II)", lambda r: f"{100 * r['methods']['all']['clean']:.2f}")
    line("the gap: pairs the clean probe gets and no movement misses, net",
         lambda r: f"{r['gap_pairs']} ({100 * (r['methods']['all']['clean'] - r['methods']['all']['baseline']):.2f} "
                   "points)")
    line("APDC validation accuracy", lambda r: f"{r['apdc_val_accuracy']:.3f}")
    line("APDC direction right on the probes", lambda r: f"{100 * r['direction_accuracy']:.1f}%")
    for m, name in (("apdc_1", "APDC 1 step"), ("apdc_3", "APDC 3 steps"), ("apdc_mr", "full method"),
                    ("apdc_mr_3", "closed loop"), ("oracle", "oracle")):
        line(f"{name}: share of the gap", lambda r, m=m: _share(r["methods"]["all"], m))
    line("p, full method vs 3 steps", lambda r: f"{p_text(r['methods']['all']['apdc_mr']['p_vs_apdc_3'])}")
    line("the full method's misses: none / opposite side / other axis / too short / recognizer", misses_cell)
    line("minutes: pipeline / eval", lambda r: f"{r['pipeline_minutes']:.0f} / {r['seconds'] / 60:.1f}")
    line("CPU", lambda r: r["cpu"])
    return "\n".join(lines) + "\n"


def quantiles_table(results: dict) -> str:
    made = results["quantiles_made"]
    lines = [f"*Generated by `python scripts/dev_eval.py --quantiles {made['point']}` on {made['time']}: the point's "
             f"APDC with each MR, dlib fp32, seed 0, step {STEP}, the crop's measure, folds 3-10 (4,800 pairs); "
             f"{made['cpu']}, 2 cores.*", "",
             "| MR trained for | MR val MAE | validation pairs it stops short on | full method | closed loop | "
             "p full vs 3 steps | p full vs the paper's MR | the full method's misses: wrong way / too short / "
             "recognizer | full method's mean travel | oracle's travel | eval minutes |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results["quantiles"]:
        name = "the paper's loss (default)" if r["level"] == "paper" else f"quantile {r['level']}"
        b = r["methods"]["all"]
        versus = "" if r["level"] == "paper" else f"{p_text(r['p_vs_paper_mr'])}"
        lines.append(f"| {name} | {r['mr_val_mae']:.4f} | {100 * r['val_stops_short']:.0f}% | {_share(b, 'apdc_mr')} | "
                     f"{_share(b, 'apdc_mr_3')} | {p_text(b['apdc_mr']['p_vs_apdc_3'])} | {versus} | "
                     f"{sum(r['misses'][k] for k in MISSES[:3])} / {r['misses']['too_short']} / "
                     f"{r['misses']['recognizer']} | {r['travel']['apdc_mr']:.1f} | {r['travel']['oracle']:.1f} | "
                     f"{r['seconds'] / 60:.1f} |")
    return "\n".join(lines) + "\n"


def trials_table(results: dict) -> str:
    made = results["trials_made"]
    rows = results["trials"]
    three = rows[0]["methods"]["all"]
    took = "; ".join(f"`{k}` {v:.1f}" for k, v in made["minutes"].items())
    lines = [f"*Generated by `python scripts/dev_eval.py --trials {made['point']}` on {made['time']}: the point's "
             f"APDC with each MR, dlib fp32, seed 0, step {STEP}, the crop's measure, folds 3-10 (4,800 pairs), the "
             f"same probes (three APDC steps recover {_share(three, 'apdc_3')} of the gap on them); the signed MR "
             f"trained on the point's scenes rendered again with `--wrong-trials {made['wrong_trials']:g}`; "
             f"{made['cpu']}, 2 cores. Minutes to make the signed MR: {took}.*", "",
             "| MR | full method | closed loop | p full vs 3 steps | p full vs the paper's MR | the full method's "
             "misses: none / opposite side / other axis / too short / recognizer | moves | travel | its rule on "
             "its validation pairs: the way back found (false alarms) of the pairs / an axis that does not clear "
             "found (false alarms) | eval minutes |", "|---|---|---|---|---|---|---|---|---|---|"]
    for (key, _, _, words), r in zip(TRIALS, rows):
        b, mr = r["methods"]["all"], r["mr"]
        versus = "" if key == "paper" else p_text(r["p_vs_paper_mr"])
        rule = mr.get("trial_rule")
        on_val = "-" if rule is None else (
            f"{100 * rule['back_found']:.0f}% ({100 * rule['back_false']:.1f}%) of {mr['back_pairs']} / "
            f"{100 * rule['off_axis_found']:.0f}% ({100 * rule['off_axis_false']:.1f}%) of {mr['off_axis_pairs']}")
        lines.append(f"| {words} | {_share(b, 'apdc_mr')} | {_share(b, 'apdc_mr_3')} | "
                     f"{p_text(b['apdc_mr']['p_vs_apdc_3'])} | {versus} | {misses_cell(r)} | {r['moves']:.2f} | "
                     f"{r['travel']['apdc_mr']:.1f} | {on_val} | {r['seconds'] / 60:.1f} |")
    return "\n".join(lines) + "\n"


def write(results: dict) -> None:
    replace_block(DOC, "dev:table", table(results))
    for key, name, render in (("curve", "dev:curve", curve_table), ("recognizers", "dev:recognizers",
                                                                     recognizers_table),
                              ("quantiles", "dev:quantiles", quantiles_table), ("trials", "dev:trials", trials_table)):
        if results.get(key):
            replace_block(DOC, name, render(results))


def run_eval(point: Path, dev: Path, mode: str) -> Path:
    """The eval of ``mode`` on the 4,800 pairs, unless its report is there already."""
    if not (point / f"dev4800-{mode}" / "report.json").is_file():
        subprocess.run([sys.executable, "-m", "occgen.cli.main", "--progress", "none", *command(point, dev, mode)],
                       cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    return point / f"dev4800-{mode}"


def curve(points: list[str], dev: Path, results: dict) -> None:
    """Each point of the scaling curve judged on the 4,800 pairs (the point made first if need be)."""
    from occgen.models.device import cpu_description

    stored = json.loads(scaling.RESULTS.read_text())["points"] if scaling.RESULTS.is_file() else []
    results.setdefault("curve", {})
    for name in points:
        made = next((p for p in stored if p["point"] == name), None)
        if made is None or not (scaling.point_dir(name, scaling.WORK) / "models" / "mr.pt").is_file():
            subprocess.run([sys.executable, "-m", "scripts.evaldoc.scaling", "--points", name], cwd=ROOT, check=True)
            made = next(p for p in json.loads(scaling.RESULTS.read_text())["points"] if p["point"] == name)
        point = scaling.point_dir(name, scaling.WORK)
        fresh = not (point / "dev4800-paper" / "report.json").is_file()
        r = figures(run_eval(point, dev, "paper"))
        r.update(scenes=made["scenes"], people=made["people"], apdc_val_accuracy=made["apdc_val_accuracy"],
                 pipeline_minutes=made["total_minutes"],
                 cpu=cpu_description() if fresh else results["curve"].get(name, {}).get("cpu", cpu_description()))
        results["curve"][name] = r
        results["curve_made"] = {"time": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
        RESULTS.write_text(json.dumps(results, indent=1) + "\n")
        print(curve_table(results), flush=True)


def recognizers(name: str, dev: Path, results: dict) -> None:
    """The point judged with each recognizer on the 4,800 pairs (its models made beforehand)."""
    from occgen.models.device import cpu_description

    points = {p["point"]: p for p in json.loads(scaling.RESULTS.read_text())["points"]}
    lfw = json.loads((ROOT / "docs" / "eval-results.json").read_text())["runs"]
    results["recognizers"] = {}
    for rec in RECOGNIZERS:
        point = scaling.point_dir(name, scaling.WORK, rec)
        if not (point / "models" / "mr.pt").is_file():
            raise SystemExit(f"{point / 'models'} has no models: make them first (python -m scripts.evaldoc.scaling "
                             f"--points {name} for dlib, python -m scripts.evaldoc --runs lfw-{rec}-"
                             f"{name.split(':')[1]} for another recognizer)")
        made = points[name] if rec == "dlib" else lfw[f"lfw-{rec}-{name.split(':')[1]}"]["point"]
        apdc = json.loads((point / "models" / "apdc.metrics.json").read_text())
        r = figures(run_eval(point, dev, "paper"))
        r.update(pipeline_minutes=made["total_minutes"], apdc_val_accuracy=apdc["val_accuracy"],
                 cpu=made.get("cpu", cpu_description()), feature_map=apdc["feature_map"])
        results["recognizers"][rec] = r
    results["recognizers_made"] = {"point": name, "time": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def _beside_the_paper_mr(point: Path, dev: Path, entries: list) -> list[dict]:
    """The point's APDC with each MR of ``entries`` ((key, models folder, eval folder, extra eval
    options)), on the 4,800 pairs at the step; each one's figures and McNemar p against the paper
    MR (the first entry's folder must be the paper eval's)."""
    from occgen.evaluation.statistics import mcnemar_exact

    paper_right, _ = correct(run_eval(point, dev, "paper"))
    rows = []
    for key, models, out, extra in entries:
        if not (out / "report.json").is_file():
            subprocess.run([sys.executable, "-m", "occgen.cli.main", "--progress", "none",
                            *eval_command(point / "models" / "apdc.pt", models / "mr.pt", dev, out, "--steps", STEP,
                                          *extra)], cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
        right = correct(out)[0]
        if not (right["apdc_3"] == paper_right["apdc_3"]).all():  # the same probes and APDC, so the same calls
            raise SystemExit(f"{out} does not share the paper eval's probes: its APDC-3 column differs")
        r = figures(out)
        mr = json.loads((models / "mr.metrics.json").read_text())
        r.update(key=key, mr={k: v for k, v in mr.items() if not isinstance(v, list)},  # not its people's names
                 moves=json.loads((out / "report.json").read_text())["table2"][STEP]["apdc_mr"].get("moves"),
                 p_vs_paper_mr=float(mcnemar_exact(right["apdc_mr"], paper_right["apdc_mr"])))
        rows.append(r)
    return rows


def quantiles(name: str, levels: list[str], dev: Path, results: dict) -> None:
    """The point's APDC with its paper MR and with each quantile MR, on the 4,800 pairs."""
    from occgen.models.device import cpu_description

    point = scaling.point_dir(name, scaling.WORK)
    entries = [("paper", point / "models", point / "dev4800-paper", [])]
    entries += [(f"{float(level):g}", scaling.train_quantile(name, float(level), scaling.WORK),
                 point / f"dev4800-q{float(level):g}", []) for level in levels]
    rows = _beside_the_paper_mr(point, dev, entries)
    for r in rows:
        r.update(level=r.pop("key"), mr_val_mae=r["mr"]["val_mae"], val_stops_short=r.pop("mr")["val_stops_short"])
    results["quantiles"] = rows
    results["quantiles_made"] = {"point": name, "cpu": cpu_description(),
                                 "time": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


#: the share of the scenes whose trials go another way in the signed MR's pairs (render --wrong-trials)
WRONG_TRIALS = "0.3"
#: the signed MRs, by folder under the point: their train mr options beyond --signed
SIGNED_MRS = {"models-signed": [], "models-signed-vo": ["--val-objects", "0.25"]}
#: a trial that tells: each row's key, MR folder under the point, its eval's options and its words
TRIALS = (("paper", "models", [], "the paper's MR (default)"),
          ("sign", "models-signed", ["--no-axis-retry"], "signed MR, its sign alone (`--no-axis-retry`)"),
          ("signed", "models-signed", [], "signed MR, and asked again off an axis that does not clear"),
          ("sign-vo", "models-signed-vo", ["--no-axis-retry"], "signed MR, its rule fitted on unseen objects "
                                                               "(`--val-objects 0.25`), its sign alone"),
          ("signed-vo", "models-signed-vo", [], "signed MR, its rule fitted on unseen objects, and asked again"))


def signed_models(point: Path) -> dict:
    """The point's signed MRs (once): its APDC's pairs rendered again with a share of the trials the
    wrong way, and ``train mr --signed`` on them with each one's options; the minutes each step took."""
    pairs = point / "pairs_apdc_wrong"
    minutes = point / "models-signed.minutes.json"
    took = json.loads(minutes.read_text()) if minutes.is_file() else {}
    steps = [("render --apdc --wrong-trials", pairs / "_manifest.json",
              ["render", "--scenes", str(point / "scenes"), "--apdc", str(point / "models"), "--features",
               str(point / "features"), "--wrong-trials", WRONG_TRIALS, *scaling.COMMON, "--out", str(pairs),
               "--overwrite"])]
    steps += [(f"train mr --signed {' '.join(extra)}".strip(), point / folder / "mr.pt",
               ["train", "mr", "--pairs", str(pairs), "--signed", *extra, *scaling.COMMON, *scaling.FP32, "--out",
                str(point / folder), "--overwrite"]) for folder, extra in SIGNED_MRS.items()]
    for name, made, args in steps:
        if not made.is_file():
            start = time.perf_counter()
            scaling.occgen(*args)
            took[name] = round((time.perf_counter() - start) / 60, 2)
            minutes.write_text(json.dumps(took, indent=1) + "\n")
    return took


def trials(name: str, dev: Path, results: dict) -> None:
    """The point's APDC with its paper MR and its signed MR, the sign alone and with the second
    look off an axis that does not clear, on the 4,800 pairs."""
    from occgen.models.device import cpu_description

    point = scaling.point_dir(name, scaling.WORK)
    made = signed_models(point)
    entries = [(key, point / folder, point / f"dev4800-{'paper' if key == 'paper' else key}", extra)
               for key, folder, extra, _ in TRIALS]
    results["trials"] = _beside_the_paper_mr(point, dev, entries)
    results["trials_made"] = {"point": name, "cpu": cpu_description(), "minutes": made,
                              "wrong_trials": float(WRONG_TRIALS),
                              "time": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--point", default="lfw-train:15000", help="the lfw-train point whose models the APDC reads "
                                                              "compare (default: %(default)s)")
    ap.add_argument("--curve", help="scaling points (FACES:SCENES, comma-separated) to judge by the paper's method")
    ap.add_argument("--recognizers", metavar="POINT", help="judge this lfw-train point with each recognizer")
    ap.add_argument("--quantiles", metavar="POINT", help="judge this point's quantile MRs against its paper MR")
    ap.add_argument("--levels", default="0.1,0.2,0.35", help="quantile levels for --quantiles, comma-separated")
    ap.add_argument("--trials", metavar="POINT", help="judge this point's signed MR (a trial that tells) against its "
                                                     "paper MR")
    ap.add_argument("--write", action="store_true", help="write the docs' tables from the stored figures only")
    args = ap.parse_args()
    stored = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {"modes": {}}
    if args.write:
        write(stored)
        return
    from occgen.models.device import cpu_description

    dev = build(ROOT / "bench-out" / "lfw-dev-4800")
    if args.curve or args.recognizers or args.quantiles or args.trials:
        if args.curve:
            curve(args.curve.split(","), dev, stored)
        if args.recognizers:
            recognizers(args.recognizers, dev, stored)
        if args.quantiles:
            quantiles(args.quantiles, args.levels.split(","), dev, stored)
        if args.trials:
            trials(args.trials, dev, stored)
        RESULTS.write_text(json.dumps(stored, indent=1) + "\n")
        write(stored)
        return
    point = scaling.point_dir(args.point, scaling.WORK)
    results = {**stored, "modes": {}}
    for mode in MODES:
        if not (point / MODES[mode][1] / "apdc.pt").is_file():
            continue
        results["modes"][mode] = figures(run_eval(point, dev, mode))
    results["made"] = {"cpu": cpu_description(), "point": args.point,
                       "time": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    RESULTS.write_text(json.dumps(results, indent=1) + "\n")
    write(results)


if __name__ == "__main__":
    main()
