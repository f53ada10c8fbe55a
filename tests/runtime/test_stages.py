"""Each command declared once: the registry of stages, the output shell driven by the declaration
(its sidecar files, its input words), the open decided before anything is touched, the engines and
Table II's methods as registries, and the fork server's preload."""

import dataclasses
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from occgen import api, formats, storage
from occgen.core.errors import InputError
from occgen.formats import schema
from occgen.runtime import engine, output
from occgen.runtime.stage import STAGES, ShardWork, Stage, run_stage, stage_for, stage_of_table

from conftest import ROOT


def test_every_command_that_makes_an_output_is_a_stage_with_its_config():
    stages = {name: STAGES.get(name) for name in STAGES.names()}
    assert set(stages) == {"extract", "compose", "render", "embed", "train apdc", "train mr", "eval", "export",
                           "preview", "hub", "export-models", "simulate"}
    configs = [s.config for s in stages.values()]
    assert len(set(configs)) == len(configs)  # occgen.run knows a stage by its config alone
    for name, stage in stages.items():
        assert stage.name == name and stage_for(stage.config.__new__(stage.config)) is stage
        if stage.output == "shards":
            assert schema.load(stage.table).columns and stage_of_table(stage.table) is stage
        else:
            assert stage.record and stage.owns(stage.record)
    with pytest.raises(InputError, match="takes a stage's config"):
        api.run(object(), "out")


def test_the_output_shell_names_no_stages_files():
    """output.py reads each stage's files from its declaration: no record, sidecar or input word of
    a stage is spelled there."""
    source = (ROOT / "occgen" / "runtime" / "output.py").read_text()
    for name in STAGES.names():
        stage = STAGES.get(name)
        spelled = [stage.record] + [p.replace("\\", "") for p in stage.sidecars] + list(stage.inputs)
        for word in filter(None, spelled):
            assert word not in source, (name, word)


def _stage(**changes) -> Stage:
    return dataclasses.replace(stage_of_table("objects"), **changes)


def _written(folder: Path, stage: Stage, config: dict, n: int = 1) -> None:
    out = output.open_output(folder, stage, config, n)
    for i in range(n):
        out.record(formats.write_shard(folder, i, "objects", []), {})
    out.close()


def test_a_sidecar_file_is_the_stages_own_because_its_declaration_says_so(tmp_path):
    folder = tmp_path / "objects"
    plain, with_notes = _stage(sidecars=()), _stage(sidecars=(r"_notes-\d+\.txt",))
    _written(folder, plain, {"n": 1})
    (folder / "_notes-1.txt").write_text("a stage's own side file")
    with pytest.raises(storage.OutputConflict, match="_notes-1.txt"):  # not declared: foreign, never removed
        output.open_output(folder, plain, {"n": 2}, 1, overwrite=True)
    assert (folder / "_notes-1.txt").exists()
    output.open_output(folder, with_notes, {"n": 2}, 1, overwrite=True).close()  # declared: the stage's own
    assert not (folder / "_notes-1.txt").exists()


def test_a_resume_on_other_inputs_speaks_the_stages_input_words(tmp_path):
    folder = tmp_path / "objects"
    stage = _stage(inputs={"photos_sha": "the holiday photos"})
    _written(folder, stage, {"photos_sha": "a", "k": 1})
    with pytest.raises(storage.OutputConflict, match="other inputs \\(the holiday photos changed since\\)"):
        output.open_output(folder, stage, {"photos_sha": "b", "k": 1}, 1)


