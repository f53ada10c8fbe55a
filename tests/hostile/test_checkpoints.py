"""A checkpoint is an input: passed between people or downloaded, it is as untrusted as a photo.
Every field a later user reads is checked against its type and range, and the weights against the
network the config describes, before anything the config sizes is allocated: each failure is one
line naming the field."""

import math

import pytest

torch = pytest.importorskip("torch")

from occgen.evaluation.protocols import write_lfw_pairs  # noqa: E402
from occgen.models import recognizers  # noqa: E402
from occgen.models.checkpoints import CheckpointError, load_apdc, load_mr  # noqa: E402

from conftest import LFW, run_cli  # noqa: E402


def _mutated(source, tmp_path, change):
    ck = torch.load(source, map_location="cpu", weights_only=True)
    change(ck)
    path = tmp_path / source.name
    torch.save(ck, path)
    return str(path)


def _set(block, key, value):
    def change(ck):
        (ck if block is None else ck[block])[key] = value
    return change


def _drop(block, key):
    return lambda ck: (ck if block is None else ck[block]).pop(key)


def _weights(fn):
    def change(ck):
        for name, t in ck["state_dict"].items():
            if t.is_floating_point():
                ck["state_dict"][name] = fn(name, t)
    return change


APDC_CASES = {
    "input_shape missing": (_drop(None, "input_shape"), "input_shape is missing"),
    "input_shape text": (_set(None, "input_shape", "256x9x9"), "input_shape must be a list"),
    "input_shape huge": (_set(None, "input_shape", [65536, 65536]), "input_shape"),
    "scene_distribution text": (_set(None, "scene_distribution", "gain 2"), "scene_distribution must be a mapping"),
    "gain NaN": (lambda ck: ck["scene_distribution"].update(gain=[math.nan, 2.0]), "scene_distribution.gain"),
    "moves unknown": (lambda ck: ck["scene_distribution"].update(moves="spiral"), "scene_distribution.moves"),
    "loop rate NaN": (lambda ck: ck["loop_rule"].update(keep_rate=math.nan), "loop_rule.keep_rate"),
    "loop threshold NaN": (lambda ck: ck["loop_rule"].update(log_threshold=math.nan), "loop_rule.log_threshold"),
    "recognizer a list": (_set(None, "recognizer", ["dlib"]), "recognizer must be text"),
    "options not plain": (_set(None, "recognizer_options", {"mean": [1, 2]}), "recognizer_options"),
    "state_dict text": (_set(None, "state_dict", "weights"), "state_dict must be a mapping"),
    "threshold NaN": (lambda ck: ck["verification_threshold"].update(value=math.nan), "verification_threshold.value"),
    "threshold 1e300": (lambda ck: ck["verification_threshold"].update(value=1e300), "verification_threshold.value"),
    "hidden huge": (lambda ck: ck["config"].update(hidden=10 ** 9), "config.hidden"),
    "hidden not the weights'": (lambda ck: ck["config"].update(hidden=ck["config"]["hidden"] + 1), "weight fc1"),
    "weight reshaped": (lambda ck: ck["state_dict"].update(
        {"fc2.bias": torch.zeros(len(ck["class_names"]) + 1)}), "weight fc2.bias"),
    "9 classes over 5": (_set(None, "class_names", ["none", "left", "right", "up", "down", "up-left", "up-right",
                                                    "down-left", "down-right"]), "weight fc2"),
    "weights NaN": (_weights(lambda name, t: torch.full_like(t, math.nan)), "NaN or inf"),
    "a weight float64": (lambda ck: ck["state_dict"].update(fc1_bias=None) or ck["state_dict"].pop("fc1_bias")
                         or ck["state_dict"].update({"fc1.bias": ck["state_dict"]["fc1.bias"].double()}), "float64"),
    "a weight missing": (lambda ck: ck["state_dict"].pop("fc1.weight"), "missing"),
}


