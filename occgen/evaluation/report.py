"""The evaluation's files: report.json, report.md, pairs.parquet (one row per pair), accuracy.png,
roc.png and preview.png."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from .. import storage
from ..core import imageio
from ..core.errors import OccgenError
from ..sim.scene import recorded
from . import methods, misses
from .figures import plot, preview, roc_plot
from .names import method_name
from .paper import CLAIM

ALIGNMENT = {"aligned": "already aligned crops", "hog": "by dlib's HOG detector", "cnn": "by dlib's CNN detector "
             "(HOG found none)", "centre": "at the photo's centre (no detector found one)", "not_found": "not found",
             "unreadable": "unreadable"}


MEASURE_WORDS = {"region": "the face region (`--occlusion-of region`)",
                 "image": "the whole 112x112 crop (`--occlusion-of image`)"}


def _cell(r: dict) -> str:
    return f"{100 * r['mean']:.2f} ± {100 * r['std']:.2f}"


def _ci(r: dict) -> str:
    lo, hi = r["ci95"]
    return f"{100 * lo:.1f}-{100 * hi:.1f}"


def _p(value) -> str:
    if value is None:
        return ""
    return "<0.001" if value < 0.001 else f"{value:.3f}"


def _paper(value, percent: bool = False) -> str:
    if value is None:
        return ""
    return f"{value:.0%}" if percent else f"{value:.2f}"


def markdown(report: dict) -> str:
    t1, t2 = report["table1"], report["table2"]
    figures = report.get("paper")
    unplaced = report.get("probes_not_placed", {})
    lines = [f"# Verification under occlusion: {report['protocol']}", "",
             f"{report['pairs']} pairs ({report['pairs_failed']} with a face not found, counted as errors), "
             f"recognizer `{report['recognizer']}`, 10-fold accuracy in percent (mean ± std over the folds; "
             "95% CI: Wilson interval over the pairs). Occlusion is a share of "
             + MEASURE_WORDS[recorded(report, "occlusion_of")] + ". " + threshold_words(report.get("threshold"))
             + f" Probe seed {report.get('seed', report['config'].get('seed'))}, recognizer precision "
             f"{report.get('precision')}" + _models_words(report.get("models")) + ".", ""]
    lines += [f"**Warning:** {w}" for w in report.get("pair_warnings", [])] + \
        ([""] if report.get("pair_warnings") else [])
    lines += ["## Table I: accuracy against occlusion of the second image", "",
             "| occlusion | " + " | ".join(f"{float(k):.0%}" for k in t1) + " |",
             "|---|" + "---|" * len(t1),
             "| accuracy | " + " | ".join(_cell(v) for v in t1.values()) + " |",
             "| 95% CI | " + " | ".join(_ci(v) for v in t1.values()) + " |",
             "| achieved occlusion (mean) | " + " | ".join(f"{v:.1%}" for v in report["table1_achieved_occlusion"].values()) + " |",
             "| probes not placed | " + " | ".join(str(unplaced.get(k, 0)) for k in t1) + " |"]
    if figures:
        lines.append("| the paper (ArcFace R50) | " + " | ".join(_paper(v.get("paper")) for v in t1.values()) + " |")
    lines += ["", "## Table II: active perception", "",
              f"Occlusion spread evenly over {report['config']['spread'][0]:.0%}-{report['config']['spread'][1]:.0%} "
              f"(mean achieved {report['table2_mean_occlusion']:.1%}; {unplaced.get('table2', 0)} probes not placed). "
              "One table per step size: the methods' order depends on it. p: McNemar's exact test on per-pair "
              "correctness against no movement and against APDC, 1 step."]
    for step, rows in t2.items():
        lines += ["", f"### step {step} camera units", "",
                  "| method | accuracy | 95% CI | p vs none | p vs APDC-1 | moves | travel | gap recovered | the paper | "
                  "paper's gap |", "|---|---|---|---|---|---|---|---|---|---|"]
        for name, r in rows.items():
            gap = "" if r.get("gap_recovered") is None else f"{r['gap_recovered']:.0%}"
            lines.append(f"| {method_name(name)} | {_cell(r)} | {_ci(r)} | {_p(r['p_vs_baseline'])} | "
                         f"{_p(r['p_vs_apdc_1'])} | {r['moves']:.2f} | {r['travel']:.1f} | {gap} | "
                         f"{_paper(r.get('paper'))} | {_paper(r.get('paper_gap_recovered'), True)} |")
        claim = paper_claim(rows, (report.get("pairwise") or {}).get(step))
        if claim:
            lines += ["", claim]
        if any((r.get("gap_recovered") or 0) > 1 for r in rows.values()):
            lines += ["", GAP_ABOVE_100]
    lines += _by_group(report)
    lines += _operating_points(report)
    lines.append("")
    lines += _direction(report)
    lines += misses.markdown(report.get("table2_misses"))
    rule = report.get("closed_loop_rule")
    if rule:
        lines.append(f"The closed loop's stopping rule, fitted on the APDC's validation scenes: after the full method's "
                     f"moves, move again only when the APDC's probability of none is below e^{rule['log_threshold']:.3g}"
                     + (", and keep such a move only when that probability rises after it" if
                        rule.get("accept_only_if_none_rises") else "")
                     + f" (on those scenes it would move again from {_share(rule['false_move_rate'])} of the clear "
                     f"views and stop at {_share(rule['miss_rate'])} of the occluded ones).")
    lines.append(f"Views embedded: {report['views_embedded']}; reused from the cache: {report['views_reused']}.")
    if report.get("alignment"):
        lines.append("Faces aligned: " + ", ".join(f"{n} {ALIGNMENT.get(k, k)}" for k, n in report["alignment"].items())
                     + ".")
    if figures:
        lines += ["", f"The paper's figures are its ArcFace R50's on {report['protocol'].upper()}; its full method "
                  f"recovers {figures['gap_recovered'][CLAIM['method']]:.0%} of the gap between no movement and a clean "
                  "probe. Compare the gaps recovered, not the accuracies: the recognizers differ."]
    return "\n".join(lines) + "\n"


#: the kinds of the APDC's wrong calls, in words (:mod:`occgen.evaluation.direction`)
WRONG_KINDS = {"none_for_a_move": "none where a move was needed", "move_for_none": "a move where none was needed",
               "opposite_side": "the opposite side of the right axis", "other_axis": "the other axis"}


def _direction(report: dict) -> list[str]:
    """The APDC's first call on the probes: accuracy, confusion, its wrong calls by kind, and the
    same figures on its validation scenes beside them."""
    if report.get("apdc_direction_accuracy") is None:
        return []
    lines = [f"The APDC picks the right direction for {report['apdc_direction_accuracy']:.1%} of the Table II probes."]
    c, val = report.get("apdc_confusion"), report.get("apdc_validation")
    if not c:
        return lines + [""]
    lines += ["", "The APDC on the Table II probes (rows: the true shortest way out; columns: its choice):", "",
              "| true way out | " + " | ".join(c["labels"]) + " |", "|---|" + "---|" * len(c["labels"])]
    lines += [f"| {name} | " + " | ".join(str(v) for v in row) + " |" for name, row in zip(c["labels"], c["matrix"])]
    if "wrong_by_kind" in c:
        lines += ["", "Its wrong first calls by kind, on the probes and on its own validation scenes (held-out "
                  "people):", "", "| wrong call | probes | validation scenes |", "|---|---|---|"]

        def cell(block, kind):
            if not block:
                return ""
            share = block["wrong_share_by_kind"][kind]
            return f"{block['wrong_by_kind'][kind]}" + ("" if share is None else f" ({share:.0%})")
        lines += [f"| {words} | {cell(c, kind)} | {cell(val, kind)} |" for kind, words in WRONG_KINDS.items()]
        calls = sum(map(sum, c["matrix"]))
        lines.append(f"| all wrong | {c['wrong']} of {calls} | "
                     + (f"{val['wrong']} of {val['calls']} |" if val else " |"))
        other = report.get("apdc_other_ways_out")
        if other and other["calls"]:
            lines += ["", f"Of its {other['calls']} calls of a wrong direction on an occluded probe, "
                      + ", ".join(f"{share:.0%} were within {f}x" for f, share in other["within"].items())
                      + f" of the shortest way out (the median, {other['median_factor']:.2f}x): the direction "
                      "they chose clears the face too, at that much more travel."]
        if val:
            lines += ["", f"On its validation scenes the APDC is right {val['accuracy']:.1%} of the time ("
                      + ", ".join(f"{k} {v:.0%}" for k, v in val["by_way_out"].items() if v is not None)
                      + "); on the probes " + f"{report['apdc_direction_accuracy']:.1%}."]
    return lines + [""]


def _share(value) -> str:
    return "(none seen)" if value is None else f"{value:.0%}"


def paper_claim(rows: dict, pairwise: dict | None) -> str:
    """The paper's claim at one step (:data:`occgen.evaluation.paper.CLAIM`), in words: its full
    method's two moves against the APDC's three."""
    method, against = CLAIM["method"], CLAIM["against"]
    if method not in rows or against not in rows or not pairwise:
        return ""
    names = pairwise["methods"]
    p = pairwise["p"][names.index(method)][names.index(against)]
    full, three = rows[method], rows[against]
    order = "above" if full["mean"] > three["mean"] else "below" if full["mean"] < three["mean"] else "level with"
    return (f"The paper's claim, that two moves of the full method beat the APDC's three: here the full method "
            f"({100 * full['mean']:.2f}, {full['moves']:.2f} moves) is {order} {method_name(against)} "
            f"({100 * three['mean']:.2f}, {three['moves']:.2f} moves), McNemar p = {_p(p)}.")


GAP_ABOVE_100 = ("A share of the gap above 100% is no error: a moved view can score better than the original "
                 "probe, since the clean probe is one photo and the camera's view of it after a move is another.")


def threshold_words(threshold: dict | None) -> str:
    """How the report's pairs were called same or different, in one sentence."""
    kind = (threshold or {}).get("kind", "auto")
    if kind == "fixed":
        return f"Threshold: fixed at {threshold['value']:g} (squared distance of unit embeddings) in every fold."
    if kind == "train":
        return (f"Threshold: {threshold['value']:g}, chosen once on {threshold.get('on', 'the training scenes')} "
                f"({threshold.get('matched_pairs', 0)} matched and {threshold.get('mismatched_pairs', 0)} "
                "mismatched pairs), the same in every fold.")
    return "Threshold: each fold's, the most accurate on the other nine folds (`fold_thresholds` in report.json)."


