"""The two networks of active perception, in plain PyTorch.

``APDC``
    the Active Perception Direction Classifier: two linear layers on the flattened frozen feature
    map of the recognizer, ending in one logit per move of its move set (:mod:`occgen.sim.moves`: five
    for the axis moves, nine for the diagonal).  The features are
    standardised with the training set's mean and standard deviation, kept in the module.
``MovementRegressor``
    (x_t, x_t+1) in, the ratio of the trial move to the needed move out, through a sigmoid (the
    paper's); or, ``signed``, two outputs: the ratio with a sign, negative when the way out is back
    along the trial's axis, and the probability that the trial's axis does not clear the face.  The
    backbone is a small CNN that trains on a CPU in seconds to minutes; any module mapping a
    (N, in_channels, S, S) tensor to (N, F) features can replace it (see :class:`MovementRegressor`).
"""

from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

from ..core.registry import Registry
from ..sim.moves import AXIS


class APDC(nn.Module):
    def __init__(self, in_features: int, hidden: int = 256, classes: int = len(AXIS), dropout: float = 0.5):
        super().__init__()
        self.register_buffer("mean", torch.zeros(in_features))
        self.register_buffer("std", torch.ones(in_features))
        self.fc1 = nn.Linear(in_features, hidden)
        self.drop = nn.Dropout(dropout)
        self.fc2 = nn.Linear(hidden, classes)

    def set_normalisation(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        self.mean.copy_(mean)
        self.std.copy_(torch.clamp(std, min=1e-4))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        x = (features.flatten(1) - self.mean) / self.std
        return self.fc2(self.drop(F.relu(self.fc1(x))))


def _conv_block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True),
                         nn.Conv2d(c_out, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True),
                         nn.MaxPool2d(2))


class SmallCNN(nn.Module):
    """Four conv blocks, halving the resolution each, then the flattened map: positions matter
    here (where the occluder sits against the face), so there is no global pooling."""

    def __init__(self, in_channels: int, size: int, width: int = 32):
        super().__init__()
        chans = [in_channels, width, width * 2, width * 4, width * 4]
        self.features = nn.Sequential(*[_conv_block(a, b) for a, b in zip(chans, chans[1:])])
        side = size // 16
        self.out_features = chans[-1] * side * side

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(x).flatten(1)


def _conv(c_in: int, c_out: int) -> list[nn.Module]:
    return [nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)]


