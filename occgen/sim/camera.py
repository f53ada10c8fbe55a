"""The camera model ("3D simulator"): views of a scene after a camera move, and the needed move.

A scene is a clean aligned face and an occluder (an RGBA image already at face-crop scale)
whose top-left corner sits at ``(x, y)`` in face-crop pixels at the starting pose.  The parallax
gain ``g`` is the occluder's displacement relative to the face, in face-crop pixels, per unit of
camera movement (``g = f (1/z_occluder - 1/z_face)`` for a pinhole camera).  A camera move of
``(dx, dy)`` units puts the occluder at ``(x - g*dx, y - g*dy)``; the face stays centred because
the detector re-crops it.  Sub-pixel positions are rendered by exact bilinear interpolation of the
premultiplied occluder, so nothing is rounded to whole pixels.

Labels are camera moves (:mod:`occgen.sim.moves`): 0 none, 1 left, 2 right, 3 up, 4 down, and with the
diagonal set 5-8 the diagonals.  Moving right (dx > 0) slides the occluder left, so an occluder
that comes from the image's left is cleared by moving right.  A scene with several occluders holds
them as one layer (they are composited once, at composing): they move together, with one gain.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from . import moves as move_table
from . import template
from .moves import Move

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

    def release(self) -> None:
        """Let go of the float layers computed for its views (16 bytes a pixel of the occluder, a
        megabyte or two for a large one); the next view computes them again, to the same values."""
        self.__dict__.pop("layer", None)
        self.__dict__.pop("alpha_layer", None)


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
    positions = np.asarray(positions, dtype=np.int64)
    # only the region's bounding box can overlap: the product runs over its rows and columns
    rows_on, cols_on = np.flatnonzero(region.any(axis=1)), np.flatnonzero(region.any(axis=0))
    r0, r1 = max(0, fixed, int(rows_on[0]) if len(rows_on) else 0), \
        min(region.shape[0], fixed + h, int(rows_on[-1]) + 1 if len(rows_on) else 0)
    if r1 <= r0:
        return np.zeros(len(positions), np.int64)
    c0, c1 = int(cols_on[0]), int(cols_on[-1]) + 1
    W = c1 - c0
    band = region[r0:r1, c0:c1].astype(np.float32)
    m = binary[r0 - fixed:r1 - fixed].T.astype(np.float32) @ band  # (w, W): object column j against box column c
    # overlap at left edge p is sum_j m[j, p - c0 + j]: sum a skewed view of m padded by w on each side
    pad = np.zeros((w, W + 2 * w + 1), np.float32)
    pad[:, w:w + W] = m
    item = pad.itemsize
    skew = np.lib.stride_tricks.as_strided(pad, shape=(w, W + w + 1), strides=(pad.strides[0] + item, item))
    totals = np.rint(skew.sum(axis=0)).astype(np.int64)  # index k <-> p = k - w + c0
    idx = positions - c0 + w
    ok = (idx >= 0) & (idx < len(totals))
    return np.where(ok, totals[np.clip(idx, 0, len(totals) - 1)], 0)


def overlaps_with_crop(binary: np.ndarray, shape: tuple[int, int], fixed: int, positions: np.ndarray,
                       axis: str) -> np.ndarray:
    """:func:`overlaps_along` with the whole crop of ``shape`` for the region: the occluder's
    pixels on the crop at each position, from its column (or row) counts' running sum."""
    if axis == "y":
        return overlaps_with_crop(binary.T, shape[::-1], fixed, positions, "x")
    h, w = binary.shape
    H, W = shape
    r0, r1 = max(0, fixed), min(H, fixed + h)
    counts = np.count_nonzero(binary[r0 - fixed:r1 - fixed], axis=0) if r1 > r0 else np.zeros(w, np.int64)
    total = np.concatenate([[0], np.cumsum(counts, dtype=np.int64)])
    positions = np.asarray(positions, dtype=np.int64)
    lo, hi = np.clip(-positions, 0, w), np.clip(W - positions, 0, w)  # the occluder columns on the crop
    return np.where(hi > lo, total[hi] - total[lo], 0)


#: how far beyond the crop the cached reach maps extend (pixels on each side): occluders and
#: positions beyond it are handled point by point
REACH_MARGIN = 384


