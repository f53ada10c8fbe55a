"""Inference with a frozen APDC, for the data path: the trial directions of ``render --apdc``.

It reads checkpoints through :mod:`occgen.models.checkpoints` and needs nothing of the training code.

The paper trains the movement regressor on trial moves in the direction the frozen direction
classifier picks, wrong picks included, since that is what the regressor meets when it is used.
:class:`ApdcDirections` gives the APDC's pick for a batch of scenes: from the feature maps of a
``features`` folder (``occgen embed`` of the scenes, or of pairs made from them), or from the
recognizer the checkpoint names, run on each scene's x_t in the stage.
"""

from __future__ import annotations

import numpy as np

from .. import formats
from ..core import imageio
from ..core.errors import InputError
from . import recognizers
from .checkpoints import load_apdc
from .device import resolve
from .recognizers import feature_info


class ApdcDirections:
    """The frozen APDC of ``checkpoint``, loaded on first use (in each worker)."""

    def __init__(self, checkpoint: str, features: str | None = None):
        self.checkpoint, self.features = checkpoint, features
        self._model = self._rec = self._ck = None
        self._maps: dict[int, dict[int, np.ndarray]] = {}

    def __getstate__(self):  # a worker loads its own copy
        return {"checkpoint": self.checkpoint, "features": self.features, "_model": None, "_rec": None,
                "_ck": None, "_maps": {}}

    def check(self) -> dict:
        """Load the checkpoint; check that a features folder fits it.  Returns the checkpoint."""
        self._model, self._ck = load_apdc(self.checkpoint)
        if self.features is not None:
            info = feature_info(self.features)
            if info["recognizer_id"] != self._ck["recognizer_id"] or info["feature_map"] != self._ck["feature_map"]:
                raise InputError(f"{self.features} holds {info['recognizer_id']} map {info['feature_map']}; "
                                 f"{self.checkpoint} reads {self._ck['recognizer_id']} map {self._ck['feature_map']}")
        return self._ck

    def _features_of(self, shard: int) -> dict[int, np.ndarray]:
        """sample_id -> flattened map of the features folder's shard ``shard`` (made from the same
        scenes shard, as embed keeps shard i of its input as shard i)."""
        if shard not in self._maps:
            self._maps = {}  # one shard at a time
            e = formats.shard_entries(self.features)[shard]
            table = formats.open_shard(e["path"], e["sha256"]).read(columns=["sample_id", "feature_map"])
            ids = table.column("sample_id").to_pylist()
            maps = table.column("feature_map").to_pylist()
            self._maps[shard] = {int(i): np.asarray(m, np.float32) for i, m in zip(ids, maps)}
        return self._maps[shard]

    @property
    def classes(self) -> tuple[str, ...]:
        """The moves the APDC picks among (its checkpoint's class names)."""
        if self._ck is None:
            self.check()
        return tuple(self._ck["class_names"])

    def __call__(self, shard: int, rows: list[dict]) -> np.ndarray:
        """The APDC's direction (a label of its move set) for each of ``rows`` (scene rows with ``sample_id`` and
        ``image``)."""
        import torch

        if self._model is None:
            self.check()
            torch.set_num_threads(1)
        if not rows:
            return np.zeros(0, np.int64)
        if self.features is not None:
            known = self._features_of(shard)
            missing = [r["sample_id"] for r in rows if int(r["sample_id"]) not in known]
            if missing:
                raise InputError(f"{self.features} has no features for sample {missing[0]} of scenes shard {shard}: "
                                 "embed the scenes (or pairs made from them) this render reads")
            flat = np.stack([known[int(r["sample_id"])] for r in rows])
        else:
            if self._rec is None:
                # the arithmetic the APDC's training features were made in ("model": an ONNX graph, which
                # runs in its own types whatever is asked)
                precision = self._ck.get("recognizer_precision", "fp32")
                # with the options it was fed with (an ONNX model's feature output, input size, ...)
                self._rec = recognizers.load(self._ck["recognizer"],
                                             placement=resolve("cpu", precision if precision in ("fp32", "bf16")
                                                               else "fp32"),
                                             **(self._ck.get("recognizer_options") or {}))
            images = np.stack([imageio.decode_rgb(r["image"]["bytes"]) for r in rows])
            name = self._ck["feature_map"]
            _, maps = self._rec(images, (name,))
            flat = maps[name].reshape(len(rows), -1).astype(np.float32)
        with torch.no_grad():
            return self._model(torch.from_numpy(flat)).argmax(1).numpy().astype(np.int64)
