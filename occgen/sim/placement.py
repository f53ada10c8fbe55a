"""Placement: where one object goes to reach a target occlusion of the face region or of the
whole crop (``occlusion_of``: only what the fraction is counted over differs).

An occluder comes from one side of the image: an edge (left, right, top, bottom) or, for the
diagonal moves, a corner (top-left, ...).  The label is the move that clears it (from the left ->
move right, from the top-left -> move down-right; :mod:`occgen.sim.moves`).  Its extent across the
direction of approach is drawn relative to the face region's extent across it, and its offset
across it is drawn too.  Then it slides in along its approach: the overlap with the measured
pixels at every whole-pixel position is computed at once (an edge: one matrix product of the
binary alpha with the region; a corner: one cross-correlation of the two), and the position whose
occlusion is nearest the target is taken, before the peak and while the occluder's centre is
still on its own side of the face region's centre.

Pixels that earlier occluders of the same scene already cover (``covered``) count as occluded
and are not counted again: the occlusion is the union's.

:mod:`occgen.sim.scene` draws the objects, scales and offsets, and redraws; this module only
places one object.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from . import camera, moves, template

EDGES = ("left", "right", "top", "bottom")


def approach(side: str) -> tuple[int, int]:
    """The whole-pixel step of an occluder sliding in from ``side`` (the opposite of the way the
    move that clears it slides it out)."""
    for m in moves.ALL.occluding:
        if m.side == side:
            sx, sy = m.pixel_step
            return -sx, -sy
    raise ValueError(f"no occluder comes from {side!r}")


def _centre() -> tuple[float, float]:
    rx0, ry0, rx1, ry1 = template.face_region_box()
    return (rx0 + rx1) / 2, (ry0 + ry1) / 2


def _across_position(side: str, h: int, w: int, across_offset: float) -> int:
    """An edge occluder's fixed coordinate across its approach: centred on the face region, then offset."""
    cx, cy = _centre()
    if side in ("left", "right"):
        return int(round(cy + across_offset - h / 2))
    return int(round(cx + across_offset - w / 2))


def across_extent(side: str) -> int | float:
    """The face region's extent across the approach from ``side`` (a corner: its extent along the
    other diagonal)."""
    rx0, ry0, rx1, ry1 = template.face_region_box()
    if side in ("left", "right"):
        return ry1 - ry0
    if side in ("top", "bottom"):
        return rx1 - rx0
    return (rx1 - rx0 + ry1 - ry0) / math.sqrt(2)


def occluder_across(side: str, h: int, w: int) -> float:
    """An ``h`` x ``w`` occluder's extent across the approach from ``side``."""
    if side in ("left", "right"):
        return h
    if side in ("top", "bottom"):
        return w
    return (w + h) / math.sqrt(2)


def _area(of: str, covered: np.ndarray | None) -> np.ndarray:
    area = template.measured_area(of)
    return area if covered is None else (area.astype(bool) & ~covered).astype(np.uint8)


