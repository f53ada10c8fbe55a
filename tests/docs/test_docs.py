import importlib.util
import json
import re

import pytest

from occgen import formats
from occgen.demo import EVAL_IDENTITIES
from scripts.evaldoc import blocks, drift, scaling, settings

from conftest import ROOT, run_cli


def _script(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("doc,script", [("formats.md", "gen_formats_doc.py"), ("cli.md", "gen_cli_doc.py")])
def test_generated_docs_are_current(doc, script):
    """docs/formats.md comes from schemas/, docs/cli.md from the commands: neither may drift."""
    gen = _script(script[:-3])
    assert (ROOT / "docs" / doc).read_text() == gen.render(), f"docs/{doc} is stale: run python scripts/{script}"


def test_help_explains_every_command():
    top = run_cli("--help").stdout
    for cmd in ["extract", "compose", "render", "embed", "train apdc", "train mr", "eval", "preview", "inspect", "demo"]:
        assert cmd.split()[0] in top
        text = run_cli(*cmd.split(), "--help").stdout
        assert "Usage:" in text and len(text.splitlines()) > 5


def test_the_docs_evaluation_tables_are_the_stored_figures():
    """Every evaluation table of the docs is written from docs/eval-results.json by
    scripts.evaldoc: none is typed, and none has drifted from the stored figures."""
    results = json.loads(settings.RESULTS.read_text())
    assert blocks.check_docs(results) == []
    found = {m.group(1) for doc in settings.DOCS for m in blocks.MARKER.finditer(doc.read_text())}
    assert found == set(blocks.BLOCKS)  # every block is shown somewhere
    for _name, entry in results["runs"].items():
        assert entry["made"]["precision"] == "fp32" and entry["made"]["seed"] == 0 and entry["made"]["commit"]
        # dlib runs in the precision asked for; SFace in its own (int8) weights, whatever is asked
        want = "fp32" if entry["made"]["recognizer"] == "dlib" else "model"
        assert entry["report"]["precision"] == want and entry["report"]["seed"] == 0


def test_demo_runs_on_shipped_sample(tmp_path):
    # the documented run's demo (seed 0, float32): afterwards 40 of its fold-10 pairs are run again
    demo = tmp_path / settings.DEFAULT_RUN
    proc = run_cli(*settings.demo_command(settings.DEFAULT_RUN, demo))
    assert "demo finished" in proc.stdout
    for stage in ["objects_train", "objects_val", "scenes", "pairs", "features", "pairs_apdc"]:
        assert (demo / stage / "_manifest.json").is_file()
    assert "apdc on the recognizer's feature map level3: val accuracy" in proc.stdout and "mr on pairs_apdc: val MAE" in proc.stdout
    assert "mr_label on pairs: val MAE" in proc.stdout and "the APDC pointed the wrong way for" in proc.stdout
    for model in ["apdc.pt", "apdc.metrics.json", "mr.pt", "mr.metrics.json", "mr_label.pt", "mr_label.metrics.json"]:
        assert (demo / model).is_file()
    assert "Table I" in proc.stdout and "Table II" in proc.stdout
    report = json.loads((demo / "eval" / "report.json").read_text())
    assert report["pairs"] > 100 and report["table2"]["8"]["clean"]["mean"] >= 0.9
    assert set(report["table2"]) == {"4", "8", "12"} and "### step 12 camera units" in proc.stdout
    assert "apdc_mr_compare" in report["table2"]["8"]  # both MRs on the same probes
    assert (demo / "pairs_preview.png").is_file() and "preview:" in proc.stdout
    scenes = formats.read_table(demo / "scenes", columns=["identity"]).column("identity").to_pylist()
    assert not set(scenes) & set(EVAL_IDENTITIES)
    # the seed and the precision are recorded in every checkpoint and in the report
    from occgen.train import load_checkpoint

    for model, kind in (("apdc.pt", "apdc"), ("mr.pt", "mr"), ("mr_label.pt", "mr")):
        ck = load_checkpoint(str(demo / model), kind)
        assert ck["config"]["seed"] == 0 and ck["metrics"]["precision"] == "fp32"
    assert report["seed"] == 0 and report["precision"] == "fp32" and report["models"]["apdc"]["precision"] == "fp32"
    again = run_cli(*settings.demo_command(settings.DEFAULT_RUN, demo))  # resumes, same result
    assert "demo finished" in again.stdout
    # 40 of the documented fold-10 pairs, run again with this demo's models, give the stored figures
    if settings.DATA.is_dir():
        differ, note = drift.cheap(tmp_path, json.loads(settings.RESULTS.read_text()), settings.DATA / "pairs.txt",
                                 settings.DATA / "lfw-deepfunneled", make_demo=False)
        assert differ == [], f"re-run pairs differ from docs/eval-results.json in {differ}: run python -m scripts.evaldoc"
        if note:  # trained on another kind of CPU or threads: their methods' columns were not compared
            import warnings

            warnings.warn(note, stacklevel=2)
    assert "apdc: kept" in again.stdout and "mr: kept" in again.stdout
    # nothing it is made from changed: the report is kept too, not made again
    assert "eval: kept" in again.stdout and json.loads((demo / "eval" / "report.json").read_text()) == report
    import hashlib

    made_from = json.loads((demo / "eval_made_from.json").read_text())  # what "the same" is checked against
    assert {k: made_from[k] for k in ("apdc.pt", "mr.pt", "mr_label.pt")} == {
        k: hashlib.sha256((demo / k).read_bytes()).hexdigest() for k in ("apdc.pt", "mr.pt", "mr_label.pt")}
    assert made_from["config"] == report["config"]


def test_the_scaling_tables_are_the_stored_figures():
    """docs/eval.md's scaling table, its reading and the quantile curve are written from
    docs/scaling-results.json by scripts.evaldoc.scaling: none is typed or stale."""
    results = json.loads(scaling.RESULTS.read_text())
    text = scaling.DOC.read_text()
    assert scaling.rendered(text, results) == text, "docs/eval.md is stale: run python -m scripts.evaldoc.scaling --write"
    assert {p["faces"] for p in results["points"]} == {"sample", "lfw-train"}
    assert all(p["cpu"] and p["total_minutes"] > 0 for p in results["points"])


def test_the_readmes_demo_time_is_the_measured_one():
    """The README's demo time is rendered from docs/demo-timing.json, which scripts/time_demo.py
    measures: a generated figure, not a typed one."""
    gen = _script("time_demo")
    timing = json.loads(gen.TIMING.read_text())
    (found,) = [m.group(2) for m in gen.MARKER.finditer(gen.README.read_text())]
    assert found == gen.sentence(timing), "README.md's demo time is stale: run python scripts/time_demo.py --render"
    assert timing["command"] == "occgen demo --out demo-out" and timing["seconds"] > 0
    assert set(timing["steps"]) >= {"compose", "render", "embed", "train apdc", "train mr", "eval"}


@pytest.mark.parametrize("script,blocks_of", [
    ("dev_eval", {"dev:table": "table", "dev:curve": "curve_table", "dev:recognizers": "recognizers_table",
                  "dev:quantiles": "quantiles_table", "dev:trials": "trials_table"}),
    ("direction_study", {"direction:study": "table"}),
    ("object_variety", {"direction:objects": "table"}),
    ("pixel_apdc_study", {"direction:pixels": "table"}),
    ("map_levels_study", {"direction:levels": "table"}),
])
def test_the_direction_and_development_tables_are_the_stored_figures(script, blocks_of):
    """The direction studies' tables and the 4,800 pairs' tables of docs/eval.md are written from
    the figures their scripts stored: none is typed, and none has drifted."""
    from scripts.docblock import block

    gen = _script(script)
    results = json.loads(gen.RESULTS.read_text())
    for name, render in blocks_of.items():
        assert block(ROOT / "docs" / "eval.md", name) == getattr(gen, render)(results), \
            f"docs/eval.md's {name} is stale: run python scripts/{script}.py --write"


def test_the_architecture_doc_names_every_module_in_its_room():
    """docs/architecture.md draws the tree of rooms: a module added, moved or removed shows there."""
    text = (ROOT / "docs" / "architecture.md").read_text()
    tree = text.split("## The rooms", 1)[1].split("```", 2)[1]
    words: dict[str, set[str]] = {}
    room = ""
    for line in tree.splitlines()[1:]:
        head = line[2:].split(" ", 1)[0]
        if line.startswith("  ") and not line.startswith("   ") and head.endswith("/"):
            room = head.rstrip("/")
        elif line.startswith("  ") and not line.startswith("   "):
            room = ""  # the package root's line
        words.setdefault(room, set()).update(w.strip(",()") for w in line.split())
    for path in sorted((ROOT / "occgen").rglob("*.py")):
        parts = path.relative_to(ROOT / "occgen").parts
        if path.name == "__init__.py" and len(parts) > 1 or parts[0] == "sample":
            continue
        room = parts[0] if len(parts) > 1 else ""
        name = path.name if room == "" else ("/".join(parts[1:-1]) + "/" if len(parts) > 2 else "") + path.stem
        named = words.get(room, set())
        assert path.stem in named or path.name in named or name in named, f"{path} is not in docs/architecture.md"
    linked = re.findall(r"\]\(\.\./([^)#]+)", text)
    assert linked and all((ROOT / link).exists() for link in linked), [p for p in linked if not (ROOT / p).exists()]