class LeanCNN(nn.Module):
    """The MR's backbone before :class:`PatchCNN`: about a quarter of :class:`SmallCNN`'s
    arithmetic, at its accuracy (docs/PERFORMANCE.md).  The input is first folded into four times the channels at
    half the side (``PixelUnshuffle(2)``, which loses nothing: every pixel is still there, as a
    channel); then two 3x3 convolutions at that side, and one at each of the next two, each
    followed by batch norm and ReLU, with a 2x2 max pool after each side.  The flattened map keeps
    positions, as :class:`SmallCNN`'s does (``size / 16`` on a side)."""

    def __init__(self, in_channels: int, size: int, width: int = 16):
        super().__init__()
        first = width + width // 2
        self.features = nn.Sequential(nn.PixelUnshuffle(2),
                                      *_conv(4 * in_channels, first), *_conv(first, first), nn.MaxPool2d(2),
                                      *_conv(first, 2 * width), nn.MaxPool2d(2),
                                      *_conv(2 * width, 4 * width), nn.MaxPool2d(2))
        self.out_features = 4 * width * (size // 16) ** 2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(x).flatten(1)


class PatchCNN(nn.Module):
    """The MR's default backbone: about a third of :class:`LeanCNN`'s arithmetic, at its accuracy
    (docs/PERFORMANCE.md).  Each 2x2 patch of the input is folded into channels
    (``PixelUnshuffle(2)``, lossless) and mixed by a 1x1 convolution, a patch embedding; a 2x2
    max pool then brings the map to a quarter of the input's side, where two 3x3 convolutions
    run, and one more at an eighth, each followed by batch norm and ReLU, with a max pool after
    each side.  The flattened map keeps positions (``size / 16`` on a side), as the others do."""

    def __init__(self, in_channels: int, size: int, width: int = 16):
        super().__init__()
        first = width + width // 2
        self.features = nn.Sequential(nn.PixelUnshuffle(2),
                                      nn.Conv2d(4 * in_channels, first, 1, bias=False), nn.BatchNorm2d(first),
                                      nn.ReLU(inplace=True), nn.MaxPool2d(2),
                                      *_conv(first, 2 * width), *_conv(2 * width, 2 * width), nn.MaxPool2d(2),
                                      *_conv(2 * width, 4 * width), nn.MaxPool2d(2))
        self.out_features = 4 * width * (size // 16) ** 2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(x).flatten(1)


#: backbones of the MR by name: ``factory(in_channels, size, width)`` returns a module taking
#: (N, in_channels, size, size) with an ``out_features`` attribute.  An installed package adds
#: one through the ``occgen.backbones`` entry-point group, e.g. in its pyproject.toml:
#: [project.entry-points."occgen.backbones"] mynet = "mypackage.nets:MyNet"
BACKBONES = Registry("MR backbone", "occgen.backbones",
                     {"small_cnn": SmallCNN, "lean_cnn": LeanCNN, "patch_cnn": PatchCNN})


def register_backbone(name: str, factory: Callable[[int, int, int], nn.Module]) -> None:
    """Make ``name`` a backbone that ``occgen train mr --backbone NAME`` trains and any MR
    checkpoint that records it loads."""
    BACKBONES.register(name, factory)


def backbone_names() -> list[str]:
    """Every backbone available: the built-in ones, those registered, those installed packages add."""
    return BACKBONES.names()


def make_backbone(name: str, in_channels: int, size: int, width: int) -> nn.Module:
    """The backbone ``name`` (see :func:`backbone_names`); :class:`~occgen.core.errors.InputError` naming
    the ones there are."""
    return BACKBONES.get(name)(in_channels, size, width)


class MovementRegressor(nn.Module):
    """Ratio from a pair of views.

    The input is x_t, x_t+1 and their difference (9 channels, scaled to about -1..1), resized to
    ``size``, plus two channels of pixel coordinates, since the face sits at a fixed place in the
    aligned crop.  ``backbone`` is a registered backbone's name (:func:`register_backbone`) or a
    module taking (N, 11, size, size) with an ``out_features`` attribute; a checkpoint records
    which (those from before backbones had names are ``small_cnn``).

    ``signed`` (a trial that tells, beyond the paper): the output is (N, 2), column 0 the signed
    ratio in (-1, 1) (tanh), column 1 the probability that the way out is on another axis than the
    trial's (sigmoid); :meth:`logits` gives both before their activations, for training.
    """

    in_channels = 11

    def __init__(self, size: int = 64, width: int = 32, backbone: nn.Module | str = "patch_cnn",
                 signed: bool = False):
        super().__init__()
        self.size, self.signed = size, bool(signed)
        self.backbone = make_backbone(backbone, self.in_channels, size, width) if isinstance(backbone, str) else backbone
        self.head = nn.Sequential(nn.Dropout(0.3), nn.Linear(self.backbone.out_features, 128), nn.ReLU(inplace=True),
                                  nn.Linear(128, 2 if self.signed else 1))
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, size), torch.linspace(-1, 1, size), indexing="ij")
        self.register_buffer("coords", torch.stack([xs, ys])[None])

    def inputs(self, x_t: torch.Tensor, x_next: torch.Tensor) -> torch.Tensor:
        """The network input from two uint8 batches (N, H, W, 3)."""
        a = x_t.permute(0, 3, 1, 2).float() / 127.5 - 1
        b = x_next.permute(0, 3, 1, 2).float() / 127.5 - 1
        if a.shape[-1] != self.size:
            a = F.interpolate(a, size=(self.size, self.size), mode="bilinear", align_corners=False, antialias=True)
            b = F.interpolate(b, size=(self.size, self.size), mode="bilinear", align_corners=False, antialias=True)
        return torch.cat([a, b, b - a, self.coords.expand(a.shape[0], -1, -1, -1)], 1)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """The head's outputs before their activations, (N, 1) or, signed, (N, 2)."""
        return self.head(self.backbone(x))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The ratio in (0, 1), (N,), for prepared inputs (see :meth:`inputs`); signed, (N, 2): the
        signed ratio in (-1, 1) and the probability that the trial's axis does not clear."""
        out = self.logits(x)
        if self.signed:
            return torch.stack([torch.tanh(out[:, 0]), torch.sigmoid(out[:, 1])], 1)
        return torch.sigmoid(out).squeeze(1)

    def predict(self, x_t: torch.Tensor, x_next: torch.Tensor) -> torch.Tensor:
        return self(self.inputs(x_t, x_next))
