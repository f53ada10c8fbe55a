"""The evaluation figures of the docs, regenerated from the commands the docs show.

    python scripts/gen_eval_doc.py            # run every documented command, store the figures, write the docs
    python scripts/gen_eval_doc.py --write    # write the docs again from the stored figures only
    python scripts/gen_eval_doc.py --check    # fail if a doc's tables differ from the stored figures
    python scripts/gen_eval_doc.py --cheap    # run the default demo and eval on 40 of the pairs, and fail if
                                              # any of their per-pair figures differ from the stored run's

Every run is float32 with seed 0, on LFW's fold 10 (``../shared/data/lfw-dev-fold10``, 600 pairs).
The figures are stored in ``docs/eval-results.json``, with the commit, the time and the commands
that made them; the docs' tables sit between ``<!-- eval-doc:NAME -->`` and
``<!-- /eval-doc:NAME -->`` markers and are written from that file alone, so a table is never
typed.  ``--check`` and ``--cheap`` are what the tests run.  The full run takes about 35 minutes
on two cores (the SFace runs are most of it); ``--runs`` picks some of the runs.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import scaling_curve  # noqa: E402  (the lfw-train point's pipeline)

DATA = ROOT.parent / "shared" / "data" / "lfw-dev-fold10"
RESULTS = ROOT / "docs" / "eval-results.json"
DOCS = [ROOT / "docs" / "eval.md", ROOT / "docs" / "PERFORMANCE.md"]
OCCGEN = [sys.executable, "-m", "occgen.cli.main"]
SEED, PRECISION = 0, "fp32"
#: the documented runs: the demo made with this recognizer and measure, then eval on fold 10
RUNS = {"dlib-image": ("dlib", "image"), "dlib-region": ("dlib", "region"),
        "sface-image": ("sface", "image"), "sface-region": ("sface", "region")}
DEFAULT_RUN = "dlib-image"
#: the README's pipeline before one measure served compose and eval: scenes composed under the
#: face region (compose's old default) and probes drawn under the crop (eval's old default), i.e.
#: the dlib-region run's demo evaluated under the crop's measure (eval warns that they differ)
BEFORE_RUN, BEFORE_DEMO = "dlib-before", "dlib-region"
#: points of scripts/scaling_curve.py's lfw-train curve, by recognizer: dlib's best point, and the
#: 5,000-scene point with both (SFace's APDC, on a map 12 times dlib's, trains about 12 times
#: slower: an hour and more at 15,000 scenes on two cores).  Their outputs live in that script's
#: work folder, shared with the curve (dlib's are the curve's own points).
LFW_RUNS = {"lfw-dlib-15000": ("dlib", "lfw-train:15000"), "lfw-dlib-5000": ("dlib", "lfw-train:5000"),
            "lfw-sface-5000": ("sface", "lfw-train:5000")}
#: the runs that compare the move sets and several occluders (dlib, the crop's measure): a demo
#: composed with these moves and occluders, then eval on fold 10 with one and with two occluders
#: per probe; the default run is evaluated with two occluders per probe too
MOVE_RUNS = {"axis-multi": ("axis", "1-3"), "diagonal-multi": ("diagonal", "1-3")}
PROBE_OCCLUDERS = ("1", "2")
COMPARED = ("apdc_mr", "apdc_mr_3")
#: the pairs the cheap check runs again (a balanced subset, as --max-pairs takes it)
CHEAP_PAIRS = 40
CHECKED = ("distance", "moves", "travel")
MAIN_METHODS = ("baseline", "apdc_1", "apdc_2", "apdc_3", "apdc_mr", "apdc_mr_3", "oracle", "clean")


def demo_command(run: str, out: Path, *extra: str) -> list[str]:
    recognizer, measure = RUNS[run]
    return ["demo", "--recognizer", recognizer, "--occlusion-of", measure, "--seed", str(SEED), "--precision",
            PRECISION, "--out", str(out), *extra]


def eval_command(run: str, demo: Path, report: Path, pairs: Path, images: Path, *extra: str) -> list[str]:
    measure = RUNS[run][1]
    return ["eval", "--protocol", "lfw", "--pairs", str(pairs), "--images", str(images), "--objects",
            str(demo / "objects_val"), "--apdc", str(demo / "apdc.pt"), "--mr", str(demo / "mr.pt"),
            "--compare-mr", str(demo / "mr_label.pt"), "--occlusion-of", measure, "--seed", str(SEED),
            "--precision", PRECISION, "--out", str(report), "--overwrite", *extra]


def shown(args: list[str], work: Path) -> str:
    """A command as the docs show it: paths relative to the work folder and the data."""
    text = " ".join(args)
    return text.replace(str(work) + "/", "").replace(str(DATA.parent) + "/", "")


def occgen(*args: str) -> None:
    print("+ occgen", " ".join(args), flush=True)
    subprocess.run([*OCCGEN, *args], cwd=ROOT, check=True, stdout=subprocess.DEVNULL)


def commit() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
        # changes to the code that makes the figures (not to the docs this script writes)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "occgen",
                                "scripts", "bench", "pyproject.toml", "setup.py"], cwd=ROOT,
                               capture_output=True, text=True).stdout.strip()
        return head + ("+changes" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


KEEP = ("pairs", "pairs_failed", "recognizer", "occlusion_of", "precision", "seed", "threshold", "table1",
        "table1_achieved_occlusion", "table2", "table2_mean_occlusion", "table2_by_level", "table2_by_way_out",
        "probes_not_placed", "alignment", "apdc_direction_accuracy", "pairwise", "seconds")


def derived(t) -> dict:
    """Figures of a report's pairs.parquet (``t``, as a DataFrame) that the report does not hold:
    the spread of the Table II probes' needed moves."""
    needed = t.loc[t["t2_placed"] & (t["t2_way_out"] != "none"), "t2_needed"].to_numpy()
    return {"needed_move": {"probes": int(len(needed)),
                            **{f"p{q}": float(np.percentile(needed, q)) for q in (10, 50, 90)}}}


#: the demo's trained models; the columns of a method that uses one depend on its weights
MODELS = ("apdc.pt", "mr.pt", "mr_label.pt")
MODEL_FREE = ("t1_", "t2_clean_", "t2_way_out")


def model_hashes(demo: Path) -> dict:
    """sha256 of each trained model's weights (in key order), to tell whether a retrained demo
    has the documented run's models bit for bit."""
    import hashlib

    import torch

    out = {}
    for name in MODELS:
        state = torch.load(demo / name, map_location="cpu", weights_only=True)["state_dict"]
        h = hashlib.sha256()
        for key in sorted(state):
            h.update(key.encode())
            h.update(state[key].detach().contiguous().numpy().tobytes())
        out[name] = h.hexdigest()
    return out


