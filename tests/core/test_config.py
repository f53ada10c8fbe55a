"""Configs validate themselves: the same one-line error in Python and in the CLI, and any value
either refused or run to a complete, verifiable folder."""

import dataclasses
import math
import os
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from occgen import formats
from occgen.core import config
from occgen.core.errors import ConfigError, OccgenError
from occgen.evaluation.evaluate import EvalConfig
from occgen.stages.compose import ComposeConfig
from occgen.stages.embed import EmbedConfig
from occgen.stages.extract import ExtractConfig
from occgen.stages.render import Realism, RenderConfig
from occgen.train import ApdcConfig, MrConfig

from conftest import SAMPLE

REQUIRED = {
    ExtractConfig: {"annotations": "a.json", "images": "img"},
    ComposeConfig: {"faces": "faces", "objects": "objects", "num": 10},
    RenderConfig: {"scenes": "scenes"},
    Realism: {},
    EmbedConfig: {"data": "pairs"},
    ApdcConfig: {"data": "pairs", "features": "features"},
    MrConfig: {"data": "pairs"},
    EvalConfig: {"protocol": "lfw", "pairs": "pairs.txt", "objects": "objects"},
}


def _bad_values(meta: dict):
    """Values that a field of this kind and these bounds must refuse."""
    kind = meta["kind"]
    out = []
    if kind in ("int", "float"):
        out += ["3", True, None if kind == "float" else 1.5]
        if kind == "float":
            out += [math.nan, math.inf, -math.inf]
        if meta["min"] is not None:
            out.append(meta["min"] - 1 if not meta["min_open"] else meta["min"])
        if meta["max"] is not None:
            out.append(meta["max"] + 1 if not meta["max_open"] else meta["max"])
    elif kind == "range":
        lo = meta["min"] if meta["min"] is not None else -1
        hi = meta["max"] if meta["max"] is not None else lo + 2
        mid_a, mid_b = lo + (hi - lo) * 0.25, lo + (hi - lo) * 0.75
        out += [(mid_b, mid_a), (math.nan, mid_b), (mid_a, math.inf), (mid_a,), "0.2:0.6"]
        if meta["min"] is not None:
            out.append((meta["min"] - 1, mid_b))
    elif kind == "floats":
        out += [(), (math.nan,), "0,1"]
        if meta["max"] is not None:
            out.append((meta["max"] + 1,))
    elif kind == "bool":
        out += ["yes", 1]
    elif kind in ("str", "path"):
        out += [3]
        if kind == "path" or meta["nonempty"]:
            out.append("  ")
        if meta["choices"]:
            out.append("nope")
    elif kind == "names":
        out += ["Bob", ["Bob", ""], [3]]
        if meta["nonempty"]:
            out.append([])
    return [v for v in out if v is not None]


CASES = [(cls, f.name, v) for cls in REQUIRED for f in config.settings(cls) for v in _bad_values(f.metadata)]


@pytest.mark.parametrize("cls,name,value", CASES, ids=[f"{c.__name__}.{n}={v!r}" for c, n, v in CASES])
def test_every_config_refuses_a_bad_value_naming_the_field(cls, name, value):
    with pytest.raises(ConfigError) as raised:
        cls(**{**REQUIRED[cls], name: value})
    assert raised.value.field == name
    assert str(raised.value).startswith(f"{name}: ") and "\n" not in str(raised.value)
    assert isinstance(raised.value, OccgenError) and isinstance(raised.value, ValueError)


def test_paths_and_lists_are_accepted_and_normalised():
    cfg = ComposeConfig(faces=Path("faces"), objects=Path("objects"), num=np.int64(5), occlusion=[0.3, 0.5],
                        exclude_identities=["A", "B"], gain=(1, 2))
    assert cfg.faces == os.path.realpath("faces") and cfg.num == 5 and type(cfg.num) is int
    assert cfg.occlusion == (0.3, 0.5) and cfg.exclude_identities == ("A", "B") and cfg.gain == (1.0, 2.0)
    assert cfg.replace(num=7).num == 7
    with pytest.raises(ConfigError, match="num: must be in"):
        cfg.replace(num=0)


