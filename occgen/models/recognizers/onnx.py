"""The ``onnx:PATH`` recognizer: any ArcFace-style ONNX model through onnxruntime.

The defaults are ArcFace's: a 112x112 RGB input in NCHW layout, normalised as
``(pixel - 127.5) / 127.5``, with the embedding as the first graph output.  ``feature_output``
names the tensor (or tensors) offered as spatial feature maps (for an insightface ResNet-50, the
512x7x7 output of its last residual stage).  A tensor that is not a graph output is made one when
the model is loaded.

Real exported models are not always clean, so every model goes through the same door as it is
loaded, and what was done to it is listed in ``notes`` (the embed and eval logs print it):

- graph inputs that no node reads are dropped, and initializers listed among the graph inputs are
  treated as the constants they are;
- a fixed batch dimension is made symbolic when the graph then gives, for a batch of two faces,
  what it gives for each face alone; otherwise the model runs one batch of its fixed size at a
  time (the last one padded);
- quantized graphs (``QuantizeLinear`` / ``DequantizeLinear``, ``QLinear*``) run as onnxruntime
  runs them;
- the input's side is the model's own when it declares one.

Refused in one line, never with onnxruntime's traceback: a file that is not ONNX, a model with
more than one input to feed, an input that is not a float tensor of shape (N, 3, H, W), an
embedding output that is not (N, D), and a run that onnxruntime cannot complete.  NaN or inf in
what a model returns is stopped by :func:`occgen.models.recognizers.run_checked`, which names it.
"""

from __future__ import annotations

import hashlib
import os
import threading

import cv2
import numpy as np

from ... import storage
from ...core import stopping, userfiles
from ...core.errors import first_line
from . import Recognizer, RecognizerError

#: ONNX element types occgen can feed, as NumPy types: float32, float16, float64
_FLOAT_INPUTS = {1: np.float32, 10: np.float16, 11: np.float64}
_BATCH = "N"


def _onnx():
    try:
        import onnx
    except ImportError:
        raise RecognizerError("the onnx recognizer needs the onnx package: pip install 'occgen[onnx]'") from None
    return onnx


def _names_read(graph) -> set[str]:
    """Every tensor name a node of ``graph`` (or of a subgraph inside it) reads, and its outputs."""
    onnx = _onnx()
    names = {o.name for o in graph.output}
    for node in graph.node:
        names.update(node.input)
        for attr in node.attribute:
            subgraphs = [attr.g] if attr.type == onnx.AttributeProto.GRAPH else list(attr.graphs)
            for sub in subgraphs:
                names |= _names_read(sub)
    return names


def _dims(value_info) -> list[int | None]:
    """A tensor's dimensions, None where it is symbolic or unknown."""
    return [d.dim_value if d.HasField("dim_value") else None for d in value_info.type.tensor_type.shape.dim]


def _shape_words(value_info) -> str:
    dims = value_info.type.tensor_type.shape.dim
    return "(" + ", ".join(str(d.dim_value) if d.HasField("dim_value") else (d.dim_param or "?") for d in dims) + ")"


class ModelTimeout(RecognizerError):
    """One call of the model ran past ``OCCGEN_MODEL_TIMEOUT`` and was stopped."""


def _tensors(graph):
    """Every tensor a graph holds: its initializers and the tensors in its nodes' attributes
    (``Constant`` values, ``If`` and ``Loop`` bodies), subgraphs included."""
    yield from graph.initializer
    for node in graph.node:
        for attr in node.attribute:
            if attr.HasField("t"):
                yield attr.t
            yield from attr.tensors
            if attr.HasField("g"):
                yield from _tensors(attr.g)
            for sub in attr.graphs:
                yield from _tensors(sub)


def _load_external_data(model, path: str) -> None:
    """Read the model's external data (tensors stored beside it, ``location`` a path relative to the
    model's folder) into the model, so that onnxruntime never opens a file itself.  A location that
    is absolute, or resolves outside the model's folder (``..``, a symlink), is refused before any
    byte of it is read; so is external data of a model that has no folder (read from a bucket)."""
    onnx = _onnx()
    external = [t for t in _tensors(model.graph) if t.data_location == onnx.TensorProto.EXTERNAL]
    if not external:
        return
    reason = "its tensors are stored in external files, which occgen reads only beside a model on a local disk"
    if not path:
        raise RecognizerError(f"{path}: {reason}")
    storage.local_only(path, reason, error=RecognizerError)
    folder = os.path.realpath(os.path.dirname(os.path.abspath(path)))
    files: dict[str, bytes] = {}  # each external file read once, as a user's file (bounded, no FIFO), then sliced
    for tensor in external:
        info = {e.key: e.value for e in tensor.external_data}
        location = info.get("location", "")
        target = os.path.realpath(os.path.join(folder, location))
        if not location or os.path.isabs(location) or os.path.commonpath([folder, target]) != folder:
            raise RecognizerError(f"{path}: tensor {tensor.name!r} names external data {location!r}, outside the "
                                  "model's folder; occgen reads external data only from beside the model")
        try:
            if target not in files:
                files[target] = userfiles.read_bytes(target, "model")
            offset, length = int(info.get("offset", 0)), info.get("length")
            end = offset + int(length) if length is not None else None
            if offset < 0 or (end is not None and end < offset):
                raise ValueError(f"offset {offset} and length {length} name no bytes of it")
        except (OSError, ValueError, userfiles.UnsafeFile) as e:
            raise RecognizerError(f"{path}: cannot read external data {location!r} of tensor {tensor.name!r} "
                                  f"({first_line(e)})") from None
        data = files[target][offset:end]
        if length is not None and len(data) != int(length):
            raise RecognizerError(f"{path}: external data {location!r} of tensor {tensor.name!r} is shorter than "
                                  "the model says")
        tensor.raw_data = data
        del tensor.external_data[:]
        tensor.data_location = onnx.TensorProto.DEFAULT