def made_on(demo: Path) -> dict:
    """The CPU kind (PyTorch's vector instruction set) and the thread count the demo trained its
    models with: where both are the documented run's, its weights must come out bit for bit."""
    metrics = json.loads((demo / "apdc.metrics.json").read_text())
    return {"cpu": metrics.get("cpu"), "threads": metrics.get("threads")}


def model_free(column: str) -> bool:
    """Whether a pairs.parquet column is computed without the trained models (Table I, the clean
    probe, no movement and the oracle, the probes' way out)."""
    return column.startswith(MODEL_FREE) or "_baseline_" in column or "_oracle_" in column


def entry_of(commands: list[list[str]], work: Path, report: Path, models: Path, started: float) -> dict:
    """A run's stored figures: its commands as the docs show them, its report, its APDC's."""
    full = json.loads((report / "report.json").read_text())
    apdc = json.loads((models / "apdc.metrics.json").read_text())
    return {"commands": [shown(["occgen", *c], work) for c in commands],
            "report": {k: full[k] for k in KEEP if k in full},
            "apdc": {k: apdc[k] for k in ("val_accuracy", "feature_map", "precision", "features_precision")},
            "minutes": round((time.time() - started) / 60, 1)}


def made(recognizer: str) -> dict:
    return {"commit": commit(), "time": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "precision": PRECISION,
            "seed": SEED, "recognizer": recognizer}


def run_before(work: Path, pairs: Path, images: Path) -> dict:
    """The README's pipeline before the one measure: the face-region demo, probes under the crop."""
    started, demo = time.time(), work / BEFORE_DEMO
    report = demo / "fold10-image"
    command = eval_command(BEFORE_DEMO, demo, report, pairs, images)
    command[command.index("--occlusion-of") + 1] = "image"
    commands = [demo_command(BEFORE_DEMO, demo), command]
    for c in commands:
        occgen(*c)
    return {**entry_of(commands, work, report, demo, started), "made": made(RUNS[BEFORE_DEMO][0])}


def run_lfw(recognizer: str, where: str) -> dict:
    """The lfw-train point ``where`` with ``recognizer``: each step of it that has no output yet."""
    started = time.time()
    point = scaling_curve.run_point(where, scaling_curve.WORK, recognizer)
    rec = scaling_curve.point_dir(where, scaling_curve.WORK, recognizer)
    commands = [c for _, c in scaling_curve.point_steps(where, scaling_curve.WORK, recognizer)]
    entry = entry_of(commands, scaling_curve.WORK, rec / "fold10", rec / "models", started)
    entry["point"] = {k: point[k] for k in ("point", "scenes", "people", "mr_val_mae", "cpu")}
    return {**entry, "made": made(recognizer)}


def run_all(work: Path, runs: list[str], pairs: Path, images: Path) -> dict:
    """Run each documented command; the figures, with what made them."""
    import pyarrow.parquet as pq

    results = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {"runs": {}}
    for run in runs:
        if run == BEFORE_RUN or run in LFW_RUNS:
            results["runs"][run] = run_before(work, pairs, images) if run == BEFORE_RUN else run_lfw(*LFW_RUNS[run])
            RESULTS.write_text(json.dumps(results, indent=1) + "\n")
            continue
        demo, report = work / run, work / run / "fold10"
        started = time.time()
        commands = [demo_command(run, demo), eval_command(run, demo, report, pairs, images)]
        for c in commands:
            occgen(*c)
        entry = entry_of(commands, work, report, demo, started)
        table = pq.read_table(report / "pairs.parquet").to_pandas()
        entry.update(derived(table))
        if run == DEFAULT_RUN:
            from occgen.evaluation.statistics import balanced_subset

            rows = balanced_subset(table["same"].to_numpy(), CHEAP_PAIRS)
            columns = ["pair", "t2_way_out"] + [c for c in table.columns if c.endswith(CHECKED)]
            entry["check"] = {c: table[c].iloc[rows].tolist() for c in columns}
            entry["models_sha256"] = model_hashes(demo)
            entry["models_made_on"] = made_on(demo)
            bf16 = work / run / "fold10-bf16"
            command = eval_command(run, demo, bf16, pairs, images, "--steps", "8")
            command[command.index("--precision") + 1] = "bf16"
            occgen(*command)
            entry["bf16"] = {"command": shown(["occgen", *command], work),
                             "report": {k: v for k, v in json.loads((bf16 / "report.json").read_text()).items()
                                        if k in ("table1", "precision", "table2")}}
            chip = work / "chip_warp.json"
            print("+ python bench/bench_chip_warp.py", flush=True)
            subprocess.run([sys.executable, str(ROOT / "bench" / "bench_chip_warp.py"), "--pairs", str(pairs),
                            "--images", str(images), "--json", str(chip)], check=True, stdout=subprocess.DEVNULL)
            entry["chip_warp"] = json.loads(chip.read_text())
        entry["made"] = made(RUNS[run][0])
        results["runs"][run] = entry
        RESULTS.write_text(json.dumps(results, indent=1) + "\n")
    return results


def per_pair(table, step: str) -> dict:
    """What the move-set comparison reads of one report's pairs.parquet (``table``, a DataFrame)."""
    out = {"way_out": table["t2_way_out"].tolist(), "needed": table["t2_needed"].tolist(),
           "placed": table["t2_placed"].tolist()}
    for m in COMPARED:
        out[m] = {k: table[f"t2_s{step}_{m}_{k}"].tolist() for k in ("correct", "moves", "travel")}
    return out


