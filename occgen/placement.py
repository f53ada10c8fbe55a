"""Placement: where an object goes to reach a target occlusion of the face region or of the whole
crop (``ComposeConfig.occlusion_of``: only what the fraction is counted over differs).

An occluder comes from one side of the image (the label is the move that clears it: from the left
-> move right, and so on).  Its extent across the direction of approach is drawn relative to the
face region's extent on that axis, and its offset across that axis is drawn too.  Then it slides
in from its side: the overlap with the face region at every whole-pixel position is computed at
once (one matrix product of the binary alpha with the region), and the position whose occlusion
is nearest the target is taken, before the peak and while the occluder's centre is still on its
own side of the face region's centre.  When the object cannot reach the target within
``tolerance`` it is enlarged (``rescales``), then replaced (``redraws``).

``compose`` places the objects of training scenes with it, and the evaluation its probes'.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from . import camera, template

if TYPE_CHECKING:
    from .compose import ComposeConfig


def _across_position(side: str, h: int, w: int, across_offset: float) -> int:
    """The occluder's fixed coordinate across its approach: centred on the face region, then offset."""
    rx0, ry0, rx1, ry1 = template.face_region_box()
    if side in ("left", "right"):
        return int(round((ry0 + ry1) / 2 + across_offset - h / 2))
    return int(round((rx0 + rx1) / 2 + across_offset - w / 2))


def across_extent(side: str) -> int:
    """The face region's extent across the approach from ``side``."""
    rx0, ry0, rx1, ry1 = template.face_region_box()
    return ry1 - ry0 if side in ("left", "right") else rx1 - rx0


def slide_positions(binary: np.ndarray, side: str, fixed: int, of: str = "region") -> tuple[np.ndarray, np.ndarray]:
    """Whole-pixel positions along the approach axis, in approach order, and the overlap at each
    with the pixels occlusion ``of`` counts (the face region, or the whole crop)."""
    region = template.measured_area(of)
    H, W = region.shape
    h, w = binary.shape
    if side == "left":
        pos = np.arange(-w, W + 1)
    elif side == "right":
        pos = np.arange(W, -w - 1, -1)
    elif side == "top":
        pos = np.arange(-h, H + 1)
    else:
        pos = np.arange(H, -h - 1, -1)
    axis = "x" if side in ("left", "right") else "y"
    return pos, camera.overlaps_along(binary, region, fixed, pos, axis)


def place(occluder: np.ndarray, side: str, across_offset: float, target: float, tolerance: float,
          of: str = "region") -> tuple[int, int, float] | None:
    """Slide ``occluder`` in from ``side`` to the position whose occlusion (``of`` the face region
    or the image) is nearest ``target``.

    Returns ``(x, y, occlusion)`` or None when no position comes within ``tolerance``.
    """
    binary = (occluder[..., 3] >= 128).astype(np.uint8)
    h, w = binary.shape
    rx0, ry0, rx1, ry1 = template.face_region_box()
    fixed = _across_position(side, h, w, across_offset)
    pos, counts = slide_positions(binary, side, fixed, of)
    occ = counts / template.measured_pixels(of)
    # the occluder's centre stays on its own side of the face region's centre, so the label is
    # the unambiguous, shorter way out
    centre = {"left": pos + w / 2 <= (rx0 + rx1) / 2, "right": pos + w / 2 >= (rx0 + rx1) / 2,
              "top": pos + h / 2 <= (ry0 + ry1) / 2, "bottom": pos + h / 2 >= (ry0 + ry1) / 2}[side]
    allowed = np.flatnonzero(centre)
    if not len(allowed):
        return None
    last = min(int(np.argmax(occ)), int(allowed[-1]))
    miss = np.abs(occ[:last + 1] - target)
    if of != "region":  # a share of the crop can be met beside the face: the face must be covered too
        miss[slide_positions(binary, side, fixed)[1][:last + 1] == 0] = np.inf
    best = int(np.argmin(miss))
    if abs(occ[best] - target) > tolerance:
        return None
    p = int(pos[best])
    x, y = (p, fixed) if side in ("left", "right") else (fixed, p)
    return x, y, float(occ[best])


def place_beside(occluder: np.ndarray, side: str, across_offset: float, margin: int) -> tuple[int, int] | None:
    """A position ``margin`` pixels short of touching the face region, coming from ``side``."""
    binary = (occluder[..., 3] >= 128).astype(np.uint8)
    fixed = _across_position(side, *binary.shape, across_offset)
    pos, counts = slide_positions(binary, side, fixed)
    touching = np.flatnonzero(counts)
    if not len(touching):
        return None
    i = max(0, int(touching[0]) - margin)
    if counts[: i + 1].any():
        return None
    p = int(pos[i])
    return (p, fixed) if side in ("left", "right") else (fixed, p)


def sized_occluder(obj: np.ndarray, side: str, factor: float, soften: float) -> np.ndarray:
    """The occluder, ``factor`` times the face region's extent across its approach."""
    h, w = obj.shape[:2]
    s = factor * across_extent(side) / (h if side in ("left", "right") else w)
    nw, nh = max(2, int(round(w * s))), max(2, int(round(h * s)))
    return camera.make_occluder(obj, nw, nh, soften)


@dataclass
class Occlusion:
    """An object placed to reach a target occlusion (``occluder`` None when none could)."""

    object_index: int
    occluder: np.ndarray | None
    x: int
    y: int
    scale: float
    rescales: int
    redraws: int


def occlude(rng: np.random.Generator, cfg: ComposeConfig, side: str, target: float, n_objects: int,
            get_object) -> Occlusion:
    """Draw an object (``get_object(j)`` gives object j's RGBA), its scale and its offset across the
    approach, and slide it in from ``side`` until the face region (or, with ``cfg.occlusion_of``
    ``image``, the whole crop) is ``target`` occluded.

    An object that cannot reach the target is enlarged (up to ``cfg.max_rescales`` times by 1.25),
    then another is drawn (up to ``cfg.max_redraws`` times).
    """
    rescales = redraws = 0
    for _ in range(cfg.max_redraws + 1):
        j = int(rng.integers(n_objects))
        obj = get_object(j)
        factor = float(rng.uniform(*cfg.scale))
        offset = float(rng.uniform(-cfg.across, cfg.across)) * across_extent(side)
        for _ in range(cfg.max_rescales + 1):
            occluder = sized_occluder(obj, side, factor, cfg.soften)
            placed = place(occluder, side, offset, target, cfg.tolerance, cfg.occlusion_of)
            if placed is not None:
                return Occlusion(j, occluder, placed[0], placed[1], factor, rescales, redraws)
            factor *= 1.25
            rescales += 1
        redraws += 1
    return Occlusion(-1, None, 0, 0, 0.0, rescales, redraws)