def _prepare(model_bytes: bytes, path: str):
    """The model parsed and cleaned: (model, the input it is fed through, notes)."""
    onnx = _onnx()
    try:
        model = onnx.load_from_string(model_bytes)
    except Exception:  # noqa: BLE001 - a damaged folder still gets described; --verify says what is wrong
        raise RecognizerError(f"{path} is not an ONNX model (it does not parse as one)") from None
    graph = model.graph
    if not graph.node or not graph.output:
        raise RecognizerError(f"{path} is not an ONNX model with a graph to run (no nodes or no outputs)")
    _load_external_data(model, path)
    notes = []
    read = _names_read(graph)
    constants = {t.name for t in graph.initializer}
    unused = [i.name for i in graph.input if i.name not in read]
    # from IR version 4 on, an initializer need not be a graph input; listed as one, it is an
    # input that can be overridden, which keeps onnxruntime from folding it as a constant
    listed = [i.name for i in graph.input if i.name in read and i.name in constants] if model.ir_version >= 4 else []
    if unused or listed:
        keep = [i for i in graph.input if i.name in read and i.name not in listed]
        del graph.input[:]
        graph.input.extend(keep)
    if unused:
        notes.append(f"dropped {len(unused)} graph input(s) that no node reads ({', '.join(unused[:3])}"
                     + (", ..." if len(unused) > 3 else "") + ")")
    if listed:
        notes.append(f"{len(listed)} initializer(s) listed as graph inputs are treated as constants")
    feeds = [i for i in graph.input if i.name not in constants]
    if len(feeds) != 1:
        raise RecognizerError(f"{path} takes {len(feeds)} inputs ({', '.join(i.name for i in feeds) or 'none'}); "
                              "occgen feeds a face recognizer one image tensor")
    inp = feeds[0]
    kind = inp.type.WhichOneof("value")
    elem = inp.type.tensor_type.elem_type if kind == "tensor_type" else None
    if elem not in _FLOAT_INPUTS:
        what = onnx.TensorProto.DataType.Name(elem).lower() if elem else (kind or "untyped")
        raise RecognizerError(f"{path}: its input {inp.name!r} is {what}, not float; occgen feeds images as "
                              "float32, float16 or float64")
    dims = _dims(inp)
    if inp.type.tensor_type.HasField("shape") and (len(dims) != 4 or dims[1] not in (None, 3)):
        raise RecognizerError(f"{path}: its input {inp.name!r} has shape {_shape_words(inp)}, not (N, 3, H, W)")
    return model, inp, notes


def _symbolic_batch(model, fixed: int):
    """A copy of ``model`` whose input and outputs have a symbolic batch dimension instead of
    ``fixed``, and no recorded intermediate shapes (they would hold the old batch)."""
    onnx = _onnx()
    out = onnx.ModelProto()
    out.CopyFrom(model)
    constants = {t.name for t in out.graph.initializer}
    for value in [i for i in out.graph.input if i.name not in constants] + list(out.graph.output):
        dims = value.type.tensor_type.shape.dim
        if len(dims) and dims[0].HasField("dim_value") and dims[0].dim_value == fixed:
            dims[0].dim_param = _BATCH  # a oneof: clears dim_value
    del out.graph.value_info[:]
    return out


def _with_outputs(model, names: list[str]):
    """``model`` with ``names`` added to its graph outputs."""
    onnx = _onnx()
    from onnx import shape_inference

    try:
        inferred = shape_inference.infer_shapes(model)
        known = {v.name: v for v in list(inferred.graph.value_info) + list(inferred.graph.output)}
    except Exception:  # noqa: BLE001 - a damaged folder still gets described; --verify says what is wrong
        known = {}
    produced = {o for node in model.graph.node for o in node.output}
    for name in names:
        if name not in produced:
            raise RecognizerError(f"the ONNX model has no tensor named {name!r}")
        model.graph.output.append(known[name] if name in known else onnx.helper.make_empty_tensor_value_info(name))
    return model


