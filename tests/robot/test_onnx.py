"""The policy exported to ONNX (occgen export-models) and run without PyTorch (OnnxPolicy,
occgen act --onnx): the same answers as the checkpoints', within 1e-5."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from conftest import ROOT, SAMPLE, run_cli

pytest.importorskip("torch")
pytest.importorskip("dlib")
pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

from occgen.core import imageio
from occgen.robot import ActivePolicy
from occgen.robot.onnx import OnnxPolicy
from occgen.sim import moves


@pytest.fixture(scope="module")
def exported(small_models, tmp_path_factory):
    out = tmp_path_factory.mktemp("onnx") / "policy"
    proc = run_cli("export-models", "--models", small_models[0].parent, "--out", out)
    assert "policy.json" in proc.stdout
    return out


def _faces(n):
    return [imageio.decode_rgb(p.read_bytes()) for p in sorted((SAMPLE / "faces").glob("*/*.jpg"))[:n]]


def test_the_onnx_policy_answers_as_the_checkpoints_do(small_models, exported):
    torch_policy, onnx_policy = ActivePolicy(str(small_models[0].parent)), OnnxPolicy(str(exported))
    frame = np.full((480, 640, 3), 90, np.uint8)
    crops = _faces(24)
    frame[100:324, 300:524] = cv2.resize(crops[0], (224, 224), interpolation=cv2.INTER_LINEAR)
    for view in crops + [frame]:
        want, got = torch_policy.decide(view), onnx_policy.decide(view)
        assert got.move == want.move and got.stop == want.stop and got.box == want.box
        assert max(abs(got.probabilities[k] - want.probabilities[k]) for k in want.probabilities) < 1e-5
        assert got.verification_threshold == want.verification_threshold
    for before in crops[:12]:
        after = np.roll(before, 5, axis=1)
        want, got = torch_policy.after_trial(before, after), onnx_policy.after_trial(before, after)
        assert abs(got.ratio - want.ratio) < 1e-5 and abs(got.move - want.move) < 1e-4
    record = json.loads((exported / "policy.json").read_text())
    assert record["recognizer_id"] == "dlib:resnet_v1" and record["class_names"][0] == "none"


def test_a_signed_mr_exports_and_answers_as_its_checkpoint_does(small_models, small_signed, tmp_path):
    out = tmp_path / "policy"
    run_cli("export-models", "--models", small_models[0].parent, "--mr", small_signed[1], "--out", out)
    assert json.loads((out / "policy.json").read_text())["mr_signed"] is True
    torch_policy, onnx_policy = ActivePolicy(str(small_models[0]), str(small_signed[1])), OnnxPolicy(str(out))
    for before in _faces(12):
        after = np.roll(before, 5, axis=1)
        want, got = torch_policy.after_trial(before, after), onnx_policy.after_trial(before, after)
        assert abs(got.ratio - want.ratio) < 1e-5 and abs(got.off_axis - want.off_axis) < 1e-5
        assert got.ask_again == want.ask_again and abs(got.move - want.move) < 1e-4


def test_the_onnx_policy_runs_where_pytorch_cannot_be_imported(exported, tmp_path):
    frame = tmp_path / "frame.png"
    cv2.imwrite(str(frame), _faces(1)[0][:, :, ::-1])
    code = ("import sys; sys.modules['torch'] = None\n"  # any import of torch now fails
            "from occgen.cli.main import cli\n"
            f"cli(['act', {str(frame)!r}, '--onnx', {str(exported)!r}])\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    line = json.loads(proc.stdout.splitlines()[-1])
    assert line["face"] and line["found_by"] == "aligned" and line["move"] in line["probabilities"]


def test_networks_of_another_training_are_refused_beside_its_checkpoint(small_models, exported, tmp_path):
    import shutil

    apdc = str(small_models[0])
    OnnxPolicy(str(exported), checkpoint=apdc)  # its own checkpoint: accepted
    record = json.loads((exported / "policy.json").read_text())
    assert record["occlusion_of"] == "image"
    for field, value, words in (("class_names", list(moves.ALL.names), "move set"),
                                ("recognizer_id", "sface:2021dec", "recognizer"),
                                ("occlusion_of", "region", "occlusion measure")):
        other = tmp_path / field
        shutil.copytree(exported, other)
        (other / "policy.json").write_text(json.dumps({**record, field: value}))
        with pytest.raises(ValueError, match=f"trained with {words} .*, and these networks were exported with"):
            OnnxPolicy(str(other), checkpoint=apdc)
    proc = run_cli("act", SAMPLE / "faces", "--onnx", tmp_path / "class_names", "--models", small_models[0].parent,
                   check=False)
    assert proc.returncode == 1 and "export the models of this checkpoint" in proc.stderr


def test_a_changed_network_file_is_refused(exported, tmp_path):
    import shutil

    copy = tmp_path / "policy"
    shutil.copytree(exported, copy)
    data = bytearray((copy / "apdc.onnx").read_bytes())
    data[-10] ^= 0xFF
    (copy / "apdc.onnx").write_bytes(bytes(data))
    with pytest.raises(ValueError, match="apdc.onnx differs from the sha256 policy.json records"):
        OnnxPolicy(str(copy))
    with pytest.raises(ValueError, match="no policy.json"):
        OnnxPolicy(str(tmp_path))
    again = run_cli("export-models", "--models", exported, "--out", tmp_path / "x", check=False)
    assert again.returncode != 0  # a folder of ONNX files holds no checkpoint