def _models_words(models: dict | None) -> str:
    parts = [f"{kind} trained with seed {m.get('seed')} in {m.get('precision')} on {m.get('features_precision')} "
             "features" if kind == "apdc" else f"{kind} seed {m.get('seed')}, {m.get('precision')}"
             for kind, m in (models or {}).items()]
    return ("; " + "; ".join(parts)) if parts else ""


def _group_table(title: str, names: list[str], block: dict, methods: list[str], apdc: list | None) -> list[str]:
    lines = ["", title, "", "| method | " + " | ".join(names) + " |", "|---|" + "---|" * len(names),
             "| pairs | " + " | ".join(str(c) for c in block["pairs"]) + " |"]
    cells = lambda values: " | ".join("" if v is None else f"{100 * v:.1f}" for v in values)  # noqa: E731
    lines += [f"| {method_name(m)} | {cells(block['accuracy'][m])} |" for m in methods]
    if apdc is not None:
        lines.append(f"| the APDC's direction right | {cells(apdc)} |")
    return lines


def _by_group(report: dict) -> list[str]:
    """Table II by occlusion level and by the true way out, per step (percent correct, counts)."""
    by_level, by_way = report.get("table2_by_level"), report.get("table2_by_way_out")
    if not by_level:
        return []
    lines = ["", "## Table II by occlusion level and by way out", "",
             "Per-pair accuracy (percent of the pairs called right at their fold's threshold) in each bin of the "
             "level a probe was drawn at, and in each true shortest way out; small cells are noisy, so each "
             "column gives its pair count."]
    for step, block in by_level["steps"].items():
        methods = list(block["accuracy"])
        lines += _group_table(f"### step {step}, by occlusion level", by_level["bins"], block, methods,
                              by_level.get("apdc_direction_accuracy"))
        way = by_way["steps"][step]
        lines += _group_table(f"### step {step}, by way out", by_way["directions"], way, methods,
                              by_way.get("apdc_direction_accuracy"))
    return lines