class OnnxRecognizer(Recognizer):
    spec_argument = "PATH"

    def __init__(self, path: str, *, feature_output: str | tuple | list | None = None,
                 embedding_output: str | None = None, input_size: int | None = None, channels: str = "rgb",
                 mean: float | tuple = 127.5, std: float | tuple = 127.5, batch_size: int = 64,
                 threads: int | None = None, placement=None, name: str | None = None,
                 model_bytes: bytes | None = None):
        try:
            import onnxruntime as ort
        except ImportError:
            raise RecognizerError("the onnx recognizer needs onnxruntime: pip install 'occgen[onnx]'") from None
        ort.set_default_logger_severity(4)  # its own coloured lines stay off stderr: its errors reach the user as one
        if model_bytes is None and not os.path.exists(path):
            raise RecognizerError(f"no ONNX model at {path}")
        if channels not in ("rgb", "bgr"):
            raise RecognizerError(f"channels must be rgb or bgr, not {channels!r}")
        if model_bytes is None:
            model_bytes = userfiles.read_bytes(path, "model")
        self.path = path
        self.id = name or f"onnx:{os.path.basename(path)}:{hashlib.sha256(model_bytes).hexdigest()[:16]}"
        model, inp, self.notes = _prepare(model_bytes, path)
        self.input_name = inp.name
        self.input_dtype = _FLOAT_INPUTS[inp.type.tensor_type.elem_type]
        dims = _dims(inp) if len(_dims(inp)) == 4 else [None] * 4
        self.input_size = self._side(dims[2], dims[3], input_size)
        self.channels = channels
        self.mean = np.asarray(mean, np.float32).reshape(-1, 1, 1)
        self.std = np.asarray(std, np.float32).reshape(-1, 1, 1)
        self.batch_size = batch_size
        self.precision = "model"  # the graph runs in its own types; --precision does not apply
        if isinstance(feature_output, str):
            feature_output = (feature_output,)
        self.feature_outputs = tuple(feature_output or ())
        self.feature_output = self.feature_outputs[0] if self.feature_outputs else None

        self._providers = ["CPUExecutionProvider"]
        if placement is not None and placement.kind == "cuda":
            if "CUDAExecutionProvider" not in ort.get_available_providers():
                raise RecognizerError("this onnxruntime has no CUDA provider: install onnxruntime-gpu, "
                                      "or run with --device cpu")
            self._providers = [("CUDAExecutionProvider", {"device_id": int(placement.device.split(":")[1])})] \
                + self._providers
        self._options = ort.SessionOptions()
        if threads:
            self._options.intra_op_num_threads = threads
        self._options.log_severity_level = 4  # fatal only: its warnings are not the user's business, its errors are raised
        self.embedding_output = embedding_output or model.graph.output[0].name
        extra = [n for n in (self.embedding_output, *self.feature_outputs)
                 if n not in {o.name for o in model.graph.output}]
        fixed = dims[0]
        self.fixed_batch = None
        if fixed is not None:
            self.session = self._symbolic_session(model, fixed, extra)
            if self.session is None:
                self.fixed_batch = fixed
                self.notes.append(f"its batch dimension is fixed at {fixed} and cannot be made symbolic: "
                                  f"it runs {fixed} face(s) per call")
        if self.fixed_batch is not None or fixed is None:
            self.session = self._session(_with_outputs(model, extra) if extra else model)
        names = [self.embedding_output, *self.feature_outputs]
        probe = self._run(np.zeros((1, 112, 112, 3), np.uint8), names)
        if probe[0].ndim != 2:
            raise RecognizerError(f"{path}: its output {self.embedding_output!r} has shape {tuple(probe[0].shape)}, "
                                  "not (N, D); name the embedding tensor with embedding_output")
        self.embedding_size = int(probe[0].shape[1])
        self._map_shapes = {}
        for name, value in zip(self.feature_outputs, probe[1:]):
            if value.ndim != 4:
                raise RecognizerError(f"{path}: feature output {name!r} has shape {tuple(value.shape)}, "
                                      "not (N, C, H, W)")
            self._map_shapes[name] = tuple(int(s) for s in value.shape[1:])

    def _side(self, height: int | None, width: int | None, asked: int | None) -> int:
        if height is not None and width is not None:
            if height != width:
                raise RecognizerError(f"{self.path}: its input is {height}x{width}; occgen feeds square faces")
            if asked is not None and int(asked) != height:
                raise RecognizerError(f"{self.path}: its input is {height}x{width}, not the {asked}x{asked} asked "
                                      "for; leave the input size out to use the model's")
            return int(height)
        return int(asked or 112)

    def _session(self, model):
        import onnxruntime as ort

        try:
            return ort.InferenceSession(model.SerializeToString(), self._options, providers=self._providers)
        except Exception as e:  # noqa: BLE001 - a broken plug-in is listed, and refused when chosen
            raise RecognizerError(f"{self.path}: onnxruntime cannot load it ({first_line(e)})") from None

    def _symbolic_session(self, model, fixed: int, extra: list[str]):
        """A session over the model with its batch made symbolic, or None when the graph does not
        give each face of a batch of two what it gives that face alone."""
        candidate = _symbolic_batch(model, fixed)
        try:
            self.session = self._session(_with_outputs(candidate, list(extra)) if extra else candidate)
            names = [self.embedding_output, *self.feature_outputs]
            faces = np.stack([np.zeros((112, 112, 3), np.uint8),
                              np.broadcast_to(np.arange(112, dtype=np.uint8)[:, None, None] * 2, (112, 112, 3))])
            both = self._run(faces, names)
            alone = [self._run(faces[k:k + 1], names) for k in range(2)]
        except ModelTimeout:
            raise
        except RecognizerError:
            return None
        for k in range(2):
            for whole, single in zip(both, alone[k]):
                if whole.shape[0] != 2 or not np.allclose(whole[k:k + 1], single, rtol=1e-3,
                                                          atol=1e-4 * (1 + float(np.abs(single).max()))):
                    return None
        self.notes.append(f"its batch dimension, fixed at {fixed}, was made symbolic (checked: a batch of two "
                          "gives what each face gives alone)")
        return self.session

    def _run(self, faces: np.ndarray, names: list[str]) -> list[np.ndarray]:
        x = faces
        if self.input_size != x.shape[1]:
            x = np.stack([cv2.resize(f, (self.input_size, self.input_size), interpolation=cv2.INTER_LINEAR) for f in x])
        if self.channels == "bgr":
            x = x[..., ::-1]
        x = ((x.transpose(0, 3, 1, 2).astype(np.float32) - self.mean) / self.std).astype(self.input_dtype)
        try:
            if self.fixed_batch is None:
                out = self._bounded_run(names, {self.input_name: x})
            else:
                size, n = self.fixed_batch, len(x)
                padded = np.concatenate([x, np.zeros((-n % size, *x.shape[1:]), x.dtype)])
                parts = [self._bounded_run(names, {self.input_name: padded[i:i + size]})
                         for i in range(0, len(padded), size)]
                out = [np.concatenate([p[k] for p in parts])[:n] for k in range(len(names))]
        except RecognizerError:
            raise
        except Exception as e:  # noqa: BLE001 - a broken plug-in is listed, and refused when chosen
            raise RecognizerError(f"recognizer {self.id} failed on a batch of {len(x)} faces "
                                  f"({first_line(e)})") from None
        for name, value in zip(names, out):
            if np.ndim(value) == 0 or np.shape(value)[0] != len(x):
                raise RecognizerError(f"recognizer {self.id}: its output {name!r} has shape {tuple(np.shape(value))} "
                                      f"for a batch of {len(x)} faces; each face needs its own row")
        return out

    def _bounded_run(self, names: list[str], feeds: dict) -> list:
        """One call of the session within ``OCCGEN_MODEL_TIMEOUT`` (:mod:`occgen.core.stopping`): a timer,
        or a stop request, sets onnxruntime's ``terminate`` flag, which ends the run between two
        of its nodes (a ``Loop`` that never ends included), even while Python cannot interrupt it."""
        import onnxruntime as ort

        options = ort.RunOptions()
        limit = stopping.model_timeout()
        timed_out = threading.Event()

        def expire():
            timed_out.set()
            options.terminate = True

        timer = threading.Timer(limit, expire)
        timer.daemon = True
        remove = stopping.on_stop(lambda: setattr(options, "terminate", True))
        timer.start()
        try:
            return self.session.run(names, feeds, options)
        except Exception:
            if timed_out.is_set():
                raise ModelTimeout(f"{self.path}: one call of the model did not finish within {limit:g} s "
                                      "(OCCGEN_MODEL_TIMEOUT); it was stopped") from None
            raise
        finally:
            timer.cancel()
            remove()

    def map_names(self) -> list[str]:
        return list(self.feature_outputs)

    def map_shape(self, name: str) -> tuple[int, int, int]:
        self.check_map(name)
        return self._map_shapes[name]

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
            return (np.zeros((0, self.embedding_size), np.float32),
                    {n: np.zeros((0, *self._map_shapes[n]), np.float32) for n in maps})
        emb = np.concatenate([p[0] for p in parts]).astype(np.float32)
        return emb, {n: np.concatenate([p[k + 1] for p in parts]).astype(np.float32) for k, n in enumerate(maps)}