@functools.lru_cache(maxsize=16)
def _reach_map(step: tuple[int, int]) -> np.ndarray:
    """For every pixel q of the crop grown by :data:`REACH_MARGIN` on each side: the largest k >= 0
    with ``q + k * step`` on the face region, -1 where there is none (int16).  One sweep against
    the step's direction, once per direction."""
    region = template.face_region_bool()
    H, W = region.shape
    M = REACH_MARGIN
    grown = np.zeros((H + 2 * M, W + 2 * M), bool)
    grown[M:M + H, M:M + W] = region
    sx, sy = step
    if sy == 0:  # a horizontal step: the transposed sweep of a vertical one
        grown, (sx, sy) = grown.T, (sy, sx)
    rows, cols = grown.shape
    out = np.full(grown.shape, -1, np.int16)
    ahead = np.full(cols, -1, np.int16)  # the reach of q + step, for each column of the row in hand
    nxt = np.full(cols, -1, np.int16)  # the reach of the row before (past the grown edge: none)
    for r in (range(rows - 1, -1, -1) if sy > 0 else range(rows)):
        ahead[:] = -1
        if sx > 0:
            ahead[:-1] = nxt[1:]
        elif sx < 0:
            ahead[1:] = nxt[:-1]
        else:
            ahead[:] = nxt
        out[r] = np.where(ahead >= 0, ahead + 1, np.where(grown[r], 0, -1))
        nxt = out[r]
    out = out.T if step[1] == 0 else out
    out = np.ascontiguousarray(out)
    out.setflags(write=False)
    return out


def reach(xs: np.ndarray, ys: np.ndarray, step: tuple[int, int]) -> np.ndarray:
    """For whole-pixel points (xs, ys), anywhere on or off the crop: the largest k >= 0 with
    ``point + k * step`` on the face region, or -1 where none (int64)."""
    H, W = template.face_region().shape
    M = REACH_MARGIN
    grown = _reach_map(tuple(step))
    xs, ys = np.asarray(xs, np.int64), np.asarray(ys, np.int64)
    # a point beyond the grown map first walks along the step to its edge, if it ever gets there
    lower = np.zeros(len(xs), np.int64)
    upper = np.full(len(xs), 1 << 40, np.int64)
    ok = np.ones(len(xs), bool)
    for coord, s, size in ((xs, step[0], W), (ys, step[1], H)):
        lo_edge, hi_edge = -M, size + M - 1
        if s == 0:
            ok &= (coord >= lo_edge) & (coord <= hi_edge)
        elif s > 0:
            lower = np.maximum(lower, lo_edge - coord)
            upper = np.minimum(upper, hi_edge - coord)
        else:
            lower = np.maximum(lower, coord - hi_edge)
            upper = np.minimum(upper, coord - lo_edge)
    ok &= lower <= upper
    m = np.where(ok, lower, 0)
    gx = np.clip(xs + m * step[0] + M, 0, W + 2 * M - 1)
    gy = np.clip(ys + m * step[1] + M, 0, H + 2 * M - 1)
    inner = grown[gy, gx].astype(np.int64)
    return np.where(ok & (inner >= 0), inner + m, -1)


def _last_reach(binary: np.ndarray, x: int, y: int, step: tuple[int, int]) -> int:
    """The largest k >= 0 at which some pixel of ``binary`` (its top-left at whole pixel (x, y))
    lies on the face region after k whole steps of ``step``; -1 where none ever does."""
    h, w = binary.shape
    H, W = template.face_region().shape
    M = REACH_MARGIN
    if -M <= x and x + w <= W + M and -M <= y and y + h <= H + M:  # one masked max over the map
        window = _reach_map(tuple(step))[y + M:y + M + h, x + M:x + M + w]
        return int(np.max(window, where=binary, initial=-1))
    ys, xs = np.nonzero(binary)
    return int(reach(xs + x, ys + y, step).max(initial=-1))


