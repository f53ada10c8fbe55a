"""The camera model ("3D simulator"): views of a scene after a camera move, and the needed move.

A scene is a clean aligned face and an occluder (an RGBA image already at face-crop scale)
whose top-left corner sits at ``(x, y)`` in face-crop pixels at the starting pose.  The parallax
gain ``g`` is the occluder's displacement relative to the face, in face-crop pixels, per unit of
camera movement (``g = f (1/z_occluder - 1/z_face)`` for a pinhole camera).  A camera move of
``(dx, dy)`` units puts the occluder at ``(x - g*dx, y - g*dy)``; the face stays centred because
the detector re-crops it.  Sub-pixel positions are rendered by exact bilinear interpolation of the
premultiplied occluder, so nothing is rounded to whole pixels.

Labels are camera moves: 0 none, 1 left, 2 right, 3 up, 4 down.  Moving right (dx > 0) slides the
occluder left, so an occluder that comes from the image's left is cleared by moving right.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from . import template

LABELS = ("none", "left", "right", "up", "down")
#: camera direction (dx, dy) of each label, in the camera's frame (image x right, y down)
DIRECTIONS = {0: (0.0, 0.0), 1: (-1.0, 0.0), 2: (1.0, 0.0), 3: (0.0, -1.0), 4: (0.0, 1.0)}
#: the side of the image an occluder comes from, for each label that clears it
SIDE_OF_LABEL = {1: "right", 2: "left", 3: "bottom", 4: "top"}
LABEL_OF_SIDE = {v: k for k, v in SIDE_OF_LABEL.items()}
THRESHOLD = 127.5  # alpha >= 0.5 on the 0..255 scale: the stored 8-bit mask is >= 128


@dataclass(frozen=True)
class Scene:
    """What a view needs: the face, the occluder and its starting position, the parallax gain."""

    face: np.ndarray  # (H, W, 3) uint8 RGB
    occluder: np.ndarray | None  # (h, w, 4) uint8 RGBA at face-crop scale, straight alpha; None: no object
    x: float
    y: float
    gain: float

    @functools.cached_property
    def layer(self) -> np.ndarray:
        """The occluder as premultiplied float32 RGBA with a one-pixel border of zeros, computed
        once per scene however many views are rendered from it."""
        occ = self.occluder
        h, w = occ.shape[:2]
        padded = np.zeros((h + 2, w + 2, 4), np.float32)
        alpha = cv2.extractChannel(occ, 3)
        cv2.multiply(occ, cv2.merge([alpha, alpha, alpha, np.full_like(alpha, 255)]), dst=padded[1:-1, 1:-1],
                     scale=1 / 255, dtype=cv2.CV_32F)
        return padded

    @functools.cached_property
    def alpha_layer(self) -> np.ndarray:
        """The layer's alpha plane alone, contiguous: (h + 2, w + 2, 1) float32."""
        return np.ascontiguousarray(self.layer[..., 3:])


def make_occluder(object_rgba: np.ndarray, width: int, height: int, soften: float = 0.8) -> np.ndarray:
    """Resize an object to ``width`` x ``height`` and soften its edges; return straight RGBA uint8.

    Resizing is done on premultiplied colour, so the transparent surroundings never bleed into
    the edge (see :func:`shrink`).  Softening blurs the alpha with a Gaussian of ``soften`` pixels
    (truncated at 2.5 sigma) and keeps the smaller of the blurred and the original alpha: edges
    fade inwards, never outwards.
    """
    src_h, src_w = object_rgba.shape[:2]
    # premultiply in uint8 at the source size (exact for extract's binary alpha, where it only
    # clears the colour outside the mask)
    alpha8 = np.ascontiguousarray(object_rgba[..., 3])
    if cv2.countNonZero(cv2.inRange(alpha8, 1, 254)) == 0:
        pm8 = cv2.bitwise_and(object_rgba, object_rgba, mask=alpha8)
    else:
        opaque = np.full_like(alpha8, 255)
        pm8 = cv2.multiply(object_rgba, cv2.merge([alpha8, alpha8, alpha8, opaque]), scale=1 / 255)
    resized = shrink(pm8, int(width), int(height))
    colour, alpha = cv2.cvtColor(resized, cv2.COLOR_RGBA2RGB), cv2.extractChannel(resized, 3)
    # back to straight colour: round(colour * 255 / alpha), and 0 where alpha is 0
    straight = cv2.divide(colour, cv2.merge([alpha, alpha, alpha]), scale=255)
    if soften > 0:
        k = 2 * math.ceil(2.5 * soften) + 1  # truncated at 2.5 sigma (see docs/PERFORMANCE.md)
        alpha = cv2.min(alpha, cv2.GaussianBlur(alpha, (k, k), soften))
    return cv2.merge([*cv2.split(straight), alpha])


