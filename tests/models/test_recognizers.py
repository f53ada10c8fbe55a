"""The recognizers: the dlib port against dlib itself, the chip warp, the ONNX backend."""

import numpy as np
import pytest

from occgen.core.imageio import decode_rgb
from occgen.models.recognizers import RecognizerError, load

from conftest import LFW

dlib = pytest.importorskip("dlib")
pytest.importorskip("torch")


def _photos():
    """One photo of each of the ten lfw-10x10 people."""
    return [sorted(p.glob("*.jpg"))[0] for p in sorted(LFW.iterdir()) if p.is_dir()]


@pytest.fixture(scope="module")
def dlib_reference():
    """dlib's own chips and descriptors of the photos, and occgen's aligned crops of them."""
    from occgen.inputs.faces import align

    detector = dlib.get_frontal_face_detector()
    sp5 = dlib.shape_predictor(align.model_path("shape_predictor_5_face_landmarks.dat"))
    model = dlib.face_recognition_model_v1(align.model_path("dlib_face_recognition_resnet_model_v1.dat"))
    chips, crops = [], []
    for path in _photos():
        rgb = decode_rgb(path.read_bytes())
        rect = detector(rgb, 1)[0]
        chips.append(dlib.get_face_chip(rgb, sp5(rgb, rect), 150, 0.25))
        crops.append(align.align(rgb))
    chips = np.stack(chips)
    descriptors = np.array([model.compute_face_descriptor(c) for c in chips])
    return chips, np.stack(crops), descriptors


def test_dlib_port_matches_dlib_on_real_photos(dlib_reference):
    chips, _, reference = dlib_reference
    rec = load("dlib")
    ours, maps = rec.chips(chips, tuple(rec.map_names()))
    assert np.linalg.norm(ours - reference, axis=1).max() < 1e-4
    assert {k: v.shape[1:] for k, v in maps.items()} == {
        "level1": (32, 35, 35), "level2": (64, 17, 17), "level3": (128, 8, 8),
        "level4": (256, 4, 4), "level5": (256, 2, 2)}
    assert all(rec.map_shape(k) == v.shape[1:] for k, v in maps.items())


def test_fixed_chip_warp_from_the_112_crop_is_close_to_dlibs_chip(dlib_reference):
    _, crops, reference = dlib_reference
    ours, _ = load("dlib")(crops)
    distance = np.linalg.norm(ours - reference, axis=1)
    assert np.median(distance) < 0.25  # different people are about 0.6 and more apart
    # the same person stays nearer to dlib's chip of themselves than to anyone else's
    cross = np.linalg.norm(ours[:, None] - reference[None], axis=2)
    assert (cross.argmin(1) == np.arange(len(ours))).mean() >= 0.9


def test_dat_reader_refuses_other_files(tmp_path):
    from occgen.inputs.faces.align import model_path
    from occgen.models.recognizers.dlib_resnet import DatFormatError, read_dat

    real = open(model_path("dlib_face_recognition_resnet_model_v1.dat"), "rb").read()
    truncated = tmp_path / "truncated.dat"
    truncated.write_bytes(real[: len(real) // 2])
    with pytest.raises(DatFormatError):
        read_dat(str(truncated))
    other = tmp_path / "shape_predictor.dat"
    other.write_bytes(open(model_path("shape_predictor_5_face_landmarks.dat"), "rb").read())
    with pytest.raises(DatFormatError):
        read_dat(str(other))


def test_unknown_recognizer_and_map_are_refused():
    with pytest.raises(RecognizerError, match="unknown recognizer"):
        load("arcface")
    with pytest.raises(RecognizerError, match="no feature map 'level9'"):
        load("dlib").map_shape("level9")


def _tiny_onnx(path, rng):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    w1 = rng.normal(size=(8, 3, 3, 3)).astype(np.float32)
    w2 = rng.normal(size=(8 * 28 * 28, 16)).astype(np.float32) / 100
    nodes = [helper.make_node("Conv", ["x", "w1"], ["c1"], strides=[4, 4], pads=[1, 1, 1, 1]),
             helper.make_node("Relu", ["c1"], ["stage4"]),
             helper.make_node("Flatten", ["stage4"], ["flat"]),
             helper.make_node("MatMul", ["flat", "w2"], ["embedding"])]
    graph = helper.make_graph(nodes, "tiny", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 3, 112, 112])],
                              [helper.make_tensor_value_info("embedding", TensorProto.FLOAT, ["N", 16])],
                              [numpy_helper.from_array(w1, "w1"), numpy_helper.from_array(w2, "w2")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return w1, w2


def test_onnx_backend_exposes_an_intermediate_output(tmp_path):
    pytest.importorskip("onnxruntime")
    import torch
    import torch.nn.functional as F

    rng = np.random.default_rng(0)
    w1, w2 = _tiny_onnx(tmp_path / "tiny.onnx", rng)
    rec = load(f"onnx:{tmp_path / 'tiny.onnx'}", feature_output="stage4")
    assert rec.embedding_size == 16 and rec.map_shape("stage4") == (8, 28, 28) and rec.id.startswith("onnx:tiny.onnx:")
    faces = rng.integers(0, 256, (5, 112, 112, 3), dtype=np.uint8)
    emb, maps = rec(faces, ("stage4",))
    x = torch.from_numpy((faces.transpose(0, 3, 1, 2).astype(np.float32) - 127.5) / 127.5)
    want = F.relu(F.conv2d(x, torch.from_numpy(w1), stride=4, padding=1)).numpy()
    np.testing.assert_allclose(maps["stage4"], want, atol=1e-4)
    np.testing.assert_allclose(emb, want.reshape(5, -1) @ w2, atol=1e-3)
    # BGR order feeds the channels reversed
    bgr = load(f"onnx:{tmp_path / 'tiny.onnx'}", feature_output="stage4", channels="bgr")
    np.testing.assert_allclose(bgr(faces[:, :, :, ::-1].copy(), ("stage4",))[1]["stage4"], maps["stage4"], atol=1e-4)
    with pytest.raises(RecognizerError, match="no tensor named"):
        load(f"onnx:{tmp_path / 'tiny.onnx'}", feature_output="nope")
