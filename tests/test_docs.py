import importlib.util
from pathlib import Path

from conftest import ROOT, run_cli


def test_formats_doc_is_generated_from_schemas():
    spec = importlib.util.spec_from_file_location("gen", ROOT / "scripts" / "gen_formats_doc.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    assert (ROOT / "docs" / "formats.md").read_text() == gen.render(), \
        "docs/formats.md is stale: run python scripts/gen_formats_doc.py"


def test_help_explains_every_command():
    top = run_cli("--help").stdout
    for cmd in ["extract", "inspect", "demo"]:
        assert cmd in top
        text = run_cli(cmd, "--help").stdout
        assert "Usage:" in text and len(text.splitlines()) > 5


def test_demo_runs_on_shipped_sample(tmp_path):
    proc = run_cli("demo", "--out", tmp_path / "demo")
    assert "demo finished" in proc.stdout
    assert (tmp_path / "demo" / "objects_train" / "manifest.json").is_file()
    again = run_cli("demo", "--out", tmp_path / "demo")  # resumes, same result
    assert "demo finished" in again.stdout
