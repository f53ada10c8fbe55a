"""The registries: an export format, a recognizer and a face source are each one module (here,
one object) plus its registration, and the CLI's choices and messages read them."""

import json
import sys
import types

import numpy as np
import pytest

from occgen import formats, storage
from occgen.core.errors import InputError
from occgen.core.registry import Registry


def test_a_registry_loads_on_first_use_and_names_its_choices(monkeypatch):
    reg = Registry("widget", "occgen.test_widgets", {"json": "json:dumps", "os": "os"})
    assert reg.names() == ["json", "os"]
    assert reg.get("json") is json.dumps and reg.get("os").__name__ == "os"
    reg.register("mine", len)
    assert reg.names() == ["json", "mine", "os"] and reg.get("mine") is len
    with pytest.raises(InputError, match=r"no widget named 'nope' \(there are: json, mine, os\)"):
        reg.get("nope")


def test_a_registered_export_format_is_written_through_the_export_shell(small_pairs, tmp_path, monkeypatch):
    from occgen.formats.exports import FORMATS
    from occgen.stages import export

    def write(parts, target, options):
        rows = [r["sample_id"] for part in parts for r in part.select(["sample_id"]).to_pylist()]
        target.put("ids.json", json.dumps(rows).encode(), point=None)
        return {"samples": len(rows), "files": ["ids.json"], "bytes": len(json.dumps(rows))}

    plugin = types.SimpleNamespace(SUMMARY="sample ids as JSON", owns=lambda name: name == "ids.json", write=write)
    monkeypatch.setitem(FORMATS._entries, "ids", plugin)
    record = export.export(str(small_pairs), str(tmp_path / "out"), format="ids")
    want = formats.read_table(small_pairs, columns=["sample_id"]).column("sample_id").to_pylist()
    assert json.loads((tmp_path / "out" / "ids.json").read_text()) == want
    assert json.loads((tmp_path / "out" / "_export.json").read_text()) == record and record["format"] == "ids"
    with pytest.raises(storage.OutputConflict, match="--overwrite"):  # the shell refuses it, as for every stage
        export.export(str(small_pairs), str(tmp_path / "out"), format="ids")
    export.export(str(small_pairs), str(tmp_path / "out"), format="ids", overwrite=True)
    with pytest.raises(InputError, match="no export format named 'nope'"):
        export.export(str(small_pairs), str(tmp_path / "other"), format="nope")


def test_a_registered_recognizer_loads_by_its_spec(monkeypatch):
    from occgen.models import recognizers

    class Constant(recognizers.Recognizer):
        id, embedding_size, spec_argument = "constant", 4, "VALUE"

        def __init__(self, value, placement=None, **options):
            self.value = float(value)

        def __call__(self, faces, maps=()):
            return np.full((len(faces), 4), self.value, np.float32), {}

    monkeypatch.setitem(recognizers.RECOGNIZERS._entries, "constant", Constant)
    rec = recognizers.load("constant:0.5")
    assert isinstance(rec, Constant) and rec(np.zeros((2, 112, 112, 3), np.uint8))[0].tolist() == [[0.5] * 4] * 2
    with pytest.raises(recognizers.RecognizerError, match="'constant:VALUE'"):
        recognizers.load("constant")  # a spec that needs its argument, and the message lists every spec


def test_a_registered_face_source_is_opened_by_its_name(monkeypatch):
    from occgen.inputs import faces

    opened = []
    module = types.ModuleType("mirror_faces")

    def open_source(path):
        opened.append(path)
        return faces.FACE_SOURCES.get("folder").open_source(path)

    module.open_source = open_source
    monkeypatch.setitem(sys.modules, "mirror_faces", module)
    monkeypatch.setitem(faces.FACE_SOURCES._entries, "mirror", "mirror_faces")
    from conftest import SAMPLE

    source = faces.open_faces(str(SAMPLE / "faces"), "mirror")
    assert opened == [str(SAMPLE / "faces")] and len(source) == 100
    with pytest.raises(InputError, match="unknown face format 'nope'"):
        faces.open_faces(str(SAMPLE / "faces"), "nope")
    assert "folder" in faces.FACE_SOURCES.names()
