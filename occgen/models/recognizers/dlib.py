"""The ``dlib`` recognizer: dlib's face-recognition ResNet (128-D, 99.38% on LFW) as a PyTorch
module, fed from the canonical 112 crop through one fixed similarity warp to dlib's 150x150 chip.

Landmarks are never re-detected per image: under occlusion they fail, and that would blur the
very effect being measured.  The warp was fitted once by ``scripts/fit_dlib_chip.py`` from the
sample photos: for each photo it maps dlib's own chip (5-point model, padding 0.25) into the
112 crop, and one least-squares similarity serves all photos.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from ...inputs.faces.align import model_path
from ..device import Placement
from . import Recognizer
from .chip import CHIP_FROM_CROP, crop_to_chip  # noqa: F401 - their old home
from .dlib_resnet import MAP_NAMES, MODEL_FILE, DlibResNet, map_shapes, read_dat


@lru_cache(maxsize=1)
def _weights():
    return read_dat(model_path(MODEL_FILE))


@lru_cache(maxsize=4)
def _network(device: str = "cpu", channels_last: bool = False, compiled: bool = False):
    """The network on ``device``; channels-last (NHWC) for the bf16 path, where oneDNN's bfloat16
    kernels want it (3.4x the speed of the same arithmetic in NCHW here); with ``compiled``,
    through ``torch.compile`` (its kernels are built on the first batch of each process)."""
    import torch

    net = DlibResNet(_weights()).eval().to(device)
    net = net.to(memory_format=torch.channels_last) if channels_last else net
    return torch.compile(net, dynamic=False) if compiled else net


class DlibRecognizer(Recognizer):
    """``placement`` (:func:`occgen.models.device.resolve`) says where and in what precision the network
    runs; by default the CPU in float32, whose descriptors match dlib's own to about 1e-6 L2."""

    id = "dlib:resnet_v1"
    embedding_size = 128

    def __init__(self, batch_size: int = 64, placement=None, compiled: bool = False):
        self.batch_size = batch_size
        self.placement = placement or Placement("cpu", "fp32")
        self.precision = self.placement.precision
        self.compiled = compiled
        self.net = _network(self.placement.device, self.placement.precision != "fp32", compiled)
        self.chip_size = _weights().chip_size

    def map_names(self) -> list[str]:
        return list(MAP_NAMES)

    def map_shape(self, name: str) -> tuple[int, int, int]:
        return map_shapes(self.chip_size)[self.check_map(name)]

    def default_map(self) -> str:
        return "level3"

    def chips(self, chips: np.ndarray, maps: tuple[str, ...] = ()) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Run the network on dlib chips (N, 150, 150, 3) uint8 RGB."""
        import torch

        for name in maps:
            self.check_map(name)
        embs, out = [], {name: [] for name in maps}
        device, cuda = self.placement.torch_device(), self.placement.kind == "cuda"
        with torch.inference_mode(), self.placement.autocast():
            for start in range(0, len(chips), self.batch_size):
                x = torch.from_numpy(np.ascontiguousarray(chips[start:start + self.batch_size]))
                n = len(x)
                if self.compiled and n < self.batch_size:  # one shape, compiled once
                    x = torch.cat([x, x.new_zeros((self.batch_size - n, *x.shape[1:]))])
                if cuda:  # uint8 crosses the bus, a quarter of float32
                    x = x.pin_memory().to(device, non_blocking=True)
                x = x.permute(0, 3, 1, 2).float()  # NHWC in memory: channels-last already
                emb, feats = self.net(x, maps=bool(maps))
                embs.append(emb[:n].float().cpu().numpy())
                for name in maps:
                    out[name].append(feats[name][:n].float().contiguous().cpu().numpy())
        if not embs:
            shapes = map_shapes(self.chip_size)
            return (np.zeros((0, 128), np.float32), {n: np.zeros((0, *shapes[n]), np.float32) for n in maps})
        return np.concatenate(embs), {n: np.concatenate(v) for n, v in out.items()}

    def __call__(self, faces: np.ndarray, maps: tuple[str, ...] = ()) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        faces = np.asarray(faces)
        if faces.ndim != 4 or faces.shape[1:] != (112, 112, 3):
            raise ValueError(f"expected aligned faces (N, 112, 112, 3), got {faces.shape}")
        return self.chips(crop_to_chip(faces, self.chip_size), maps)