# the CLI shows the config's own message, with the field called by its option
CLI_CASES = [
    (["extract", "--annotations", "{ann}", "--images", "{img}", "--out", "{out}", "--min-size", "0"],
     ExtractConfig, "min_size", 0, "--min-size"),
    (["extract", "--annotations", "{ann}", "--images", "{img}", "--out", "{out}", "--min-coverage", "nan"],
     ExtractConfig, "min_coverage", math.nan, "--min-coverage"),
    (["extract", "--annotations", "{ann}", "--images", "{img}", "--out", "{out}", "--split", "test"],
     ExtractConfig, "split", "test", "--split"),
    (["compose", "--faces", "{faces}", "--objects", "{img}", "--out", "{out}", "--num", "5", "--occlusion", "0.6:0.2"],
     ComposeConfig, "occlusion", (0.6, 0.2), "--occlusion"),
    (["compose", "--faces", "{faces}", "--objects", "{img}", "--out", "{out}", "--num", "5", "--gain", "-1:2"],
     ComposeConfig, "gain", (-1.0, 2.0), "--gain"),
    (["compose", "--faces", "{faces}", "--objects", "{img}", "--out", "{out}", "--num", "5", "--gain", "fast"],
     ComposeConfig, "gain", "fast", "--gain"),
    (["compose", "--faces", "{faces}", "--objects", "{img}", "--out", "{out}", "--num", "0"],
     ComposeConfig, "num", 0, "--num"),
    (["render", "--scenes", "{img}", "--out", "{out}", "--trial-fraction", "0:1"],
     RenderConfig, "trial_fraction", (0.0, 1.0), "--trial-fraction"),
    (["render", "--scenes", "{img}", "--out", "{out}", "--noise", "inf"], Realism, "noise", math.inf, "--noise"),
    (["render", "--scenes", "{img}", "--out", "{out}", "--trials", "100000"], RenderConfig, "trials", 100000,
     "--trials"),
    (["embed", "--pairs", "{img}", "--out", "{out}", "--batch-size", "0"], EmbedConfig, "batch_size", 0,
     "--batch-size"),
    (["train", "mr", "--pairs", "{img}", "--out", "{out}", "--val-fraction", "1"], MrConfig, "val_fraction", 1.0,
     "--val-fraction"),
    (["train", "apdc", "--pairs", "{img}", "--features", "{img}", "--out", "{out}", "--lr", "0"], ApdcConfig, "lr",
     0.0, "--lr"),
    (["eval", "--protocol", "lfw", "--pairs", "{ann}", "--objects", "{img}", "--out", "{out}", "--levels", "0,1.5"],
     EvalConfig, "levels", (0.0, 1.5), "--levels"),
    (["eval", "--protocol", "lfw", "--pairs", "{ann}", "--objects", "{img}", "--out", "{out}", "--steps", "4,-8"],
     EvalConfig, "steps", (4.0, -8.0), "--steps"),
]


@pytest.mark.parametrize("args,cls,name,value,option", CLI_CASES, ids=[c[4] + "=" + c[0][-1] for c in CLI_CASES])
def test_cli_prints_the_configs_message(args, cls, name, value, option, tmp_path):
    from occgen.cli.main import cli

    paths = {"ann": SAMPLE / "coco" / "instances_train2017.json", "img": SAMPLE / "coco" / "images",
             "faces": SAMPLE / "faces", "out": tmp_path / "out"}
    result = CliRunner().invoke(cli, [a.format(**paths) for a in args])
    assert result.exit_code == 1, result.output
    with pytest.raises(ConfigError) as raised:
        cls(**{**REQUIRED[cls], name: value})
    assert result.output.strip() == "Error: " + raised.value.message(option)
    assert not (tmp_path / "out").exists()  # refused before anything was written