def _line_ends(lines: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """On each row of a boolean array: whether it holds a pixel set, its first and its last."""
    has = lines.any(axis=1)
    return has, np.argmax(lines, axis=1), lines.shape[1] - 1 - np.argmax(lines[:, ::-1], axis=1)


@functools.lru_cache(maxsize=None)
def _region_ends() -> dict[tuple[int, int], np.ndarray]:
    """For each axis step: the face region's last pixel along it on each row (a horizontal step)
    or column (a vertical one), as the coordinate along the step's axis; -1 where the row or
    column holds none of the region.  What :func:`_axis_last_reach` reads."""
    region = template.face_region_bool()
    out = {}
    for step, lines in (((1, 0), region), ((-1, 0), region), ((0, 1), region.T), ((0, -1), region.T)):
        has, first, last = _line_ends(lines)
        end = np.where(has, last if step[0] + step[1] > 0 else first, -1).astype(np.int64)  # along +x/+y: the last
        end.setflags(write=False)
        out[step] = end
    return out


class _Extents:
    """An occluder's binary alpha, read once for every axis move: on each of its rows the first
    and last pixel set, on each column the first and last (-1 where a line holds none)."""

    def __init__(self, binary: np.ndarray):
        self.ends = {0: _line_ends(binary), 1: _line_ends(binary.T)}


def _axis_last_reach(extents: _Extents, x: int, y: int, step: tuple[int, int]) -> int:
    """:func:`_last_reach` for an axis step, from the occluder's line ends and the region's: on a
    line across the step, the pixel that stays on the region longest is the one furthest back
    along the step, and the region's end along it is where it leaves (the region holds one run
    on every row and column, so a pixel short of that end is on it after some whole steps)."""
    sx, sy = step
    horizontal = sy == 0
    has, first, last = extents.ends[0 if horizontal else 1]
    offset, along = (y, x) if horizontal else (x, y)
    region_end = _region_ends()[step]
    lines = offset + np.arange(len(has))  # the canvas row (or column) of each occluder line
    ok = has & (lines >= 0) & (lines < len(region_end))
    if not ok.any():
        return -1
    end = region_end[lines[ok]]
    s = sx + sy
    back = (first if s > 0 else last)[ok] + along  # the pixel furthest back along the step
    k = (end - back) * s  # whole steps from it to the region's end
    k = np.where((end >= 0) & (k >= 0), k, -1)
    return int(k.max())


def _overlaps(binary: np.ndarray, x: int, y: int) -> bool:
    """Whether ``binary`` with its top-left at whole pixel (x, y) covers a face-region pixel."""
    h, w = binary.shape
    H, W = template.face_region().shape
    x0, y0, x1, y1 = max(0, x), max(0, y), min(W, x + w), min(H, y + h)
    return x1 > x0 and y1 > y0 and bool((binary[y0 - y:y1 - y, x0 - x:x1 - x]
                                          & template.face_region_bool()[y0:y1, x0:x1]).any())


def _crossing(alpha: np.ndarray, x: int, y: int, step: tuple[int, int], last: int) -> float | None:
    """The largest fraction f in [0, 1] at which a face-region pixel still reaches the threshold
    when the occluder (``alpha`` at whole pixel (x, y)) has moved ``last + f`` whole pixels along
    each axis of ``step``: the rendered alpha is linear (one axis) or bilinear (both) in f.  None
    when no pixel does in that interval.  Read on the box the occluder sweeps in that interval,
    within the face region's box: at whole-pixel shifts the alpha is the occluder's own, exactly
    as the renderer gives it."""
    sx, sy = step
    h, w = alpha.shape
    shifts = [(last * abs(sx), last * abs(sy)), ((last + 1) * abs(sx), (last + 1) * abs(sy))]
    if sx and sy:
        shifts += [(last + 1, last), (last, last + 1)]
    rx0, ry0, rx1, ry1 = template.face_region_box()
    corners = [(x + sx * kx, y + sy * ky) for kx, ky in shifts]
    X0, Y0 = max(rx0, min(cx for cx, _ in corners)), max(ry0, min(cy for _, cy in corners))
    X1, Y1 = min(rx1, max(cx for cx, _ in corners) + w), min(ry1, max(cy for _, cy in corners) + h)
    if X1 <= X0 or Y1 <= Y0:
        return None
    on = template.face_region_bool()[Y0:Y1, X0:X1]

    def at(ox: int, oy: int) -> np.ndarray:  # the alpha on the box's region pixels, top-left at (ox, oy)
        box = np.zeros((Y1 - Y0, X1 - X0), np.float32)
        u0, v0, u1, v1 = max(X0, ox), max(Y0, oy), min(X1, ox + w), min(Y1, oy + h)
        if u1 > u0 and v1 > v0:
            box[v0 - Y0:v1 - Y0, u0 - X0:u1 - X0] = alpha[v0 - oy:v1 - oy, u0 - ox:u1 - ox]
        return box[on]

    a, d, *rest = (at(cx, cy) for cx, cy in corners)
    if not (sx and sy):
        hit = a >= THRESHOLD
        if not hit.any():
            return None
        t = (a[hit] - THRESHOLD) / np.maximum(a[hit] - d[hit], 1e-12)
        return float(np.clip(t.max(), 0.0, 1.0))
    b, c = rest
    near = np.maximum(np.maximum(a, b), np.maximum(c, d)) >= THRESHOLD  # alpha(f) can reach it only here
    if not near.any():
        return None
    a, b, c, d = (v[near].astype(np.float64) for v in (a, b, c, d))
    # alpha(f) = a (1-f)^2 + (b + c) f (1-f) + d f^2; solve alpha(f) = THRESHOLD for its largest root
    q2, q1, q0 = a - b - c + d, b + c - 2 * a, a - THRESHOLD
    disc = q1 * q1 - 4 * q2 * q0
    real = disc >= 0
    root = np.sqrt(np.where(real, disc, 0.0))
    flat = np.abs(q2) < 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        r1 = np.where(flat, np.where(q1 == 0, -np.inf, -q0 / q1), (-q1 + root) / (2 * q2))
        r2 = np.where(flat, -np.inf, (-q1 - root) / (2 * q2))
    roots = np.stack([r1, r2])
    roots[:, ~real] = -np.inf
    roots[(roots < 0) | (roots > 1) | ~np.isfinite(roots)] = -np.inf
    best = roots.max(axis=0)
    best[a >= THRESHOLD] = np.maximum(best[a >= THRESHOLD], 0.0)
    return float(best.max()) if best.max() >= 0 else None


def needed_distances(scene: Scene, moves) -> list[float]:
    """The needed move along each of ``moves`` (:class:`occgen.sim.moves.Move`), in camera units: the
    smallest move after which no occluder pixel (alpha >= 0.5) is on the face region, nor comes
    back onto it further along.  Exact to float precision.

    One pass: the occluder's alpha is read once.  Along a move each occluder pixel is on the region
    for the last time after a whole number of pixel steps, read from a map of the crop computed
    once per direction (:func:`reach`); the largest over the occluder gives the last whole step
    with overlap.  Between two whole steps the rendered alpha is linear (an axis move) or bilinear
    (a diagonal move) in the move, and the crossing is solved for.  Needs a scene whose starting
    position is whole pixels (as composed scenes are).
    """
    if scene.occluder is None:
        return [0.0] * len(moves)
    if scene.x != int(scene.x) or scene.y != int(scene.y):
        raise ValueError("needed_distances needs a scene at whole-pixel starting position")
    x, y = int(scene.x), int(scene.y)
    alpha = scene.alpha_layer[1:-1, 1:-1, 0]  # float32, as the renderer reads it
    binary = alpha >= THRESHOLD
    if not _overlaps(binary, x, y):
        return [0.0] * len(moves)
    out = []
    extents = None
    for move in moves:
        if move.label == 0:
            out.append(0.0)
            continue
        step = move.pixel_step
        sx, sy = step
        if sx and sy:  # the bilinear corners off the diagonal can reach the region one step later
            last = max(_last_reach(binary, x, y, step), _last_reach(binary, x + sx, y, step),
                       _last_reach(binary, x, y + sy, step))
        else:
            extents = extents or _Extents(binary)
            last = _axis_last_reach(extents, x, y, step)
        shift = None
        while last >= 0 and shift is None:
            f = _crossing(alpha, x, y, step, last)
            shift = None if f is None else last + f
            last -= f is None
        shift = 0.0 if shift is None else shift
        g = scene.gain * move.pixels_per_unit
        vx, vy = move.vector
        # guard against float rounding in the renderer: step just past the crossing
        eps = 1e-6
        while overlap_after(scene, (vx * (shift + eps) / g, vy * (shift + eps) / g)) and eps < 1:
            eps *= 4
        out.append((shift + eps) / g)
    return out


def needed_distance(scene: Scene, move: Move | int) -> float:
    """The needed move along one move (a :class:`occgen.sim.moves.Move`, or a label of the diagonal
    set, which holds every move): see :func:`needed_distances`."""
    if not isinstance(move, Move):
        move = move_table.ALL.moves[int(move)]
    return needed_distances(scene, [move])[0]