def test_opening_an_output_is_decided_before_anything_is_touched(tmp_path):
    """decide() reads nothing and changes nothing: given a listing and a manifest it plans, or
    refuses; carry_out() does what it planned."""
    stage = stage_of_table("objects")
    folder = tmp_path / "objects"
    _written(folder, stage, {"n": 1}, 2)
    entries = storage.folder(folder).list()
    manifest = json.loads((folder / formats.MANIFEST).read_text())
    before = sorted((p.name, p.stat().st_mtime_ns) for p in folder.iterdir())
    request = output.Request(str(folder), stage, {"n": 1}, 2)
    plan = output.decide(request, entries + [storage.Entry(".part-00001.parquet.tmp-77", "file", 3, "1")], manifest)
    assert plan.remove == [".part-00001.parquet.tmp-77"] and [e["index"] for e in plan.resume] == [0, 1]
    assert output.decide(dataclasses.replace(request, overwrite=True), entries, manifest).remove
    with pytest.raises(storage.OutputConflict, match="different run"):
        output.decide(dataclasses.replace(request, config={"n": 2}), entries, manifest)
    assert sorted((p.name, p.stat().st_mtime_ns) for p in folder.iterdir()) == before


def test_a_registered_engine_runs_a_stage(tmp_path, monkeypatch):
    ran = []

    def inline(task, indices, workers=1, **options):
        for i in indices:
            ran.append(i)
            yield task(i)

    monkeypatch.setitem(engine.ENGINES._entries, "inline", inline)
    assert "inline" in engine.ENGINES.names() and {"local", "ray"} <= set(engine.ENGINES.names())
    folder = tmp_path / "objects"

    def task(i):
        return formats.write_shard(folder, i, "objects", []), {}

    manifest = run_stage(stage_of_table("objects"), ShardWork(task, 3), {"n": 1}, str(folder), engine="inline")
    assert ran == [0, 1, 2] and manifest["complete"]
    with pytest.raises(InputError, match="no engine named 'warp'"):
        engine.ENGINES.get("warp")


def test_the_fork_servers_preload_names_modules_that_exist():
    """engine.PRELOAD names modules as strings, and the fork server skips one that does not import:
    a rename must not drop one silently."""
    occgen_names = [name for name in engine.PRELOAD if name.startswith("occgen")]
    assert occgen_names[0] == "occgen.runtime.worker_preload"  # first: it sets the signals and the allocator
    for name in occgen_names:
        assert importlib.util.find_spec(name) is not None, name
    for name in engine.PRELOAD:
        if name != "pandas":  # optional: pyarrow imports it only when installed
            assert importlib.util.find_spec(name) is not None, name


class _Probe:  # what the oracle reads of a probe
    label, needed = 2, 3.0


def _trial(n: int = 3):
    from occgen.evaluation import methods
    from occgen.sim import moves

    return methods.Trial(session=None, probes=[_Probe()] * n, move_set=moves.AXIS,
                         models={"apdc": None, "mr": None, "compare_mr": None})


def test_table_ii_runs_every_registered_method_its_models_allow_in_order(monkeypatch):
    from occgen.evaluation import active, methods

    runs = []

    def far_left(trial, step):
        runs.append(step)
        return {"far_left": active.stay(len(trial.probes))}

    mine = methods.Method("far_left", "always far to the left", "far-left", 50, far_left)
    monkeypatch.setitem(methods.METHODS._entries, "far_left", mine)
    trial, fixed = _trial(), {}
    first = methods.outcomes(trial, 4.0, fixed)
    assert list(first) == ["baseline", "far_left", "oracle"]  # the APDC's methods need their models
    second = methods.outcomes(trial, 8.0, fixed)
    assert list(second) == ["baseline", "far_left", "oracle"] and runs == [4.0, 8.0]
    assert second["baseline"] is first["baseline"] and second["oracle"] is first["oracle"]  # fixed: run once
    assert np.allclose(first["oracle"].travel, [3.0] * 3) and np.allclose(first["oracle"].offsets[:, 0], 3.0)
    assert methods.title("far_left") == "always far to the left" and methods.short("far_left") == "far-left"
    assert [methods.title(n) for n in ("apdc_1", "apdc_2", "apdc_mr_3")] == [
        "APDC, 1 step", "APDC, 2 steps", "APDC + MR, up to 3 rounds (closed loop)"]
    assert methods.short("apdc_mr_3") == "loop-3" and methods.title("nobody") == "nobody"
    order = [m.order for m in methods.ordered()]
    assert order == sorted(order) and methods.ordered()[-1].name == "clean"
