"""The runner: every documented command run, and the figures the docs show kept in
``docs/eval-results.json`` with the commit, the time and the commands that made them."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from . import scaling
from .settings import (
    BEFORE_DEMO,
    BEFORE_RUN,
    CHEAP_PAIRS,
    CHECKED,
    COMPARED,
    DEFAULT_RUN,
    LFW_RUNS,
    MOVE_RUNS,
    PRECISION,
    PROBE_OCCLUDERS,
    RESULTS,
    ROOT,
    RUNS,
    SEED,
    commit,
    demo_command,
    eval_command,
    occgen,
    shown,
)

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
    point = scaling.run_point(where, scaling.WORK, recognizer)
    rec = scaling.point_dir(where, scaling.WORK, recognizer)
    commands = [c for _, c in scaling.point_steps(where, scaling.WORK, recognizer)]
    entry = entry_of(commands, scaling.WORK, rec / "fold10", rec / "models", started)
    entry["point"] = {k: point[k] for k in ("point", "scenes", "people", "mr_val_mae", "cpu", "minutes",
                                            "total_minutes")}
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