def _correlate(binary: np.ndarray, area: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Overlap counts of ``binary`` with ``area`` with its top-left at each (xs, ys): read from one
    cross-correlation over every position where the two can meet."""
    h, w = binary.shape
    H, W = area.shape
    padded = cv2.copyMakeBorder(area.astype(np.float32), h, h, w, w, cv2.BORDER_CONSTANT, value=0)
    table = np.rint(cv2.matchTemplate(padded, binary.astype(np.float32), cv2.TM_CCORR)).astype(np.int64)
    i, j = ys + h, xs + w  # table[i, j]: top-left at (j - w, i - h)
    ok = (i >= 0) & (i < table.shape[0]) & (j >= 0) & (j < table.shape[1])
    return np.where(ok, table[np.clip(i, 0, table.shape[0] - 1), np.clip(j, 0, table.shape[1] - 1)], 0)


def slide(binary: np.ndarray, side: str, across_offset: float, of: str = "region",
          covered: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The whole-pixel positions (xs, ys) of the occluder's top-left along its approach from
    ``side``, in approach order, and the overlap at each with the pixels occlusion ``of`` counts
    (less those ``covered`` already)."""
    area = _area(of, covered)
    H, W = area.shape
    h, w = binary.shape
    if side in EDGES:
        fixed = _across_position(side, h, w, across_offset)
        pos = {"left": np.arange(-w, W + 1), "right": np.arange(W, -w - 1, -1),
               "top": np.arange(-h, H + 1), "bottom": np.arange(H, -h - 1, -1)}[side]
        axis = "x" if side in ("left", "right") else "y"
        if of == "image" and covered is None:  # every pixel of the crop counts
            counts = camera.overlaps_with_crop(binary, area.shape, fixed, pos, axis)
        else:
            counts = camera.overlaps_along(binary, area, fixed, pos, axis)
        xs, ys = (pos, np.full_like(pos, fixed)) if axis == "x" else (np.full_like(pos, fixed), pos)
        return xs, ys, counts
    ax, ay = approach(side)
    cx, cy = _centre()
    # the line of the occluder's centre: through the region's centre, offset across the approach
    px, py = -ay / math.sqrt(2), ax / math.sqrt(2)
    x0, y0 = int(round(cx + across_offset * px - w / 2)), int(round(cy + across_offset * py - h / 2))
    reach = max(H, W) + max(h, w) + 1
    k = np.arange(-reach, reach + 1)
    xs, ys = x0 + k * ax, y0 + k * ay
    return xs, ys, _correlate(binary, area, xs, ys)


def place(occluder: np.ndarray, side: str, across_offset: float, target: float, tolerance: float,
          of: str = "region", covered: np.ndarray | None = None) -> tuple[int, int, float] | None:
    """Slide ``occluder`` in from ``side`` to the position whose occlusion (``of`` the face region
    or the image, with what ``covered`` holds counted as occluded) is nearest ``target``.

    Returns ``(x, y, occlusion)`` or None when no position comes within ``tolerance``.
    """
    binary = (occluder[..., 3] >= 128).astype(np.uint8)
    h, w = binary.shape
    xs, ys, counts = slide(binary, side, across_offset, of, covered)
    already = 0 if covered is None else int(np.count_nonzero(covered & template.measured_area(of).astype(bool)))
    occ = (counts + already) / template.measured_pixels(of)
    # the occluder's centre stays on its own side of the face region's centre, so the label is
    # the unambiguous, shorter way out
    cx, cy = _centre()
    ax, ay = approach(side)
    centre = (xs + w / 2 - cx) * ax + (ys + h / 2 - cy) * ay <= 0
    allowed = np.flatnonzero(centre)
    if not len(allowed):
        return None
    last = min(int(np.argmax(occ)), int(allowed[-1]))
    miss = np.abs(occ[:last + 1] - target)
    if of != "region":  # a share of the crop can be met beside the face: the face must be covered too
        miss[slide(binary, side, across_offset, "region", covered)[2][:last + 1] == 0] = np.inf
    best = int(np.argmin(miss))
    if abs(occ[best] - target) > tolerance:
        return None
    return int(xs[best]), int(ys[best]), float(occ[best])


def place_beside(occluder: np.ndarray, side: str, across_offset: float, margin: int) -> tuple[int, int] | None:
    """A position ``margin`` pixels short of touching the face region, coming from ``side``."""
    binary = (occluder[..., 3] >= 128).astype(np.uint8)
    xs, ys, counts = slide(binary, side, across_offset)
    touching = np.flatnonzero(counts)
    if not len(touching):
        return None
    i = max(0, int(touching[0]) - margin)
    if counts[: i + 1].any():
        return None
    return int(xs[i]), int(ys[i])


def sized_occluder(obj: np.ndarray, side: str, factor: float, soften: float) -> np.ndarray:
    """The occluder, ``factor`` times the face region's extent across its approach."""
    h, w = obj.shape[:2]
    s = factor * across_extent(side) / occluder_across(side, h, w)
    nw, nh = max(2, int(round(w * s))), max(2, int(round(h * s)))
    return camera.make_occluder(obj, nw, nh, soften)