def _operating_points(report: dict) -> list[str]:
    """ROC AUC, EER and TAR at FAR for each Table I level and each Table II method."""
    rows = [(f"Table I, {float(k):.0%}", v["roc"]) for k, v in report["table1"].items() if v.get("roc")]
    for step, table in report["table2"].items():
        rows += [(f"step {step}, {method_name(name)}", r["roc"]) for name, r in table.items()
                 if r.get("roc") and not (name == "clean" and step != next(iter(report["table2"])))]
    if not rows:
        return []
    fars = [pt["far"] for pt in rows[0][1]["tar_at_far"]]
    roc = rows[0][1]
    lines = ["", "## ROC and operating points", "",
             f"Over the {roc['pairs']} pairs with both faces found ({roc['genuine']} matched, {roc['impostors']} "
             "mismatched). TAR at FAR f: the highest share of matched pairs accepted at a threshold that accepts "
             "at most floor(f x mismatched) mismatched pairs; "
             + ", ".join(f"at {pt['far']:g} that is {pt['false_accepts_allowed']}" for pt in roc["tar_at_far"])
             + (" (so a figure at a FAR that allows none rests on no accepted impostor at all)"
                if any(pt["false_accepts_allowed"] == 0 for pt in roc["tar_at_far"]) else "") + ".", "",
             "| | AUC | EER | " + " | ".join(f"TAR@FAR={f:g}" for f in fars) + " |",
             "|---|---|---|" + "---|" * len(fars)]
    for name, r in rows:
        if r.get("auc") is None:
            continue
        lines.append(f"| {name} | {r['auc']:.4f} | {100 * r['eer']:.2f}% | "
                     + " | ".join(f"{100 * pt['tar']:.1f}%" for pt in r["tar_at_far"]) + " |")
    return lines


