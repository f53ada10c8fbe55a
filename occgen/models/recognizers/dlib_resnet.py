"""dlib's pretrained face-recognition ResNet as a plain PyTorch module.

The weights come from ``dlib_face_recognition_resnet_model_v1.dat`` (shipped by the
``face_recognition_models`` package), read with a small parser of dlib's serialisation format:

- an integer is one control byte (low 7 bits: how many bytes follow; bit 7: negative), then those
  bytes little-endian;
- a string is an integer length and its bytes; a float is two integers m, e meaning m * 2^e;
- a tensor is an integer version (2), four integer dimensions, then raw little-endian float32.

Layers are stored bottom-up (input first).  The network is dlib's ``dnn_face_recognition_ex``:
a 7x7/2 convolution and a 3x3/2 max pool (both unpadded), then residual blocks of
conv-affine-relu-conv-affine plus a shortcut and a relu, in five levels of 32, 64, 128, 256 and
256 filters; the first block of each level after the first halves the resolution with an
unpadded stride-2 convolution and takes a 2x2/2 average pool of its input as the shortcut.
Where the two tensors of a residual sum differ in shape, the smaller is zero-padded at the
top-left (dlib's ``add_prev``).  A global average pool and a 128-output linear layer give the
descriptor.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ...core import userfiles

MODEL_FILE = "dlib_face_recognition_resnet_model_v1.dat"
# (filters, blocks, first block halves the resolution) per level, input side first.
LEVELS = [(32, 3, False), (64, 4, True), (128, 3, True), (256, 3, True), (256, 1, True)]
MAP_NAMES = ["level1", "level2", "level3", "level4", "level5"]
LAYER_NAMES = [b"input_rgb_image_sized", b"con_4", b"affine_", b"relu_", b"max_pool_2",
               b"avg_pool_2", b"add_prev_", b"fc_2"]
_LAYER_MARK = re.compile(b"|".join(re.escape(bytes([1, len(n)]) + n) for n in LAYER_NAMES))


class DatFormatError(ValueError):
    """The file is not a dlib face-recognition network of the expected shape."""


class _Reader:
    def __init__(self, data: bytes):
        self.data = data
        self.pos = 0
        self.marks = [(m.start(), m.group()[2:]) for m in _LAYER_MARK.finditer(data)]
        self.next_mark = 0

    def byte(self) -> int:
        if self.pos >= len(self.data):
            raise DatFormatError("unexpected end of file")
        b = self.data[self.pos]
        self.pos += 1
        return b

    def integer(self) -> int:
        control = self.byte()
        n = control & 0x7F
        if n > 8:
            raise DatFormatError(f"bad integer control byte {control:#x} at offset {self.pos - 1}")
        raw = self.data[self.pos:self.pos + n]
        if len(raw) < n:
            raise DatFormatError("unexpected end of file")
        self.pos += n
        value = int.from_bytes(raw, "little")
        return -value if control & 0x80 else value

    def real(self) -> float:
        mantissa = self.integer()
        exponent = self.integer()
        return float(mantissa) * 2.0 ** exponent

    def tensor(self) -> np.ndarray:
        version = self.integer()
        if version != 2:
            raise DatFormatError(f"tensor version {version} at offset {self.pos}, expected 2")
        dims = [self.integer() for _ in range(4)]
        count = int(np.prod(dims))
        end = self.pos + 4 * count
        if end > len(self.data):
            raise DatFormatError("tensor runs past the end of the file")
        values = np.frombuffer(self.data, "<f4", count, self.pos).copy()
        self.pos = end
        return values.reshape(dims)

    def next_layer(self) -> bytes | None:
        """Skip to the next layer-name string; None at the end of the file."""
        while self.next_mark < len(self.marks) and self.marks[self.next_mark][0] < self.pos:
            self.next_mark += 1
        if self.next_mark == len(self.marks):
            return None
        at, name = self.marks[self.next_mark]
        self.pos = at + 2 + len(name)
        return name


@dataclass
class DlibWeights:
    mean_rgb: tuple[float, float, float]
    chip_size: int
    convs: list[dict] = field(default_factory=list)     # weight (out,in,kh,kw), bias, stride, pad
    affines: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    fc: np.ndarray | None = None                        # (outputs, inputs)
    sequence: list[str] = field(default_factory=list)


def read_dat(path: str) -> DlibWeights:
    """Parse the network file into its layers' parameters, in input-to-output order."""
    r = _Reader(userfiles.read_bytes(path, "model"))
    weights = None
    while (name := r.next_layer()) is not None:
        kind = name.decode()
        if name == b"input_rgb_image_sized":
            mean = (r.real(), r.real(), r.real())
            rows, cols = r.integer(), r.integer()
            if rows != cols:
                raise DatFormatError(f"input chip {rows}x{cols} is not square")
            weights = DlibWeights(mean, rows)
        elif weights is None:
            raise DatFormatError(f"{kind} before the input layer: not a dlib network file")
        elif name == b"con_4":
            params = r.tensor().ravel()
            filters, kh, kw, sy, sx, py, px = (r.integer() for _ in range(7))
            n_in = (params.size - filters) // (filters * kh * kw)
            if n_in * filters * kh * kw + filters != params.size:
                raise DatFormatError(f"con_4 with {params.size} parameters does not fit {filters}x{kh}x{kw}")
            w = params[:-filters].reshape(filters, n_in, kh, kw)
            weights.convs.append(dict(weight=w, bias=params[-filters:], stride=(sy, sx), pad=(py, px)))
        elif name == b"affine_":
            params = r.tensor().ravel()
            c = params.size // 2
            weights.affines.append((params[:c], params[c:]))
        elif name in (b"max_pool_2", b"avg_pool_2"):
            kind = f"{kind}:{r.integer()}x{r.integer()}/{r.integer()}x{r.integer()}+{r.integer()}x{r.integer()}"
        elif name == b"fc_2":
            outputs, inputs = r.integer(), r.integer()
            params = r.tensor().ravel()
            if params.size < outputs * inputs:
                raise DatFormatError(f"fc_2 has {params.size} parameters for {inputs}x{outputs}")
            weights.fc = params[:outputs * inputs].reshape(inputs, outputs).T.copy()
        weights.sequence.append(kind)
    if weights is None or weights.fc is None:
        raise DatFormatError(f"{path}: no input or fc layer found; not a dlib network file")
    found = [k.split(":")[0] for k in weights.sequence]
    if found != expected_sequence():
        raise DatFormatError(f"{path}: its layers do not form dlib's face-recognition ResNet "
                             f"({len(weights.convs)} convolutions, {len(found)} layers)")
    return weights