MR_CASES = {
    "size missing": (_drop("config", "size"), "config.size is missing"),
    "width huge": (lambda ck: ck["config"].update(width=10 ** 7), "config.width"),
    "size not the weights'": (lambda ck: ck["config"].update(size=ck["config"]["size"] * 2), "weight"),
    "backbone a number": (lambda ck: ck["config"].update(backbone=5), "config.backbone must be text"),
    "weights inf": (_weights(lambda name, t: t + math.inf), "NaN or inf"),
}


@pytest.mark.parametrize("kind,case", [("apdc", c) for c in APDC_CASES] + [("mr", c) for c in MR_CASES])
def test_a_damaged_checkpoint_gives_one_line_naming_the_field(kind, case, small_models, tmp_path):
    change, words = (APDC_CASES if kind == "apdc" else MR_CASES)[case]
    path = _mutated(small_models[0 if kind == "apdc" else 1], tmp_path, change)
    with pytest.raises(CheckpointError) as caught:
        (load_apdc if kind == "apdc" else load_mr)(path)
    message = str(caught.value)
    assert words in message and "\n" not in message and message.startswith(path), message


SIGNED_CASES = {
    "rule back NaN": (lambda ck: ck["trial_rule"].update(back_below=math.nan), "trial_rule.back_below"),
    "rule back above 0": (lambda ck: ck["trial_rule"].update(back_below=0.5), "trial_rule.back_below"),
    "rule again 2": (lambda ck: ck["trial_rule"].update(off_axis_above=2.0), "trial_rule.off_axis_above"),
    "rule text": (_set(None, "trial_rule", "back below -0.2"), "trial_rule must be a mapping"),
    "signed text": (lambda ck: ck["config"].update(signed="yes"), "config.signed"),
    "a signed head read as the paper's": (lambda ck: ck["config"].update(signed=False), "weight head"),
}


@pytest.mark.parametrize("case", SIGNED_CASES)
def test_a_damaged_signed_mr_gives_one_line_naming_the_field(case, small_signed, tmp_path):
    change, words = SIGNED_CASES[case]
    path = _mutated(small_signed[1], tmp_path, change)
    with pytest.raises(CheckpointError) as caught:
        load_mr(path)
    message = str(caught.value)
    assert words in message and "\n" not in message and message.startswith(path), message


def test_the_real_signed_mr_loads_with_its_rule(small_signed):
    model, ck = load_mr(str(small_signed[1]))
    assert model.signed and model.trial_rule == ck["trial_rule"]


def test_the_real_checkpoints_still_load(small_models):
    model, ck = load_apdc(str(small_models[0]))
    assert not any(p.is_meta for p in model.parameters()) and ck["kind"] == "apdc"
    saved = torch.load(small_models[0], map_location="cpu", weights_only=True)
    for key in set(saved) - {"state_dict"}:  # checked, never rewritten (a list kept a list: is_current compares)
        assert ck[key] == saved[key] and type(ck[key]) is type(saved[key]), key
    mr, _ = load_mr(str(small_models[1]))
    assert not any(p.is_meta for p in mr.parameters()) and not any(b.is_meta for b in mr.buffers())


def test_a_recognizer_option_it_does_not_take_is_one_line():
    with pytest.raises(recognizers.RecognizerError, match="takes no option 'bogus'"):
        recognizers.load("dlib", bogus=1)


def test_eval_refuses_an_apdc_with_nan_weights_before_any_figure(small_models, sample_objects, tmp_path):
    path = _mutated(small_models[0], tmp_path, _weights(lambda name, t: torch.full_like(t, math.nan)))
    pairs = tmp_path / "pairs.txt"
    write_lfw_pairs(str(pairs), str(LFW), ["George_W_Bush", "Tony_Blair", "Colin_Powell"])
    proc = run_cli("eval", "--protocol", "lfw", "--pairs", pairs, "--images", LFW, "--objects", sample_objects,
                   "--split", "train", "--apdc", path, "--out", tmp_path / "report", "--max-pairs", "20",
                   check=False)
    assert proc.returncode == 1 and "holds NaN or inf" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "report").exists()