def run_moves(work: Path, pairs: Path, images: Path, results: dict) -> dict:
    """The move-set and several-occluder runs: demos composed with MOVE_RUNS' settings, each
    evaluated with one and two occluders per probe, and the default run's demo with two."""
    import pyarrow.parquet as pq

    from occgen import formats
    from occgen.evaluation.statistics import mcnemar_exact

    moves_results = {"runs": {}}
    demos = {DEFAULT_RUN: (work / DEFAULT_RUN, None)}
    for name, (move_set, occluders) in MOVE_RUNS.items():
        demos[name] = (work / name, demo_command(DEFAULT_RUN, work / name, "--moves", move_set, "--occluders",
                                                 occluders))
    for name, (demo, command) in demos.items():
        started = time.time()
        commands = [command] if command else []
        if command:
            occgen(*command)
        entry = {"probes": {}}
        for k in PROBE_OCCLUDERS:
            if name == DEFAULT_RUN and k == "1":
                report = demo / "fold10"  # the default run's own evaluation
            else:
                report = demo / f"fold10-occluders{k}"
                c = eval_command(DEFAULT_RUN, demo, report, pairs, images, "--occluders", k)
                occgen(*c)
                commands.append(c)
            full = json.loads((report / "report.json").read_text())
            table = pq.read_table(report / "pairs.parquet").to_pandas()
            entry["probes"][k] = {"report": {key: full[key] for key in ("pairs", "table2", "apdc_direction_accuracy",
                                                                        "table2_by_way_out", "probes_not_placed")},
                                  "per_pair": {step: per_pair(table, step) for step in full["table2"]}}
        apdc = json.loads((demo / "apdc.metrics.json").read_text())
        entry.update(commands=[shown(["occgen", *c], work) for c in commands],
                     apdc={key: apdc[key] for key in ("val_accuracy", "class_names")},
                     scenes=formats.read_manifest(demo / "scenes")["counters"],
                     minutes=round((time.time() - started) / 60, 1))
        entry["made"] = {"commit": commit(), "time": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                         "precision": PRECISION, "seed": SEED, "recognizer": "dlib"}
        moves_results["runs"][name] = entry
    # axis against diagonal moves, on the same probes
    axis, diagonal = (moves_results["runs"][n]["probes"] for n in MOVE_RUNS)
    compare = {}
    for k in PROBE_OCCLUDERS:
        a, d = axis[k]["per_pair"], diagonal[k]["per_pair"]
        steps = {}
        for step in a:
            steps[step] = {m: {"p": mcnemar_exact(a[step][m]["correct"], d[step][m]["correct"]),
                               "axis_only_right": int(np.sum(np.array(a[step][m]["correct"]) & ~np.array(d[step][m]["correct"]))),
                               "diagonal_only_right": int(np.sum(~np.array(a[step][m]["correct"]) & np.array(d[step][m]["correct"]))),
                               **{f"{side}_{key}": float(np.mean(src[step][m][key])) for side, src in (("axis", a), ("diagonal", d))
                                  for key in ("correct", "moves", "travel")}}
                           for m in COMPARED}
        first = next(iter(a))
        occluded = np.array([w != "none" for w in a[first]["way_out"]]) & np.array(a[first]["placed"])
        na, nd = np.array(a[first]["needed"])[occluded], np.array(d[first]["needed"])[occluded]
        shorter = (na - nd) / na
        diagonal_way = np.array([w in ("up-left", "up-right", "down-left", "down-right") for w in d[first]["way_out"]])
        compare[k] = {"steps": steps, "probes": int(occluded.sum()),
                      "needed_axis": {f"p{q}": float(np.percentile(na, q)) for q in (50, 90)},
                      "needed_diagonal": {f"p{q}": float(np.percentile(nd, q)) for q in (50, 90)},
                      "shorter": {f"p{q}": float(np.percentile(shorter, q)) for q in (50, 90)},
                      "diagonal_shorter": float(np.mean(diagonal_way[occluded]))}
    moves_results["compare"] = compare
    for entry in moves_results["runs"].values():  # the per-pair arrays were for the comparison only
        for probes in entry["probes"].values():
            probes.pop("per_pair")
    results["moves"] = moves_results
    RESULTS.write_text(json.dumps(results, indent=1) + "\n")
    return results


# ----------------------------------------------------------------------------------- the tables


def pct(v) -> str:
    return "" if v is None else f"{100 * v:.2f}"


def ci(r: dict) -> str:
    return f"{100 * r['ci95'][0]:.1f}-{100 * r['ci95'][1]:.1f}"


def p_text(v: float) -> str:
    return "<0.001" if v < 0.001 else f"{v:.3f}" if v < 0.1 else f"{v:.2f}"


def stamp(entry: dict) -> str:
    m = entry["made"]
    return (f"*Generated by `scripts/gen_eval_doc.py` from commit {m['commit']}, {m['time']}: {m['precision']}, "
            f"seed {m['seed']}, recognizer {m['recognizer']}, occlusion of the "
            f"{'crop' if entry['report']['occlusion_of'] == 'image' else 'face region'}, "
            f"{entry['report']['pairs']} pairs.*")


def stamp_runs(entries: list[dict]) -> str:
    """The stamp of a table made from several runs: their commits, times and recognizers."""
    made = [e["made"] for e in entries]
    commits = ", ".join(dict.fromkeys(m["commit"] for m in made))
    times = sorted(m["time"] for m in made)
    when = times[0] if times[0] == times[-1] else f"{times[0]} to {times[-1]}"
    recognizers = " and ".join(dict.fromkeys(m["recognizer"] for m in made))
    return (f"*Generated by `scripts/gen_eval_doc.py` from commit {commits}, {when}: {made[0]['precision']}, seed "
            f"{made[0]['seed']}, recognizers {recognizers}, {entries[0]['report']['pairs']} pairs.*")


def p_of(report: dict, step: str, a: str, b: str) -> float:
    pw = report["pairwise"][step]
    return pw["p"][pw["methods"].index(a)][pw["methods"].index(b)]


def name_of(method: str) -> str:
    from occgen.evaluation.names import method_name

    return method_name(method)


def block_commands(results: dict) -> str:
    e = results["runs"][DEFAULT_RUN]
    r = e["report"]
    aligned = ", ".join(f"{n} {k}" for k, n in r["alignment"].items())
    return "\n".join([stamp(e), "", "```", *e["commands"], "```", "",
                      f"Faces aligned: {aligned} (hog: dlib's HOG detector; cnn: its CNN detector, where HOG found "
                      f"none). Pairs with a face not found: {r['pairs_failed']}. The APDC's validation accuracy on "
                      f"the demo's held-out people: {e['apdc']['val_accuracy']:.3f} (map {e['apdc']['feature_map']}); "
                      f"it picked the right direction for {100 * r['apdc_direction_accuracy']:.1f}% of the Table II "
                      f"probes. Eval took {r['seconds'] / 60:.1f} minutes on two cores."])


def block_needed(results: dict) -> str:
    e = results["runs"][DEFAULT_RUN]
    n = e["needed_move"]
    return (f"the needed move is {n['p50']:.1f} camera units at the median, {n['p10']:.1f} to {n['p90']:.1f} from the "
            f"10th to the 90th percentile ({n['probes']} probes; `t2_needed` in `pairs.parquet`).")


def block_table1(results: dict) -> str:
    e = results["runs"][DEFAULT_RUN]
    t1 = e["report"]["table1"]
    return "\n".join([stamp(e), "", "| occlusion | " + " | ".join(f"{float(k):.0%}" for k in t1) + " |",
                      "|---|" + "---|" * len(t1),
                      "| occgen (dlib) | " + " | ".join(pct(v["mean"]) for v in t1.values()) + " |",
                      "| 95% interval | " + " | ".join(ci(v) for v in t1.values()) + " |",
                      "| the paper (ArcFace R50) | " + " | ".join(f"{v['paper']:.2f}" for v in t1.values()) + " |"])


def table2_lines(report: dict, methods, with_moves: bool = False, paper: bool = True) -> list[str]:
    t2 = report["table2"]
    steps = list(t2)
    head = "| method | " + " | ".join(f"step {s}" for s in steps) + (" | the paper |" if paper else " |")
    lines = [head, "|---|" + "---|" * (len(steps) + (1 if paper else 0))]
    for m in methods:
        if m not in t2[steps[0]]:
            continue
        cells = []
        for s in steps:
            r = t2[s][m]
            cells.append(f"{pct(r['mean'])} ({ci(r)})" + (f", {r['moves']:.2f}" if with_moves else ""))
        ref = t2[steps[0]][m].get("paper")
        lines.append(f"| {name_of(m)} | " + " | ".join(cells) + (f" | {'' if ref is None else f'{ref:.2f}'} |"
                                                                  if paper else " |"))
    return lines


