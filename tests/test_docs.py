import importlib.util
import json

import pytest

from conftest import ROOT, run_cli

from occgen import store
from occgen.demo import EVAL_IDENTITIES


@pytest.mark.parametrize("doc,script", [("formats.md", "gen_formats_doc.py"), ("cli.md", "gen_cli_doc.py")])
def test_generated_docs_are_current(doc, script):
    """docs/formats.md comes from schemas/, docs/cli.md from the commands: neither may drift."""
    spec = importlib.util.spec_from_file_location(script[:-3], ROOT / "scripts" / script)
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    assert (ROOT / "docs" / doc).read_text() == gen.render(), f"docs/{doc} is stale: run python scripts/{script}"


def test_help_explains_every_command():
    top = run_cli("--help").stdout
    for cmd in ["extract", "compose", "render", "embed", "train apdc", "train mr", "eval", "preview", "inspect", "demo"]:
        assert cmd.split()[0] in top
        text = run_cli(*cmd.split(), "--help").stdout
        assert "Usage:" in text and len(text.splitlines()) > 5


def test_demo_runs_on_shipped_sample(tmp_path):
    proc = run_cli("demo", "--out", tmp_path / "demo")
    assert "demo finished" in proc.stdout
    for stage in ["objects_train", "objects_val", "scenes", "pairs", "features", "pairs_apdc"]:
        assert (tmp_path / "demo" / stage / "_manifest.json").is_file()
    assert "apdc on level3: val accuracy" in proc.stdout and "mr on pairs_apdc: val MAE" in proc.stdout
    assert "mr_label on pairs: val MAE" in proc.stdout and "the APDC pointed the wrong way for" in proc.stdout
    for model in ["apdc.pt", "apdc.metrics.json", "mr.pt", "mr.metrics.json", "mr_label.pt", "mr_label.metrics.json"]:
        assert (tmp_path / "demo" / model).is_file()
    assert "Table I" in proc.stdout and "Table II" in proc.stdout
    report = json.loads((tmp_path / "demo" / "eval" / "report.json").read_text())
    assert report["pairs"] > 100 and report["table2"]["8"]["clean"]["mean"] >= 0.9
    assert set(report["table2"]) == {"4", "8", "12"} and "### step 12 camera units" in proc.stdout
    assert "apdc_mr_compare" in report["table2"]["8"]  # both MRs on the same probes
    assert (tmp_path / "demo" / "pairs_preview.png").is_file() and "preview:" in proc.stdout
    scenes = store.read_table(tmp_path / "demo" / "scenes", columns=["identity"]).column("identity").to_pylist()
    assert not set(scenes) & set(EVAL_IDENTITIES)
    again = run_cli("demo", "--out", tmp_path / "demo")  # resumes, same result
    assert "demo finished" in again.stdout
    assert "apdc: kept" in again.stdout and "mr: kept" in again.stdout
