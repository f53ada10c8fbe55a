"""The Ray engine runs the same shard functions as the local pool and writes the same bytes; the
local pool's workers compute on one thread each."""

import functools
import os

import pytest

from occgen.stages.compose import ComposeConfig, compose
from occgen.stages.extract import ExtractConfig, extract
from occgen.stages.render import RenderConfig, render

from conftest import SAMPLE, shard_bytes


def test_ray_and_local_engines_write_identical_shards(tmp_path):
    pytest.importorskip("ray")
    stages = []
    for engine in ("local", "ray"):  # the engine starts a local Ray cluster and stops it after each stage
        root = tmp_path / engine
        extract(ExtractConfig(annotations=str(SAMPLE / "coco" / "instances_train2017.json"),
                              images=str(SAMPLE / "coco" / "images"), photos_per_shard=3),
                str(root / "objects"), workers=2, engine=engine)
        compose(ComposeConfig(faces=str(SAMPLE / "faces"), objects=str(root / "objects"), num=120, seed=4,
                              samples_per_shard=30), str(root / "scenes"), workers=2, engine=engine)
        render(RenderConfig(scenes=str(root / "scenes"), seed=4), str(root / "pairs"), workers=2, engine=engine)
        stages.append({name: shard_bytes(root / name) for name in ("objects", "scenes", "pairs")})
    local, remote = stages
    assert len(local["objects"]) == 3 and len(local["scenes"]) == 4 and len(local["pairs"]) == 4
    assert local == remote


def test_unknown_engine_is_refused():
    from occgen.runtime import engine

    with pytest.raises(ValueError, match="engine: must be one of local, ray \\(got 'spark'\\)"):
        list(engine.run(abs, [0, 1], engine="spark"))


def test_the_pool_gives_its_workers_one_thread_and_the_caller_its_environment_back(monkeypatch):
    """The thread variables were left set in the calling process: a test, the demo or a user's
    script that ran a pool and then started a program or a PyTorch training computed that on one
    thread (a training's weights differed in their last bits from a fresh process's)."""
    from occgen.runtime import engine

    for name in engine._THREAD_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    seen = list(engine.run_local(functools.partial(os.getenv, "OMP_NUM_THREADS"), [0, 1, 2], workers=2))
    assert seen == ["1", "1", "1"]  # each worker's setting
    assert [name for name in engine._THREAD_VARIABLES if name in os.environ] == []
    monkeypatch.setenv("OMP_NUM_THREADS", "3")  # an explicit setting wins, and stays
    list(engine.run_local(functools.partial(os.getenv, "OMP_NUM_THREADS"), [0, 1], workers=2))
    assert os.environ["OMP_NUM_THREADS"] == "3"