#: the columns of report/pairs.parquet: (name or pattern, type, meaning); LEVEL is a Table I level in
#: percent (30), STEP a Table II step (4, or 2p5 for 2.5), METHOD a Table II method's name
PAIR_COLUMNS = [
    ("pair", "int64", "the pair's place in the protocol's list (0-based; with --max-pairs, in the whole list)"),
    ("fold", "int64", "the fold of the 10-fold protocol the pair is scored in (0-9)"),
    ("first", "string", "the first image's key (LFW: Name/Name_0001.jpg; CPLFW: the file name; bin: its index)"),
    ("second", "string", "the second image's key: the probe"),
    ("same", "bool", "whether the two images show the same person"),
    ("failure", "string", "why the pair failed, e.g. 'second face not found' (empty when both faces were found); "
                          "a failed pair is an error for every method, and its distances are null"),
    ("t1_LEVEL_distance", "double", "Table I at LEVEL: the squared distance of the two unit embeddings"),
    ("t1_LEVEL_threshold", "double", "the threshold the pair's fold used (a pair is called the same person when "
                                     "its distance is below it)"),
    ("t1_LEVEL_correct", "bool", "whether the pair was called right"),
    ("t1_LEVEL_occlusion", "double", "the probe's occlusion as placed (a fraction, of what --occlusion-of says)"),
    ("t2_level", "double", "Table II: the occlusion level the probe was drawn at, within --spread"),
    ("t2_occlusion", "double", "the probe's occlusion as placed"),
    ("t2_placed", "bool", "whether an object reached the level (false: the probe is unoccluded, and counted)"),
    ("t2_way_out", "string", "the probe's shortest way out over the APDC's move set: none, left, right, up or "
                             "down, and with diagonal moves up-left, up-right, down-left or down-right"),
    ("t2_needed", "double", "the exact camera move along it, in camera units"),
    ("t2_apdc_choice", "string", "the APDC's choice at the starting view (with --apdc)"),
    ("t2_clean_distance, _threshold, _correct", "double, double, bool", "the clean probe, as Table I's columns"),
    ("t2_sSTEP_METHOD_distance, _threshold, _correct", "double, double, bool",
     "Table II at STEP after METHOD's moves ("
     + ", ".join(m.name.replace("{k}", "K") for m in methods.ordered() if m.outcomes is not None)
     + "), as Table I's columns"),
    ("t2_sSTEP_METHOD_moves", "int64", "the camera moves METHOD made (a move undone counts)"),
    ("t2_sSTEP_METHOD_travel", "double", "the camera travel, in camera units"),
]


