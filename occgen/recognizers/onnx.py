"""The ``onnx:PATH`` recognizer: any ArcFace-style ONNX model through onnxruntime.

The defaults are ArcFace's: a 112x112 RGB input in NCHW layout, normalised as
``(pixel - 127.5) / 127.5``, with the embedding as the first graph output.  ``feature_output``
names the tensor used as the spatial feature map (for an insightface ResNet-50, the 512x7x7
output of its last residual stage).  A tensor that is not a graph output is made one when the
model is loaded (this needs the ``onnx`` package).
"""

from __future__ import annotations

import hashlib
import os

import cv2
import numpy as np

from .. import userfiles
from . import Recognizer, RecognizerError


def _with_outputs(model_bytes: bytes, names: list[str]) -> bytes:
    """The model with ``names`` added to its graph outputs."""
    try:
        import onnx
        from onnx import shape_inference
    except ImportError:
        raise RecognizerError("exposing an intermediate tensor needs the onnx package: pip install onnx") from None
    model = onnx.load_from_string(model_bytes)
    inferred = shape_inference.infer_shapes(model)
    known = {v.name: v for v in list(inferred.graph.value_info) + list(inferred.graph.output)}
    produced = {o for node in model.graph.node for o in node.output}
    for name in names:
        if name not in produced:
            raise RecognizerError(f"the ONNX model has no tensor named {name!r}")
        if name in known:
            model.graph.output.append(known[name])
        else:
            model.graph.output.append(onnx.helper.make_empty_tensor_value_info(name))
    return model.SerializeToString()


class OnnxRecognizer(Recognizer):
    def __init__(self, path: str, *, feature_output: str | None = None, embedding_output: str | None = None,
                 input_size: int = 112, channels: str = "rgb", mean: float | tuple = 127.5,
                 std: float | tuple = 127.5, batch_size: int = 64, threads: int | None = None, placement=None):
        try:
            import onnxruntime as ort
        except ImportError:
            raise RecognizerError("the onnx recognizer needs onnxruntime: pip install 'occgen[onnx]'") from None
        if not os.path.exists(path):
            raise RecognizerError(f"no ONNX model at {path}")
        if channels not in ("rgb", "bgr"):
            raise RecognizerError(f"channels must be rgb or bgr, not {channels!r}")
        model_bytes = userfiles.read_bytes(path, "model")
        self.id = f"onnx:{os.path.basename(path)}:{hashlib.sha256(model_bytes).hexdigest()[:16]}"
        providers = ["CPUExecutionProvider"]
        if placement is not None and placement.kind == "cuda":
            if "CUDAExecutionProvider" not in ort.get_available_providers():
                raise RecognizerError("this onnxruntime has no CUDA provider: install onnxruntime-gpu, "
                                      "or run with --device cpu")
            providers = [("CUDAExecutionProvider", {"device_id": int(placement.device.split(":")[1])})] + providers
        self.precision = "model"  # the graph runs in its own types; --precision does not apply
        options = ort.SessionOptions()
        if threads:
            options.intra_op_num_threads = threads
        try:
            session = ort.InferenceSession(model_bytes, options, providers=providers)
        except Exception as e:  # noqa: BLE001 - onnxruntime's errors have no common public root
            raise RecognizerError(f"{path}: onnxruntime cannot load it as an ONNX model "
                                  f"({str(e).splitlines()[0][:160]})") from None
        outputs = [o.name for o in session.get_outputs()]
        self.embedding_output = embedding_output or outputs[0]
        wanted = [n for n in (self.embedding_output, feature_output) if n and n not in outputs]
        if wanted:
            session = ort.InferenceSession(_with_outputs(model_bytes, wanted), options, providers=providers)
        self.session = session
        self.input_name = session.get_inputs()[0].name
        self.feature_output = feature_output
        self.input_size = int(input_size)
        self.channels = channels
        self.mean = np.asarray(mean, np.float32).reshape(-1, 1, 1)
        self.std = np.asarray(std, np.float32).reshape(-1, 1, 1)
        self.batch_size = batch_size
        probe = self._run(np.zeros((1, 112, 112, 3), np.uint8), [self.embedding_output] + ([feature_output] if feature_output else []))
        self.embedding_size = int(np.prod(probe[0].shape[1:]))
        self._map_shape = tuple(int(s) for s in probe[1].shape[1:]) if feature_output else None
        if self._map_shape is not None and len(self._map_shape) != 3:
            raise RecognizerError(f"feature output {feature_output!r} has shape {probe[1].shape}, not (N, C, H, W)")

    def _run(self, faces: np.ndarray, names: list[str]) -> list[np.ndarray]:
        x = faces
        if self.input_size != x.shape[1]:
            x = np.stack([cv2.resize(f, (self.input_size, self.input_size), interpolation=cv2.INTER_LINEAR) for f in x])
        if self.channels == "bgr":
            x = x[..., ::-1]
        x = (x.transpose(0, 3, 1, 2).astype(np.float32) - self.mean) / self.std
        return self.session.run(names, {self.input_name: x})

    def map_names(self) -> list[str]:
        return [self.feature_output] if self.feature_output else []

    def map_shape(self, name: str) -> tuple[int, int, int]:
        self.check_map(name)
        return self._map_shape

    def default_map(self) -> str:
        if not self.feature_output:
            raise RecognizerError(f"{self.id} has no feature map: name one with --feature-output")
        return self.feature_output

    def __call__(self, faces: np.ndarray, maps: tuple[str, ...] = ()) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        for name in maps:
            self.check_map(name)
        faces = np.asarray(faces)
        if faces.ndim != 4 or faces.shape[1:] != (112, 112, 3):
            raise ValueError(f"expected aligned faces (N, 112, 112, 3), got {faces.shape}")
        names = [self.embedding_output] + list(maps)
        parts = [self._run(faces[i:i + self.batch_size], names) for i in range(0, len(faces), self.batch_size)]
        if not parts:
            return np.zeros((0, self.embedding_size), np.float32), {n: np.zeros((0, *self._map_shape), np.float32) for n in maps}
        emb = np.concatenate([p[0].reshape(len(p[0]), -1) for p in parts]).astype(np.float32)
        return emb, {n: np.concatenate([p[k + 1] for p in parts]).astype(np.float32) for k, n in enumerate(maps)}