def block_table2(results: dict) -> str:
    e = results["runs"][DEFAULT_RUN]
    return "\n".join([stamp(e), "", "Accuracy in percent (95% interval), mean moves after the comma:", "",
                      *table2_lines(e["report"], MAIN_METHODS, with_moves=True)])


def block_claims(results: dict) -> str:
    """The sentences that read the default run's Table II, made from its figures."""
    r = results["runs"][DEFAULT_RUN]["report"]
    t2 = r["table2"]
    steps = list(t2)
    gaps = lambda m: ", ".join(f"{t2[s][m]['gap_recovered']:.0%}" for s in steps)  # noqa: E731
    out = [f"Share of the gap recovered at steps {', '.join(steps)}: APDC with one step {gaps('apdc_1')}; the full "
           f"method {gaps('apdc_mr')}; the closed loop {gaps('apdc_mr_3')}; the oracle {gaps('oracle')}."]
    if any(t2[s][m]["gap_recovered"] > 1 for s in steps for m in t2[s]):
        out.append("A share above 100% is no error: a moved view can score better than the original probe.")
    significant = [(s, m) for s in steps for m in t2[s] if m not in ("baseline", "clean")
                   and t2[s][m]["p_vs_baseline"] < 0.01]
    active = [(s, m) for s in steps for m in t2[s] if m not in ("baseline", "clean", "oracle")]
    not_sig = [f"{name_of(m)} at step {s}" for s, m in active if (s, m) not in significant]
    if not_sig:
        out.append(f"Against no movement, {len(active) - len(not_sig)} of the {len(active)} active method-step cells "
                   f"are significant (McNemar p < 0.01); not: {', '.join(not_sig)}.")
    else:
        out.append("Against no movement, every active method is significant at every step (McNemar p < 0.01).")
    holds = [(s, p_of(r, s, "apdc_mr", "apdc_3")) for s in steps if t2[s]["apdc_mr"]["mean"] > t2[s]["apdc_3"]["mean"]]
    fails = [(s, p_of(r, s, "apdc_mr", "apdc_3")) for s in steps if t2[s]["apdc_mr"]["mean"] <= t2[s]["apdc_3"]["mean"]]
    words = lambda xs: ", ".join(f"{s} (p = {p_text(p)})" for s, p in xs)  # noqa: E731
    claim = "The paper's claim, the full method's two moves above the APDC's three: "
    claim += (f"it holds here at step{'s' if len(holds) > 1 else ''} {words(holds)}" if holds else "it holds at no step")
    claim += (f", and not at step{'s' if len(fails) > 1 else ''} {words(fails)}" if fails else "")
    sig = [(s, p) for s, p in holds + fails if p < 0.05]
    if sig:
        claim += "; significant at the 5% level: " + ", ".join(
            f"step {s}, where {'the full method' if t2[s]['apdc_mr']['mean'] > t2[s]['apdc_3']['mean'] else 'the APDC with three steps'} "
            "leads" for s, _ in sig)
    out.append(claim + ("." if sig else f"; on {r['pairs']} pairs no difference between the two is significant."))
    loop = [(s, t2[s]["apdc_mr_3"]["mean"] - t2[s]["apdc_mr"]["mean"], p_of(r, s, "apdc_mr_3", "apdc_mr"),
             t2[s]["apdc_mr_3"]["moves"] - t2[s]["apdc_mr"]["moves"]) for s in steps]
    out.append("The closed loop against the full method: " + "; ".join(
        f"step {s} {'+' if d >= 0 else ''}{100 * d:.2f} points (p = {p_text(p)}, {dm:+.2f} moves)"
        for s, d, p, dm in loop) + ".")
    return " ".join(out)


def block_by_level(results: dict) -> str:
    e = results["runs"][DEFAULT_RUN]
    r = e["report"]
    step = "8" if "8" in r["table2"] else list(r["table2"])[0]
    lines = [stamp(e), "", f"Step {step}; percent of the pairs called right in each group, with its pair count:", ""]
    for title, block, groups in (("occlusion level drawn", r["table2_by_level"], r["table2_by_level"]["bins"]),
                                 ("true way out", r["table2_by_way_out"], r["table2_by_way_out"]["directions"])):
        b = block["steps"][step]
        lines += [f"| {title} | " + " | ".join(groups) + " |", "|---|" + "---|" * len(groups),
                  "| pairs | " + " | ".join(map(str, b["pairs"])) + " |"]
        for m in ("baseline", "apdc_1", "apdc_3", "apdc_mr", "apdc_mr_3", "clean"):
            lines.append(f"| {name_of(m)} | " + " | ".join("" if v is None else f"{100 * v:.1f}"
                                                          for v in b["accuracy"][m]) + " |")
        lines += ["| the APDC's direction right | " + " | ".join(
            "" if v is None else f"{100 * v:.1f}" for v in block["apdc_direction_accuracy"]) + " |", ""]
    return "\n".join(lines).rstrip()


def block_operating_points(results: dict) -> str:
    e = results["runs"][DEFAULT_RUN]
    r = e["report"]
    step = "8" if "8" in r["table2"] else list(r["table2"])[0]
    rows = [(f"Table I, {float(k):.0%}", v["roc"]) for k, v in r["table1"].items()]
    rows += [(f"step {step}, {name_of(m)}", r["table2"][step][m]["roc"])
             for m in ("baseline", "apdc_1", "apdc_3", "apdc_mr", "apdc_mr_3", "oracle")]
    roc = rows[0][1]
    fars = [p["far"] for p in roc["tar_at_far"]]
    lines = [stamp(e), "", f"Over {roc['pairs']} pairs ({roc['genuine']} matched, {roc['impostors']} mismatched); a "
             "TAR at FAR f allows floor(f x mismatched) accepted impostors: "
             + ", ".join(f"{p['false_accepts_allowed']} at {p['far']:g}" for p in roc["tar_at_far"]) + ".", "",
             "| | AUC | EER | " + " | ".join(f"TAR@FAR={f:g}" for f in fars) + " |",
             "|---|---|---|" + "---|" * len(fars)]
    for name, x in rows:
        lines.append(f"| {name} | {x['auc']:.4f} | {100 * x['eer']:.2f}% | "
                     + " | ".join(f"{100 * p['tar']:.1f}%" for p in x["tar_at_far"]) + " |")
    return "\n".join(lines)


