"""eval at thousands of pairs: LFW's 4,800 development pairs (folds 3-10, scripts/dev_pairs.py),
the quick demo's models, Tables I and II at their defaults (5 levels, steps 4, 8 and 12, the
comparison MR), run as ``occgen eval`` in a process of its own; its wall time, where the time went
(``seconds_by_part`` of the report) and the peak PSS of its process tree.

    python bench/bench_eval.py [--before REV] [--pairs N] [--models DIR] [--write]

The ways, one after another in one run:

``before``        the code of git revision REV (``--before``; none by default), from a worktree
``one worker``    this code, one process aligning, the face cache off
``two, cold``     two processes aligning into an empty cache folder
``two, warm``     the same again: the faces read back from the cache

The figures of every way come from the same pairs and models, so their ratios hold on this
machine; the CPU is named beside them.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_memory import memory, tree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from occgen.models.device import cpu_description  # noqa: E402
from scripts.dev_pairs import build  # noqa: E402
from scripts.docblock import replace_block  # noqa: E402


def run(python: str, cwd: Path, args: list[str]) -> dict:
    """``occgen eval`` with ``args`` in a fresh process: wall seconds, peak PSS and RSS of its tree."""
    started = time.perf_counter()
    proc = subprocess.Popen([python, "-m", "occgen.cli.main", "eval", *args], cwd=cwd, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    peak_rss = peak_pss = 0
    while proc.poll() is None:
        rss, pss = memory(tree(proc.pid))
        peak_rss, peak_pss = max(peak_rss, rss), max(peak_pss, pss)
        time.sleep(0.5)
    if proc.returncode:
        raise SystemExit(f"eval failed:\n{proc.stderr.read()[-3000:]}")
    return {"seconds": round(time.perf_counter() - started, 1), "peak_pss_mb": round(peak_pss / 2 ** 20),
            "peak_rss_mb": round(peak_rss / 2 ** 20)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--before", default=None, help="a git revision to time beside this code")
    ap.add_argument("--pairs", type=int, default=None, help="a balanced subset of the 4,800 pairs (--max-pairs)")
    ap.add_argument("--write", action="store_true", help="write the table into docs/PERFORMANCE.md (all 4,800 pairs)")
    ap.add_argument("--models", default=None, help="a demo folder with apdc.pt, mr.pt, mr_label.pt, objects_val "
                                                   "(default: a quick demo made here)")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-eval-"))
    try:
        dev = build(ROOT / "bench-out" / "lfw-dev-4800")
        models = Path(args.models) if args.models else work / "demo"
        if not args.models:
            subprocess.run([sys.executable, "-m", "occgen.cli.main", "demo", "--quick", "--compare-mr", "--out",
                            str(models)],
                           cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
        common = ["--protocol", "lfw", "--pairs", str(dev / "pairs.txt"), "--images", str(dev / "lfw-deepfunneled"),
                  "--objects", str(models / "objects_val"), "--apdc", str(models / "apdc.pt"), "--mr",
                  str(models / "mr.pt"), "--compare-mr", str(models / "mr_label.pt"), "--precision", "fp32",
                  "--overwrite", *(["--max-pairs", str(args.pairs)] if args.pairs else [])]
        ways = {}
        if args.before:
            tree_dir = work / "before"
            subprocess.run(["git", "worktree", "add", "--detach", str(tree_dir), args.before], cwd=ROOT, check=True,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            ways["before"] = (tree_dir, ["--cache-dir", str(work / "cache-before")])
        ways["one worker"] = (ROOT, ["--workers", "1", "--no-face-cache", "--cache-dir", str(work / "cache-1")])
        ways["two, cold"] = (ROOT, ["--workers", "2", "--cache-dir", str(work / "cache-2")])
        ways["two, warm"] = (ROOT, ["--workers", "2", "--cache-dir", str(work / "cache-2")])
        results = {}
        for name, (cwd, extra) in ways.items():
            out = work / name.replace(" ", "").replace(",", "-")
            results[name] = run(sys.executable, cwd, [*common, "--out", str(out), *extra])
            report = json.loads((out / "report.json").read_text())
            results[name]["parts"] = report.get("seconds_by_part")
            results[name]["views_embedded"] = report["views_embedded"]
            print(name, json.dumps(results[name]), flush=True)
        lines = table(results, args.pairs or 4800)
        print("\n" + "\n".join(lines))
        if args.write and not args.pairs:
            replace_block(ROOT / "docs" / "PERFORMANCE.md", "bench:eval", "\n".join(lines) + "\n")
    finally:
        if args.before:
            subprocess.run(["git", "worktree", "remove", "--force", str(work / "before")], cwd=ROOT,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        shutil.rmtree(work, ignore_errors=True)


def table(results: dict, pairs: int) -> list[str]:
    """The ways' figures as the docs show them, and the ratios between them."""
    out = [f"*Generated by `python bench/bench_eval.py` on {time.strftime('%Y-%m-%d')}: {pairs} pairs, dlib fp32, "
           f"5 levels, steps 4/8/12, {cpu_description()}, 2 cores.*", ""]
    parts = sorted({p for r in results.values() for p in (r["parts"] or {})},
                   key=lambda p: list(results["one worker"]["parts"]).index(p)
                   if p in results["one worker"]["parts"] else 99)
    out.append("| way | wall s | peak PSS MB | views embedded | " + " | ".join(parts) + " |")
    out.append("|---|---|---|---|" + "---|" * len(parts))
    for name, r in results.items():
        cells = " | ".join("" if not r["parts"] or p not in r["parts"] else f"{r['parts'][p]:.1f}" for p in parts)
        out.append(f"| {name} | {r['seconds']:.0f} | {r['peak_pss_mb']:,} | {r['views_embedded']:,} | {cells} |")
    one, cold = results["one worker"]["parts"], results["two, cold"]["parts"]
    out += ["", f"The alignment in two workers against one: {one['align'] / cold['align']:.2f}x."]
    if "before" in results:
        out[-1] += (f" The whole eval with two workers and the faces cached against the code before: "
                    f"{results['before']['seconds'] / results['two, warm']['seconds']:.2f}x; the first time: "
                    f"{results['before']['seconds'] / results['two, cold']['seconds']:.2f}x.")
    return out


if __name__ == "__main__":
    main()
