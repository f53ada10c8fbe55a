"""The canonical face crop and its face region, from ``schemas/face_template.json``."""

from __future__ import annotations

import json
from functools import lru_cache

import cv2
import numpy as np

from ..schemas import text as schema_text


@lru_cache(maxsize=None)
def template() -> dict:
    return json.loads(schema_text("face_template"))


def size() -> tuple[int, int]:
    """(width, height) of the canonical crop."""
    w, h = template()["size"]
    return int(w), int(h)


def landmarks() -> np.ndarray:
    """The five template landmarks, (5, 2) float64 pixel coordinates."""
    return np.asarray(template()["landmarks"], dtype=np.float64)


@lru_cache(maxsize=None)
def face_region() -> np.ndarray:
    """The face region as a read-only (H, W) uint8 0/1 mask."""
    w, h = size()
    canvas = np.zeros((h, w), np.uint8)
    poly = np.asarray(template()["face_region"]["polygon"], dtype=np.int32)
    cv2.fillPoly(canvas, [poly], 1)
    canvas.setflags(write=False)
    return canvas


@lru_cache(maxsize=None)
def face_region_bool() -> np.ndarray:
    """The face region as a read-only boolean mask."""
    region = face_region().astype(bool)
    region.setflags(write=False)
    return region


@lru_cache(maxsize=None)
def face_region_area() -> int:
    """Number of pixels in the face region."""
    return int(np.count_nonzero(face_region()))


@lru_cache(maxsize=None)
def face_region_box() -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1), end-exclusive, of the face region."""
    ys, xs = np.nonzero(face_region())
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


#: what an occlusion percentage is a share of: ``region``, the face region (occgen's measure, and
#: every folder's before the choice existed), or ``image``, the whole crop
MEASURES = ("region", "image")


@lru_cache(maxsize=None)
def measured_area(of: str = "region") -> np.ndarray:
    """The pixels an occlusion of measure ``of`` is counted over, as a read-only (H, W) uint8 0/1 mask."""
    if of == "region":
        return face_region()
    if of != "image":
        raise ValueError(f"occlusion is of 'region' or 'image', not {of!r}")
    w, h = size()
    whole = np.ones((h, w), np.uint8)
    whole.setflags(write=False)
    return whole


@lru_cache(maxsize=None)
def _measured_bool(of: str) -> np.ndarray:
    area = measured_area(of).astype(bool)
    area.setflags(write=False)
    return area


@lru_cache(maxsize=None)
def measured_pixels(of: str = "region") -> int:
    """Number of pixels an occlusion of measure ``of`` is counted over."""
    return int(np.count_nonzero(measured_area(of)))


def occlusion(mask: np.ndarray, of: str = "region") -> float:
    """Fraction of the measured pixels under the occluder (``mask >= 128``, 8-bit alpha): of the
    face region (``of="region"``) or of the whole crop (``of="image"``)."""
    return float(np.count_nonzero((mask >= 128) & _measured_bool(of)) / measured_pixels(of))