def block_both_mrs(results: dict) -> str:
    e = results["runs"][DEFAULT_RUN]
    r = e["report"]
    lines = [stamp(e), "", "| step | MR on the APDC's trials | travel | MR on the label's trials | travel | p | "
             "no movement |", "|---|---|---|---|---|---|---|"]
    for s, t in r["table2"].items():
        a, b = t["apdc_mr"], t["apdc_mr_compare"]
        lines.append(f"| {s} | {pct(a['mean'])} ({ci(a)}) | {a['travel']:.1f} | {pct(b['mean'])} ({ci(b)}) | "
                     f"{b['travel']:.1f} | {p_text(p_of(r, s, 'apdc_mr', 'apdc_mr_compare'))} | "
                     f"{pct(t['baseline']['mean'])} |")
    return "\n".join(lines)


def block_chip_warp(results: dict) -> str:
    e = results["runs"][DEFAULT_RUN]
    c = e["chip_warp"]
    (own, ro), (port, rp) = c["methods"].items()
    return "\n".join([stamp(e).replace("occlusion of the crop, ", ""), "",
                      "| descriptors | accuracy | 95% CI |", "|---|---|---|",
                      f"| dlib's own chips (`get_face_chip` from the photo, dlib's network) | {pct(ro['mean'])} ± "
                      f"{pct(ro['std'])} | {ci(ro)} |",
                      f"| occgen: 112 crop, fixed chip warp, the PyTorch port | {pct(rp['mean'])} ± {pct(rp['std'])} | "
                      f"{ci(rp)} |", "",
                      f"{c['only_dlib']} pair{'s are' if c['only_dlib'] != 1 else ' is'} right only with dlib's "
                      f"chips, {c['only_occgen']} only with occgen's (McNemar p = {p_text(c['p'])})."])


def block_recognizers(results: dict) -> str:
    runs = [r for r in ("dlib-image", "sface-image") if r in results["runs"]]
    es = [results["runs"][r] for r in runs]
    levels = list(es[0]["report"]["table1"])
    lines = [stamp_runs(es), "",
             "| | " + " | ".join(RUNS[r][0] for r in runs) + " |", "|---|" + "---|" * len(runs)]
    for k in levels:
        lines.append(f"| Table I, {float(k):.0%} | " + " | ".join(pct(e["report"]["table1"][k]["mean"]) for e in es)
                     + " |")
    lines.append("| baseline gap (clean minus no movement, Table II) | " + " | ".join(
        f"{100 * (e['report']['table2']['4']['clean']['mean'] - e['report']['table2']['4']['baseline']['mean']):.2f}"
        for e in es) + " |")
    lines.append("| APDC validation accuracy (demo scenes) | " + " | ".join(
        f"{e['apdc']['val_accuracy']:.3f} ({e['apdc']['feature_map']})" for e in es) + " |")
    lines.append("| APDC direction accuracy on the Table II probes | " + " | ".join(
        f"{100 * e['report']['apdc_direction_accuracy']:.1f}%" for e in es) + " |")
    if "sface-image" in results["runs"]:
        e = results["runs"]["sface-image"]
        lines += ["", "Table II with SFace (accuracy in percent, 95% interval, mean moves):", "",
                  *table2_lines(e["report"], MAIN_METHODS, with_moves=True, paper=False),
                  "| p, full method vs APDC 3 steps | " + " | ".join(
                      p_text(p_of(e["report"], s, "apdc_mr", "apdc_3")) for s in e["report"]["table2"]) + " |",
                  "| p, closed loop vs full method | " + " | ".join(
                      p_text(p_of(e["report"], s, "apdc_mr_3", "apdc_mr")) for s in e["report"]["table2"]) + " |"]
    return "\n".join(lines)


def block_recognizers_reading(results: dict) -> str:
    """The sentence that compares the two recognizers, made from the figures."""
    if "sface-image" not in results["runs"]:
        return ""
    d, f = (results["runs"][r]["report"] for r in ("dlib-image", "sface-image"))
    gap = lambda r: 100 * (r["table2"]["4"]["clean"]["mean"] - r["table2"]["4"]["baseline"]["mean"])  # noqa: E731
    more = "more" if f["table1"]["0.6"]["mean"] > d["table1"]["0.6"]["mean"] else "less"
    return (f"At 60% occlusion SFace keeps {pct(f['table1']['0.6']['mean'])}% against dlib's "
            f"{pct(d['table1']['0.6']['mean'])}% ({more} robust to occlusion as occgen measures it); its clean "
            f"accuracy is {pct(f['table1']['0']['mean'])}% against {pct(d['table1']['0']['mean'])}%, and its baseline "
            f"gap, what active perception can recover, is {gap(f):.2f} points against dlib's {gap(d):.2f}.")


def gap_text(r: dict) -> str:
    return "" if r["gap_recovered"] is None else f"{100 * r['gap_recovered']:.0f}%"


def gap_points(report: dict) -> str:
    """What active perception can recover: clean minus no movement, at the first step, in points."""
    t = next(iter(report["table2"].values()))
    return f"{100 * (t['clean']['mean'] - t['baseline']['mean']):.2f}"


def share_cells(report: dict, method: str) -> str:
    """A method's accuracy and share of the gap at each step, one cell per step."""
    return " | ".join(f"{pct(t[method]['mean'])} ({gap_text(t[method])})" for t in report["table2"].values())


SHARED_METHODS = ("baseline", "apdc_1", "apdc_3", "apdc_mr", "apdc_mr_3", "oracle", "clean")


def block_measure_change(results: dict) -> str:
    """Table II of the README's pipeline before one measure served compose and eval, and after."""
    if BEFORE_RUN not in results["runs"]:
        return ""
    before, after = results["runs"][BEFORE_RUN], results["runs"][DEFAULT_RUN]
    steps = list(after["report"]["table2"])
    lines = [stamp_runs([before, after]), "",
             "Accuracy in percent (share of the gap recovered), on the same pairs and the same probes (drawn under "
             "the crop's measure):", "",
             "| method | " + " | ".join(f"before, step {s}" for s in steps) + " | "
             + " | ".join(f"after, step {s}" for s in steps) + " |", "|---|" + "---|" * (2 * len(steps))]
    for m in SHARED_METHODS:
        lines.append(f"| {name_of(m)} | {share_cells(before['report'], m)} | {share_cells(after['report'], m)} |")
    lines.append("| p, full method vs APDC 3 steps | " + " | ".join(
        p_text(p_of(e["report"], s, "apdc_mr", "apdc_3")) for e in (before, after) for s in steps) + " |")
    lines += ["", "| | before | after |", "|---|---|---|",
              "| the training scenes' measure | the face region | the crop |",
              "| the APDC's direction accuracy on the probes | " + " | ".join(
                  f"{100 * e['report']['apdc_direction_accuracy']:.1f}%" for e in (before, after)) + " |"]

    def shares(e: dict) -> str:
        return " / ".join(gap_text(t["apdc_mr"]) for t in e["report"]["table2"].values())

    lines += ["", f"With one measure from compose to eval, the full method recovers {shares(after)} of the gap at "
              f"steps {' / '.join(steps)}, where the README's pipeline before it recovered {shares(before)}; the "
              f"APDC picks the true way out for {100 * after['report']['apdc_direction_accuracy']:.0f}% of the "
              f"probes, against {100 * before['report']['apdc_direction_accuracy']:.0f}%."]
    return "\n".join(lines)