def shrink(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """``image`` resized to ``width`` x ``height``: bilinear, with anti-aliasing when it gets more
    than twice smaller.

    A reduction by 2**n or more (n >= 1, on both axes) is a bilinear resize to 2**n times the
    output size, then n halvings by 2x2 averages (OpenCV's fast whole-factor area path), as a
    mipmap does.  It keeps area resampling's anti-aliasing at a fraction of the cost of OpenCV's
    fractional-factor area path (the figures are in docs/PERFORMANCE.md).
    """
    src_h, src_w = image.shape[:2]
    halvings = 0
    while src_w >= (width << (halvings + 1)) and src_h >= (height << (halvings + 1)):
        halvings += 1
    w, h = width << halvings, height << halvings
    if (src_w, src_h) != (w, h):
        image = cv2.resize(image, (w, h), interpolation=cv2.INTER_LINEAR)
    for _ in range(halvings):
        w, h = w // 2, h // 2
        image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
    return image


def _window(padded: np.ndarray, x: float, y: float, shape: tuple[int, int]
            ) -> tuple[np.ndarray, int, int, int, int] | None:
    """The part of a layer at sub-pixel position (x, y) that falls on a canvas of ``shape``.

    ``padded`` is the layer with a one-pixel border of zeros.  Bilinear resampling of the whole
    layer gives an (h + 1, w + 1) array whose corner sits at whole pixel (floor(x), floor(y)); only
    its part inside the canvas is computed, with the same arithmetic.  Returns
    ``(window, x0, y0, x1, y1)`` with the window's place on the canvas, or None when nothing of the
    layer falls on it.
    """
    H, W = shape
    x, y = float(x), float(y)  # a NumPy float64 offset would turn the float32 layer into float64
    ix, iy = math.floor(x), math.floor(y)
    fx, fy = x - ix, y - iy
    rows, cols = padded.shape[0] - 1, padded.shape[1] - 1  # the resampled layer's size
    y0, x0 = max(0, iy), max(0, ix)
    y1, x1 = min(H, iy + rows), min(W, ix + cols)
    if y1 <= y0 or x1 <= x0:
        return None
    r0, c0 = y0 - iy, x0 - ix
    r1, c1 = y1 - iy, x1 - ix
    p = padded[r0:r1 + 1, c0:c1 + 1]
    channels = p.shape[2]
    p = cv2.addWeighted(p[:, 1:], 1 - fx, p[:, :-1], fx, 0.0) if fx else p[:, 1:]
    p = cv2.addWeighted(p[1:], 1 - fy, p[:-1], fy, 0.0) if fy else p[1:]
    p = p.reshape(p.shape[0], p.shape[1], channels)  # OpenCV drops a single channel's axis
    return p, x0, y0, x1, y1


def occluder_alpha(scene: Scene, offset: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """The occluder's alpha (float32, 0..255) in face-crop coordinates after a camera ``offset``."""
    H, W = scene.face.shape[:2]
    alpha = np.zeros((H, W), np.float32)
    if scene.occluder is None:
        return alpha
    px, py = scene.x - scene.gain * offset[0], scene.y - scene.gain * offset[1]
    placed = _window(scene.alpha_layer, px, py, (H, W))
    if placed is not None:
        win, x0, y0, x1, y1 = placed
        alpha[y0:y1, x0:x1] = win[..., 0]
    return alpha


def view(scene: Scene, offset: tuple[float, float] = (0.0, 0.0), *, with_mask: bool = True
         ) -> tuple[np.ndarray, np.ndarray | None]:
    """The view after a camera move ``offset = (dx, dy)``: (RGB uint8 image, 8-bit occluder mask);
    the mask is None when ``with_mask`` is false."""
    face = scene.face
    H, W = face.shape[:2]
    image = face.copy()
    mask = np.zeros((H, W), np.uint8) if with_mask else None
    if scene.occluder is None:
        return image, mask
    px, py = scene.x - scene.gain * offset[0], scene.y - scene.gain * offset[1]
    placed = _window(scene.layer, px, py, (H, W))
    if placed is None:
        return image, mask
    win, x0, y0, x1, y1 = placed
    # image = face * (1 - alpha) + premultiplied colour, on contiguous arrays (NumPy is slow on
    # the short last axis of strided RGBA)
    win = np.ascontiguousarray(win)
    alpha = cv2.extractChannel(win, 3)
    keep = 1.0 - alpha / 255.0
    blended = face[y0:y1, x0:x1].astype(np.float32)
    blended *= cv2.merge([keep, keep, keep])
    blended += cv2.cvtColor(win, cv2.COLOR_RGBA2RGB)
    # round half up by truncation: the values lie in [0, 255] up to float error (premultiplied
    # colour never exceeds its alpha, and alpha never exceeds 255), so no clipping is needed
    blended += 0.5
    image[y0:y1, x0:x1] = blended
    if with_mask:
        alpha += 0.5
        mask[y0:y1, x0:x1] = alpha
    return image, mask


def overlap_after(scene: Scene, offset: tuple[float, float]) -> int:
    """Face-region pixels the occluder covers (alpha >= 0.5) after a camera ``offset``: the same as
    ``region_overlap(occluder_alpha(scene, offset))``, computed on the occluder's window only."""
    if scene.occluder is None:
        return 0
    px, py = scene.x - scene.gain * offset[0], scene.y - scene.gain * offset[1]
    placed = _window(scene.alpha_layer, px, py, scene.face.shape[:2])
    if placed is None:
        return 0
    win, x0, y0, x1, y1 = placed
    return int(np.count_nonzero((win[..., 0] >= THRESHOLD) & template.face_region_bool()[y0:y1, x0:x1]))


def region_overlap(alpha: np.ndarray) -> int:
    """Face-region pixels where ``alpha`` (0..255 float) reaches the occluder threshold."""
    return int(np.count_nonzero((alpha >= THRESHOLD) & template.face_region_bool()))


def overlaps_along(binary: np.ndarray, region: np.ndarray, fixed: int, positions: np.ndarray, axis: str) -> np.ndarray:
    """Overlap counts of a binary occluder with the region, for integer ``positions`` along ``axis``.

    ``axis = "x"``: the occluder's top edge is at row ``fixed`` and its left edge at each position;
    ``"y"``: its left edge at column ``fixed`` and its top edge at each position.
    """
    if axis == "y":
        return overlaps_along(binary.T, region.T, fixed, positions, "x")
    h, w = binary.shape
    H, W = region.shape
    rows = np.zeros((h, W), np.float32)
    r0, r1 = max(0, fixed), min(H, fixed + h)
    if r1 > r0:
        rows[r0 - fixed:r1 - fixed] = region[r0:r1]
    m = binary.T.astype(np.float32) @ rows  # (w, W): object column j against canvas column c
    # overlap at left edge p is sum_j m[j, p + j]: sum a skewed view of m padded by w on each side
    pad = np.zeros((w, W + 2 * w + 1), np.float32)
    pad[:, w:w + W] = m
    item = pad.itemsize
    skew = np.lib.stride_tricks.as_strided(pad, shape=(w, W + w + 1), strides=(pad.strides[0] + item, item))
    totals = np.rint(skew.sum(axis=0)).astype(np.int64)  # index k <-> p = k - w
    positions = np.asarray(positions, dtype=np.int64)
    idx = positions + w
    ok = (idx >= 0) & (idx < len(totals))
    return np.where(ok, totals[np.clip(idx, 0, len(totals) - 1)], 0)


def _row_spans(region: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(left, right) columns of each row of a 0/1 region, when every row is one run (as for the
    convex face region); None otherwise.  Empty rows get left = right = 0.  Cached by content."""
    return _row_spans_of(region.tobytes(), region.shape, region.dtype.str)


@functools.lru_cache(maxsize=16)
def _row_spans_of(data: bytes, shape: tuple[int, int], dtype: str) -> tuple[np.ndarray, np.ndarray] | None:
    region = np.frombuffer(data, dtype).reshape(shape)
    W = shape[1]
    filled = region.any(axis=1)
    left = np.where(filled, np.argmax(region, axis=1), 0)
    right = np.where(filled, W - np.argmax(region[:, ::-1], axis=1), 0)
    return (left, right) if np.array_equal(np.count_nonzero(region, axis=1), right - left) else None


def _last_overlapping_shift(binary: np.ndarray, region: np.ndarray, start: int, fixed: int, axis: str,
                            sign: int) -> int | None:
    """The largest whole-pixel shift ``s >= 0`` at which a binary occluder, at ``start + sign * s``
    along ``axis`` (``fixed`` across it), still overlaps the region; -1 when it does not overlap at
    ``s = 0``; None when the region is not one run per line (the caller counts instead).

    With one run ``[left, right)`` per region row, the occluder's row ``i`` leaves row ``fixed + i``
    of the region when its pixel nearest the direction of travel does, so the answer comes from the
    first and last pixel of each occluder row.
    """
    if axis == "y":
        return _last_overlapping_shift(binary.T, region.T, start, fixed, "x", sign)
    spans = _row_spans(region)
    if spans is None:
        return None
    h, w = binary.shape
    H, W = region.shape
    r0, r1 = max(0, fixed), min(H, fixed + h)
    c0, c1 = max(0, start), min(W, start + w)
    if r1 <= r0 or c1 <= c0 or not (binary[r0 - fixed:r1 - fixed, c0 - start:c1 - start]
                                    & region[r0:r1, c0:c1]).any():
        return -1
    left, right = spans
    rows = binary[r0 - fixed:r1 - fixed]
    used = rows.any(axis=1) & (right[r0:r1] > left[r0:r1])
    if sign < 0:  # moving left: the row's rightmost pixel leaves the run's left end last
        last_col = w - 1 - np.argmax(rows[:, ::-1], axis=1)
        shifts = start + last_col - left[r0:r1]
    else:  # moving right: the leftmost pixel leaves the run's right end last
        first_col = np.argmax(rows, axis=1)
        shifts = right[r0:r1] - 1 - start - first_col
    return int(shifts[used].max())


def needed_distance(scene: Scene, label: int) -> float:
    """The smallest camera move along ``label``'s direction that leaves no occluder pixel
    (alpha >= 0.5) on the face region, in camera units.  Exact to float precision: between two
    whole-pixel positions the rendered alpha is linear in the move, so the crossing is solved for.
    Needs a scene whose starting position is whole pixels (as composed scenes are).
    """
    if label == 0 or scene.occluder is None:
        return 0.0
    if scene.x != int(scene.x) or scene.y != int(scene.y):
        raise ValueError("needed_distance needs a scene at whole-pixel starting position")
    dx, dy = DIRECTIONS[label]
    axis = "x" if dx else "y"
    sign = -int(dx if dx else dy)  # the occluder moves opposite to the camera
    region = template.face_region()
    binary = (scene.occluder[..., 3] >= 128).astype(np.uint8)
    start = int(scene.x if axis == "x" else scene.y)
    fixed = int(scene.y if axis == "x" else scene.x)
    extent = (binary.shape[1] if axis == "x" else binary.shape[0]) + region.shape[1 if axis == "x" else 0] + 2
    last = _last_overlapping_shift(binary, region, start, fixed, axis, sign)
    if last is None:  # a region that is not one run per line: count the overlap at every shift
        steps = np.arange(extent + 1)
        counts = overlaps_along(binary, region, fixed, start + sign * steps.astype(np.int64), axis)
        last = int(np.flatnonzero(counts)[-1]) if counts[0] else -1
    if last < 0:
        return 0.0
    g = scene.gain
    unit = (dx, dy)

    def alpha_at(shift_px):
        return occluder_alpha(scene, (unit[0] * shift_px / g, unit[1] * shift_px / g))

    a0, a1 = alpha_at(last), alpha_at(last + 1)
    on = (a0 >= THRESHOLD) & template.face_region_bool()
    t = (a0[on] - THRESHOLD) / np.maximum(a0[on] - a1[on], 1e-12)
    shift = last + float(np.clip(t.max(), 0.0, 1.0)) if on.any() else float(last)
    # guard against float rounding in the renderer: step just past the crossing
    eps = 1e-6
    while overlap_after(scene, (unit[0] * (shift + eps) / g, unit[1] * (shift + eps) / g)) and eps < 1:
        eps *= 4
    return (shift + eps) / g
