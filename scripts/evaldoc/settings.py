"""Where the documented runs live and what they are: the data, the stored figures, the docs,
the runs (a demo made with a recognizer and a measure, then eval on LFW's fold 10) and the commands
that make them."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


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


#: points of scripts/evaldoc/scaling.py's lfw-train curve, by recognizer: dlib's best point, and the
#: 5,000-scene point with both (SFace's APDC, on a map 12 times dlib's, trained 15 times slower at
#: 5,000 scenes on two cores).  Their outputs live in that script's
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
            PRECISION, "--compare-mr", "--out", str(out), *extra]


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