LFW_COLUMNS = (("dlib-image", "dlib, demo"), ("lfw-dlib-5000", "dlib, lfw-train 5,000"),
               ("lfw-dlib-15000", "dlib, lfw-train 15,000"), ("sface-image", "sface, demo"),
               ("lfw-sface-5000", "sface, lfw-train 5,000"))


#: the lfw-train runs whose whole Table II the docs show: the best dlib point, and SFace's
FULL_TABLES = ("lfw-dlib-15000", "lfw-sface-5000")


def trained_on(entry: dict) -> str:
    p = entry.get("point")
    return f"{p['scenes']:,} scenes of {p['people']:,} people" if p else "600 scenes of 8 people"


def block_lfw_train(results: dict) -> str:
    """The shipped sample's demo models beside the best lfw-train models, with each recognizer."""
    runs = [(r, label) for r, label in LFW_COLUMNS if r in results["runs"]]
    if not any(r in LFW_RUNS for r, _ in runs):
        return ""
    es = [results["runs"][r] for r, _ in runs]
    steps = list(es[0]["report"]["table2"])

    def row(title: str, cell) -> str:
        return f"| {title} | " + " | ".join(cell(e) for e in es) + " |"

    def at(e: dict, s: str, m: str) -> dict:
        return e["report"]["table2"][s][m]

    lines = [stamp_runs(es), "", "| | " + " | ".join(label for _, label in runs) + " |", "|---|" + "---|" * len(runs),
             row("trained on", trained_on),
             row("APDC validation accuracy (its held-out people)", lambda e: f"{e['apdc']['val_accuracy']:.3f}"),
             row("APDC direction accuracy on the Table II probes",
                 lambda e: f"{100 * e['report']['apdc_direction_accuracy']:.1f}%"),
             row("baseline gap, points", lambda e: gap_points(e["report"]))]
    for s in steps:
        for m in ("apdc_1", "apdc_3", "apdc_mr", "apdc_mr_3"):
            lines.append(row(f"step {s}, {name_of(m)}",
                             lambda e, s=s, m=m: f"{pct(at(e, s, m)['mean'])} ({gap_text(at(e, s, m))})"))
        for b in ("apdc_3", "apdc_1"):
            lines.append(row(f"step {s}, p: full method vs {name_of(b)}",
                             lambda e, s=s, b=b: p_text(p_of(e["report"], s, "apdc_mr", b))))
    for r, label in runs:
        if r in FULL_TABLES:
            e = results["runs"][r]
            lines += ["", f"Table II, {label} models ({trained_on(e)}; accuracy in percent, 95% interval, mean "
                          "moves):", "", *table2_lines(e["report"], MAIN_METHODS, with_moves=True, paper=False)]
    return "\n".join(lines)


def block_lfw_reading(results: dict) -> str:
    """What the side-by-side table says of the full method against three APDC steps, by recognizer."""
    runs = [(r, label) for r, label in LFW_COLUMNS if r in results["runs"]]
    if not any(r in LFW_RUNS for r, _ in runs):
        return ""
    out = []
    for recognizer in ("dlib", "sface"):
        mine = [(r, label) for r, label in runs if label.startswith(recognizer)]
        cells, found = 0, []
        for r, label in mine:
            report = results["runs"][r]["report"]
            for s, t in report["table2"].items():
                cells += 1
                p = p_of(report, s, "apdc_mr", "apdc_3")
                if p < 0.05:
                    lead = "the full method leads" if t["apdc_mr"]["mean"] > t["apdc_3"]["mean"] else "three steps lead"
                    found.append(f"{label.split(', ', 1)[1]} at step {s}, where {lead} (p = {p_text(p)})")
        report = results["runs"][mine[0][0]]["report"]
        t = next(iter(report["table2"].values()))
        gap = round((t["clean"]["mean"] - t["baseline"]["mean"]) * report["pairs"])
        out.append(f"With {recognizer} (a baseline gap of {gap} of the {report['pairs']} pairs), the full method and "
                   f"three APDC steps differ significantly (McNemar p < 0.05) in {len(found)} of {cells} cells"
                   + (": " + "; ".join(found) if found else "") + ".")
    return " ".join(out)


def block_lfw_commands(results: dict) -> str:
    """The commands of each lfw-train point, as the docs show them."""
    lines = []
    for run in LFW_RUNS:
        if run in results["runs"]:
            lines += [f"{run}:", "", "```", *results["runs"][run]["commands"], "```", ""]
    return "\n".join(lines).rstrip()


def shape(table1: dict) -> tuple[str, float]:
    """The first level below 90%, and the fall from 40% to 60%, in points."""
    below = next((f"{float(k):.0%}" for k, v in table1.items() if float(k) > 0 and 100 * v["mean"] < 90), "none")
    return below, 100 * (table1["0.4"]["mean"] - table1["0.6"]["mean"])


def block_measures(results: dict) -> str:
    runs = [r for r in RUNS if r in results["runs"]]
    first = results["runs"][runs[0]]
    levels = list(first["report"]["table1"])
    lines = [stamp_runs([results["runs"][r] for r in runs]), "",
             "| run | " + " | ".join(f"{float(k):.0%}" for k in levels) + " | below 90% from | fall 40%→60% | "
             "baseline gap |", "|---|" + "---|" * (len(levels) + 3)]
    for run in runs:
        r = results["runs"][run]["report"]
        below, fall = shape(r["table1"])
        gap = 100 * (r["table2"]["4"]["clean"]["mean"] - r["table2"]["4"]["baseline"]["mean"])
        lines.append(f"| {run.replace('-', ' ')} | " + " | ".join(pct(r["table1"][k]["mean"]) for k in levels)
                     + f" | {below} | {fall:.2f} | {gap:.2f} |")
    paper = {k: v["paper"] for k, v in first["report"]["table1"].items()}
    below = next((f"{float(k):.0%}" for k, v in paper.items() if float(k) > 0 and v < 90), "none")
    lines.append("| the paper (ArcFace R50) | " + " | ".join(f"{paper[k]:.2f}" for k in levels)
                 + f" | {below} | {paper['0.4'] - paper['0.6']:.2f} | "
                 f"{first['report']['table2']['4']['clean']['paper'] - first['report']['table2']['4']['baseline']['paper']:.2f} |")
    for run in runs:
        r = results["runs"][run]["report"]
        t2 = r["table2"]
        lines += ["", f"Table II, {run.replace('-', ' ')} (accuracy in percent; the share of the gap recovered "
                  "in brackets):", "", "| method | " + " | ".join(f"step {s}" for s in t2) + " |",
                  "|---|" + "---|" * len(t2)]
        for m in ("baseline", "apdc_1", "apdc_3", "apdc_mr", "apdc_mr_3", "clean"):
            lines.append(f"| {name_of(m)} | " + " | ".join(
                f"{pct(t2[s][m]['mean'])} ({t2[s][m]['gap_recovered']:.0%})" for s in t2) + " |")
    return "\n".join(lines)