def expected_sequence() -> list[str]:
    """The layer names of the network, input first, as the file stores them."""
    seq = ["input_rgb_image_sized", "con_4", "affine_", "relu_", "max_pool_2"]
    for _, n, down in LEVELS:
        for j in range(n):
            seq += ["con_4", "affine_", "relu_", "con_4", "affine_"]
            seq += ["avg_pool_2"] if down and j == 0 else []
            seq += ["add_prev_", "relu_"]
    return seq + ["avg_pool_2", "fc_2"]


def _add_prev(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """dlib's add_prev: sum of two tensors, the smaller zero-padded at the top-left."""
    if a.shape == b.shape:
        return a.add_(b)  # a is a fresh convolution output: adding in place saves a pass over memory
    shape = [max(x, y) for x, y in zip(a.shape, b.shape)]
    out = a.new_zeros(shape)
    out[:, :a.shape[1], :a.shape[2], :a.shape[3]] += a
    out[:, :b.shape[1], :b.shape[2], :b.shape[3]] += b
    return out


class _ConvAffine(nn.Module):
    """A convolution followed by dlib's affine layer, folded into one convolution."""

    def __init__(self, conv: dict, affine: tuple[np.ndarray, np.ndarray]):
        super().__init__()
        gamma, beta = (torch.from_numpy(a.astype(np.float32)) for a in affine)
        w = torch.from_numpy(conv["weight"].astype(np.float32)) * gamma[:, None, None, None]
        b = torch.from_numpy(conv["bias"].astype(np.float32)) * gamma + beta
        self.weight = nn.Parameter(w, requires_grad=False)
        self.bias = nn.Parameter(b, requires_grad=False)
        self.stride = tuple(conv["stride"])
        self.padding = tuple(conv["pad"])

    def forward(self, x):
        return F.conv2d(x, self.weight, self.bias, self.stride, self.padding)


class _Block(nn.Module):
    def __init__(self, first: _ConvAffine, second: _ConvAffine, down: bool):
        super().__init__()
        self.first, self.second, self.down = first, second, down

    def forward(self, x):
        y = self.second(F.relu(self.first(x), inplace=True))
        shortcut = F.avg_pool2d(x, 2, 2) if self.down else x
        return F.relu(_add_prev(y, shortcut), inplace=True)


class DlibResNet(nn.Module):
    """The network: ``forward`` takes (N, 3, 150, 150) RGB floats in 0..255 and returns
    (descriptor (N, 128), {map name: (N, C, H, W)})."""

    def __init__(self, weights: DlibWeights):
        super().__init__()
        self.chip_size = weights.chip_size
        self.register_buffer("mean", torch.tensor(weights.mean_rgb, dtype=torch.float32).view(1, 3, 1, 1))
        pairs = [_ConvAffine(c, a) for c, a in zip(weights.convs, weights.affines)]
        self.stem = pairs[0]
        levels, k = [], 1
        for _, n, down in LEVELS:
            blocks = []
            for j in range(n):
                blocks.append(_Block(pairs[k], pairs[k + 1], down and j == 0))
                k += 2
            levels.append(nn.Sequential(*blocks))
        self.levels = nn.ModuleList(levels)
        self.fc = nn.Parameter(torch.from_numpy(weights.fc.astype(np.float32)), requires_grad=False)

    def forward(self, rgb: torch.Tensor, maps: bool = True):
        x = (rgb - self.mean) / 256.0
        x = F.max_pool2d(F.relu(self.stem(x), inplace=True), 3, 2)
        out = {}
        for name, level in zip(MAP_NAMES, self.levels):
            x = level(x)
            if maps:
                out[name] = x
        descriptor = x.mean(dim=(2, 3)) @ self.fc.T
        return descriptor, out


def map_shapes(chip_size: int = 150) -> dict[str, tuple[int, int, int]]:
    """(C, H, W) of each named map for a chip of ``chip_size``."""
    side = (chip_size - 7) // 2 + 1
    side = (side - 3) // 2 + 1
    shapes = {}
    for name, (filters, _, down) in zip(MAP_NAMES, LEVELS):
        if down:
            side = max((side - 3) // 2 + 1, (side - 2) // 2 + 1)
        shapes[name] = (filters, side, side)
    return shapes