def _random_value(rng, f):
    meta = f.metadata
    lo = meta["min"] if meta["min"] is not None else -5
    hi = meta["max"] if meta["max"] is not None else lo + 10
    hi = min(hi, lo + 10)
    specials = [math.nan, math.inf, -math.inf, -1.0, 0.0, lo, hi]
    pick = lambda: float(rng.choice(specials)) if rng.random() < 0.2 else float(rng.uniform(lo, hi))  # noqa: E731
    if meta["kind"] == "range":
        a, b = sorted((pick(), pick()))
        return (b, a) if rng.random() < 0.2 else (a, b)
    if meta["kind"] == "int":
        return int(rng.integers(int(lo) - 2, int(hi) + 3))
    return pick()


def test_random_options_are_refused_in_one_line_or_make_a_complete_folder(sample_objects, tmp_path):
    """Property-style: draws of compose and render options (NaN, inf, negative, reversed ranges
    among them) are each either refused with a ConfigError or run to a folder that verifies."""
    from occgen.stages.compose import compose
    from occgen.stages.render import render

    rng = np.random.default_rng(0)
    compose_fields = [f for f in config.settings(ComposeConfig)
                      if f.name in ("occlusion", "none_fraction", "none_beside", "gain", "scale", "across", "soften",
                                    "tolerance", "max_rescales")]
    render_fields = [f for f in config.settings(RenderConfig) if f.name in ("trials", "trial_fraction")]
    refused = ran = 0
    for k in range(40):
        f = compose_fields[k % len(compose_fields)]
        g = render_fields[k % len(render_fields)]
        options = {f.name: _random_value(rng, f)}
        try:
            cfg = ComposeConfig(faces=str(SAMPLE / "faces"), objects=str(sample_objects), num=6, seed=k,
                                samples_per_shard=3, **options)
            rcfg = RenderConfig(scenes=str(tmp_path / f"s{k}"), **{g.name: _random_value(rng, g)})
        except ConfigError as e:
            assert "\n" not in str(e) and str(e).split(":")[0] in (f.name, g.name)
            refused += 1
            continue
        try:
            compose(cfg, str(tmp_path / f"s{k}"))
        except OccgenError as e:  # a run may still find the values meaningless, in one line
            assert "\n" not in str(e)
            assert not list((tmp_path / f"s{k}").glob("*.parquet")) or formats.verify(tmp_path / f"s{k}")
            continue
        assert not formats.verify(tmp_path / f"s{k}")
        render(rcfg, str(tmp_path / f"p{k}"))
        assert not formats.verify(tmp_path / f"p{k}")
        ratios = [r for r in formats.read_table(tmp_path / f"p{k}", ["ratio"]).column("ratio").to_pylist() if r is not None]
        assert all(0 < r <= 1 for r in ratios)
        ran += 1
    assert refused and ran  # both outcomes were exercised


def test_every_setting_has_help():
    for cls in REQUIRED:
        for f in config.settings(cls):
            assert f.metadata["help"], f"{cls.__name__}.{f.name} has no help"
            assert dataclasses.is_dataclass(cls)


def _options(command, path=()):
    import click

    for param in command.params:
        yield path + (command.name,), param
    if isinstance(command, click.Group):
        for sub in command.commands.values():
            yield from _options(sub, path + (command.name,))


def test_every_integer_option_has_an_upper_bound_that_the_code_below_holds():
    """An integer past what Python's C code, numpy or Lance can hold is refused at the door, in one
    line, rather than deep in a library as an OverflowError."""
    import click

    from occgen.cli.main import cli

    unbounded = [f"{' '.join(p)} {param.name}" for p, param in _options(cli)
                 if isinstance(param.type, click.IntRange) and param.type.max is None]
    assert not unbounded
    with pytest.raises(TypeError, match="upper bound"):
        config.setting(1, "a count", kind="int", min=1)
    for args in (["export", SAMPLE, "--out", "x", "--samples-per-shard", 2 ** 64],
                 ["export", SAMPLE, "--out", "x", "--samples-per-shard", 2 ** 32],
                 ["compose", "--faces", SAMPLE, "--objects", SAMPLE, "--out", "x", "--num", 1, "--workers", 10 ** 20]):
        result = CliRunner().invoke(cli, list(map(str, args)))
        assert result.exit_code == 2 and "is not in the range" in result.output, result.output