def block_measures_reading(results: dict) -> str:
    """The sentences that compare the measures, made from the figures."""
    out = []
    for rec in ("dlib", "sface"):
        if f"{rec}-region" not in results["runs"] or f"{rec}-image" not in results["runs"]:
            continue
        region, image = (shape(results["runs"][f"{rec}-{m}"]["report"]["table1"]) for m in ("region", "image"))
        where = lambda level: "never falls below 90%" if level == "none" else f"falls below 90% at {level}"  # noqa: E731
        out.append(f"With {rec}, accuracy {where(region[0])} over the face region and {where(image[0])} over the "
                   f"crop, and loses {region[1]:.2f} points from 40% to 60% over the region against {image[1]:.2f} "
                   "over the crop.")
    paper = results["runs"][DEFAULT_RUN]["report"]["table1"]
    below = next((f"{float(k):.0%}" for k, v in paper.items() if float(k) > 0 and v["paper"] < 90), "no level")
    out.append(f"The paper's ArcFace falls below 90% at {below} and loses "
               f"{paper['0.4']['paper'] - paper['0.6']['paper']:.2f} points from 40% to 60%.")
    return " ".join(out)


def block_bf16(results: dict) -> str:
    e = results["runs"][DEFAULT_RUN]
    fp32, bf16 = e["report"]["table1"], e["bf16"]["report"]["table1"]
    worst = max(abs(fp32[k]["mean"] - bf16[k]["mean"]) for k in fp32)
    clean = abs(fp32["0"]["mean"] - bf16["0"]["mean"])
    return "\n".join([stamp(e), "", "```", e["commands"][0], e["commands"][1], e["bf16"]["command"], "```", "",
                      "| LFW fold 10, Table I | " + " | ".join(f"{float(k):.0%}" for k in fp32) + " |",
                      "|---|" + "---|" * len(fp32),
                      "| fp32 | " + " | ".join(pct(v["mean"]) for v in fp32.values()) + " |",
                      "| bf16 (the recognizer; the same fp32 models) | " + " | ".join(pct(v["mean"]) for v in bf16.values())
                      + " |", "",
                      f"The clean accuracy moves by {100 * clean:.2f} points in bf16 (the target: within 0.1, "
                      f"{'met' if 100 * clean <= 0.1 + 1e-9 else 'not met'}); the largest move at any level is "
                      f"{100 * worst:.2f} points."])


def moves_stamp(results: dict) -> str:
    return stamp_runs([{**e, "report": {"pairs": e["probes"]["1"]["report"]["pairs"]}}
                       for e in results["moves"]["runs"].values()])


def block_moves_commands(results: dict) -> str:
    runs = results["moves"]["runs"]
    lines = [moves_stamp(results), "", "```"]
    for name in MOVE_RUNS:
        lines += runs[name]["commands"]
    lines += [c for c in runs[DEFAULT_RUN]["commands"]] + ["```", ""]
    for name, (move_set, occluders) in MOVE_RUNS.items():
        e = runs[name]
        n = e["scenes"]["occluders"]
        lines.append(f"- `{name}`: {move_set} moves, {occluders} occluders per scene "
                     f"({', '.join(f'{v} with {k}' for k, v in sorted(n.items()))} of "
                     f"{e['scenes']['samples']} scenes); the APDC's validation accuracy "
                     f"{e['apdc']['val_accuracy']:.3f} over {len(e['apdc']['class_names'])} classes.")
    return "\n".join(lines)


def probes_word(k: str) -> str:
    return f"{k} occluder{'s' if k != '1' else ''}"


def block_moves_axis_diagonal(results: dict) -> str:
    compare = results["moves"]["compare"]
    lines = [moves_stamp(results), ""]
    for k, c in compare.items():
        lines += [f"**{probes_word(k)} per probe** ({c['probes']} occluded probes):", "",
                  "| method | step | axis: accuracy, moves, travel | diagonal: accuracy, moves, travel | "
                  "McNemar p (axis right only / diagonal right only) |", "|---|---|---|---|---|"]
        for step, methods in c["steps"].items():
            for m, r in methods.items():
                lines.append(f"| {name_of(m)} | {step} | {pct(r['axis_correct'])}, {r['axis_moves']:.2f}, "
                             f"{r['axis_travel']:.1f} | {pct(r['diagonal_correct'])}, {r['diagonal_moves']:.2f}, "
                             f"{r['diagonal_travel']:.1f} | {p_text(r['p'])} ({r['axis_only_right']} / "
                             f"{r['diagonal_only_right']}) |")
        lines.append("")
    return "\n".join(lines).rstrip()


def block_moves_way_out(results: dict) -> str:
    compare = results["moves"]["compare"]
    lines = [moves_stamp(results), "", "| probes | occluded | shortest way out, axis moves (median, 90th pct) | "
             "with diagonal moves | shorter by (median, 90th pct) | diagonal is the shortest |", "|---|---|---|---|---|---|"]
    for k, c in compare.items():
        lines.append(f"| {probes_word(k)} | {c['probes']} | {c['needed_axis']['p50']:.1f}, "
                     f"{c['needed_axis']['p90']:.1f} | {c['needed_diagonal']['p50']:.1f}, "
                     f"{c['needed_diagonal']['p90']:.1f} | {100 * c['shorter']['p50']:.0f}%, "
                     f"{100 * c['shorter']['p90']:.0f}% | {100 * c['diagonal_shorter']:.0f}% |")
    return "\n".join(lines)


def block_moves_multi(results: dict) -> str:
    runs = results["moves"]["runs"]
    columns = [("baseline", "4")] + [(m, step) for m in COMPARED for step in ("4", "12")] + [("oracle", "4")]
    head = " | ".join(name_of(m) if m in ("baseline", "oracle") else f"{name_of(m)}, step {step}"
                      for m, step in columns)
    lines = [moves_stamp(results), "", f"| models | probes | APDC picks the way out | {head} |",
             "|---|---|---|" + "---|" * len(columns)]
    for name in (DEFAULT_RUN, *MOVE_RUNS):
        label = "default (axis, 1 occluder)" if name == DEFAULT_RUN else name
        for k in PROBE_OCCLUDERS:
            r = runs[name]["probes"][k]["report"]
            lines.append(f"| {label} | {probes_word(k)} | {100 * r['apdc_direction_accuracy']:.1f}% | "
                         + " | ".join(pct(r["table2"][step][m]["mean"]) for m, step in columns) + " |")
    return "\n".join(lines)