def pairs_table(columns: dict):
    """The per-pair results as an Arrow table (see docs/formats.md, report/pairs.parquet)."""
    import pyarrow as pa

    return pa.table({k: pa.array(list(v) if isinstance(v, list) else np.asarray(v)) for k, v in columns.items()})


def _first_nan(value, where: str = "report") -> str | None:
    """Where in ``value`` the first number that is not finite lies (``report.a.b[2]``), or None."""
    if isinstance(value, float) and not np.isfinite(value):
        return where
    if isinstance(value, dict):
        items = ((f"{where}.{k}", v) for k, v in value.items())
    elif isinstance(value, (list, tuple)):
        items = ((f"{where}[{i}]", v) for i, v in enumerate(value))
    else:
        return None
    for at, v in items:
        found = _first_nan(v, at)
        if found:
            return found
    return None


def report_json(report: dict) -> bytes:
    """``report`` as JSON, strictly: a figure that is not a finite number (a broken model, a bug) is
    refused, naming it, rather than written as a bare ``NaN`` that no JSON reader takes."""
    found = _first_nan(report)
    if found:
        raise OccgenError(f"the evaluation computed {found} as a number that is not finite; nothing was written "
                          "(check the models it ran)")
    return (json.dumps(report, indent=2, allow_nan=False) + "\n").encode()


def write_all(report: dict, out: Path, *, pairs, faces, probes, final: dict, columns: dict, curves: dict) -> dict:
    import pyarrow.parquet as pq

    paths = {"json": out / "report.json", "markdown": out / "report.md", "pairs": out / "pairs.parquet",
             "plot": out / "accuracy.png", "roc": out / "roc.png", "preview": out / "preview.png"}
    has_plot = plot(report, paths["plot"]) and roc_plot(report, curves, paths["roc"])
    report["files"] = {k: str(v) for k, v in paths.items() if k not in ("plot", "roc") or has_plot}
    # each file whole or not at all, and never through a symlink planted in the report folder
    data = report_json(report)  # checked before any file is written
    table = io.BytesIO()
    pq.write_table(pairs_table(columns), table, compression="zstd")
    storage.write_whole(paths["pairs"], table.getvalue())
    storage.write_whole(paths["markdown"], (markdown(report) + ("" if has_plot else "\n(accuracy.png and roc.png not "
                                          "drawn: pip install 'occgen[eval]' for matplotlib)\n")).encode())
    storage.write_whole(paths["preview"], imageio.encode_png(preview(pairs, faces, probes, final, columns), level=6))
    storage.write_whole(paths["json"], data)
    return report


