"""Every Python snippet of the README and docs/ runs, against real output folders."""

import os
import re

import pytest

from conftest import ROOT

DOCS = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))


def _snippets(path):
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


FILES = [p for p in DOCS if _snippets(p)]


@pytest.mark.parametrize("doc", FILES, ids=[p.name for p in FILES])
def test_snippets_run(doc, sample_objects, small_pairs, small_features, tmp_path, monkeypatch):
    """The snippets of one file run in order, in a folder where objects/ (objects_train/ as the
    demo names it), scenes/, pairs/ and features/ are real occgen outputs."""
    for name, target in {"objects": sample_objects, "objects_train": sample_objects,  # the demo's name
                         "scenes": small_pairs.parent / "scenes", "pairs": small_pairs,
                         "features": small_features}.items():
        os.symlink(target, tmp_path / name)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "hf-cache"))
    namespace: dict = {}
    for k, code in enumerate(_snippets(doc)):
        try:
            exec(compile(code, f"{doc.name} snippet {k + 1}", "exec"), namespace)
        except Exception as e:  # noqa: BLE001 - a broken plug-in is listed, and refused when chosen
            pytest.fail(f"{doc.name} snippet {k + 1} failed: {type(e).__name__}: {e}")


def test_every_doc_with_code_is_covered():
    assert {p.name for p in FILES} >= {"README.md", "api.md", "datasets.md", "camera.md"}