BLOCKS = {"fold10-commands": block_commands, "fold10-needed": block_needed, "fold10-table1": block_table1, "fold10-table2": block_table2,
          "fold10-claims": block_claims, "fold10-by-group": block_by_level,
          "fold10-operating-points": block_operating_points, "fold10-both-mrs": block_both_mrs,
          "chip-warp": block_chip_warp, "recognizers": block_recognizers,
          "recognizers-reading": block_recognizers_reading, "measures": block_measures,
          "measures-reading": block_measures_reading, "bf16": block_bf16, "moves-commands": block_moves_commands,
          "moves-axis-diagonal": block_moves_axis_diagonal, "moves-way-out": block_moves_way_out,
          "moves-multi": block_moves_multi, "measure-change": block_measure_change, "lfw-train": block_lfw_train,
          "lfw-train-reading": block_lfw_reading,
          "lfw-train-commands": block_lfw_commands}
MARKER = re.compile(r"<!-- eval-doc:([\w-]+) -->\n(.*?)<!-- /eval-doc:\1 -->", re.S)


def rendered(text: str, results: dict) -> str:
    def fill(m: re.Match) -> str:
        return f"<!-- eval-doc:{m.group(1)} -->\n{BLOCKS[m.group(1)](results)}\n<!-- /eval-doc:{m.group(1)} -->"
    return MARKER.sub(fill, text)


def write_docs(results: dict) -> None:
    for doc in DOCS:
        doc.write_text(rendered(doc.read_text(), results))


def check_docs(results: dict) -> list[str]:
    """The docs' blocks that differ from what the stored figures give (and unknown blocks)."""
    stale = []
    for doc in DOCS:
        text = doc.read_text()
        for m in MARKER.finditer(text):
            if m.group(1) not in BLOCKS:
                stale.append(f"{doc.name}: unknown block {m.group(1)}")
            elif m.group(2).rstrip("\n") != BLOCKS[m.group(1)](results):
                stale.append(f"{doc.name}: block {m.group(1)}")
    return stale


def cheap(work: Path, results: dict, pairs: Path, images: Path, make_demo: bool = True) -> tuple[list[str], str]:
    """The default demo again (``make_demo``; else the one already in ``work``), then eval on 40
    of the pairs: their per-pair figures must be the stored run's (the probes of a pair do not
    depend on the subset).

    Returns the columns that differ, and a note.  A moves or way-out column may not differ at
    all, a distance or travel column by no more than 1e-4 (relative, and absolute near 0: the
    views are embedded in other batches than in the whole run, which moves float32 results by
    about 1e-6).  The demo's models must be the documented run's bit for bit where they were
    trained on the same kind of CPU with the same threads (a training reproduces there, see
    docs/eval.md); on another kind the columns of the methods that use the APDC or the MR are left
    out, and the note says so."""
    import pyarrow.parquet as pq

    entry = results["runs"][DEFAULT_RUN]
    stored = entry["check"]
    demo, report = work / DEFAULT_RUN, work / DEFAULT_RUN / "fold10-cheap"
    if make_demo:
        occgen(*demo_command(DEFAULT_RUN, demo))
    occgen(*eval_command(DEFAULT_RUN, demo, report, pairs, images, "--max-pairs", str(CHEAP_PAIRS)))
    table = pq.read_table(report / "pairs.parquet").to_pandas()
    if list(table["pair"]) != stored["pair"]:
        return [f"the subset's pairs differ: {list(table['pair'])[:5]}... against {stored['pair'][:5]}..."], ""
    same_models = model_hashes(demo) == entry.get("models_sha256")
    here, there = made_on(demo), entry.get("models_made_on")
    differ, note = [], ""
    if not same_models and here == there:
        differ.append(f"the models' weights, trained on the documented run's kind of CPU ({here['cpu']}, "
                      f"{here['threads']} threads), where they must be the same bits")
    elif not same_models:
        note = (f"the models were trained on {here['cpu']} with {here['threads']} threads, the documented run's on "
                f"{(there or {}).get('cpu')} with {(there or {}).get('threads')}: their weights differ in the last "
                "bits, so only the columns computed without them were compared")
    for column, want in stored.items():
        if column == "pair" or not (same_models or model_free(column)):
            continue
        got = table[column].to_numpy()
        want = np.asarray(want, dtype=got.dtype)
        same = np.array_equal(got, want) if got.dtype.kind in "OUSib" else \
            np.allclose(got, want, rtol=1e-4, atol=1e-4, equal_nan=True)
        if not same:
            differ.append(column)
    return differ, note


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--write", action="store_true", help="write the docs from the stored figures only")
    mode.add_argument("--check", action="store_true", help="fail if the docs differ from the stored figures")
    mode.add_argument("--cheap", action="store_true", help="rerun the default run on a few pairs and compare")
    ap.add_argument("--work", default=str(ROOT / "bench-out" / "eval-doc"), help="folder for the runs' outputs")
    ap.add_argument("--runs", default=",".join([*RUNS, BEFORE_RUN, *LFW_RUNS, "moves"]),
                    help="which runs, comma-separated: " + ", ".join(RUNS) + f", {BEFORE_RUN} (the "
                         f"{BEFORE_DEMO} demo under the crop's measure, after {BEFORE_DEMO}), "
                         + ", ".join(LFW_RUNS) + " (lfw-train points of scripts/scaling_curve.py, by recognizer), "
                         "moves (the move sets and several occluders, after dlib-image)")
    ap.add_argument("--pairs", default=str(DATA / "pairs.txt"))
    ap.add_argument("--images", default=str(DATA / "lfw-deepfunneled"))
    args = ap.parse_args()
    work, pairs, images = Path(args.work), Path(args.pairs), Path(args.images)
    if args.check or args.write:
        results = json.loads(RESULTS.read_text())
        if args.write:
            write_docs(results)
            return
        stale = check_docs(results)
        if stale:
            sys.exit("the docs' evaluation figures differ from docs/eval-results.json (run python "
                     "scripts/gen_eval_doc.py --write): " + "; ".join(stale))
        return
    if args.cheap:
        differ, note = cheap(work, json.loads(RESULTS.read_text()), pairs, images)
        if note:
            print(note)
        if differ:
            sys.exit("the documented run's per-pair figures are not what the code computes now: " + ", ".join(differ)
                     + "; regenerate them: python scripts/gen_eval_doc.py")
        print(f"the {CHEAP_PAIRS} pairs' figures match the documented run")
        return
    runs = args.runs.split(",")
    known = [*RUNS, BEFORE_RUN, *LFW_RUNS, "moves"]
    unknown = [r for r in runs if r not in known]
    if unknown:
        sys.exit(f"unknown runs {unknown}; known: {', '.join(known)}")
    results = run_all(work, [r for r in runs if r != "moves"], pairs, images)
    if "moves" in runs:  # after the default run, whose demo and evaluation it reads
        results = run_moves(work, pairs, images, results)
    write_docs(results)


if __name__ == "__main__":
    main()
