"""The canonical face crop and its face region, from ``schemas/face_template.json``."""

from __future__ import annotations

import json
from functools import lru_cache

import cv2
import numpy as np

from .schema import schema_text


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
def _region() -> np.ndarray:
    w, h = size()
    canvas = np.zeros((h, w), np.uint8)
    poly = np.asarray(template()["face_region"]["polygon"], dtype=np.int32)
    cv2.fillPoly(canvas, [poly], 1)
    canvas.setflags(write=False)
    return canvas


def face_region() -> np.ndarray:
    """The face region as a read-only (H, W) uint8 0/1 mask."""
    return _region()


def occlusion(mask: np.ndarray) -> float:
    """Fraction of face-region pixels under the occluder: ``mask >= 128`` (8-bit alpha)."""
    region = _region().astype(bool)
    return float(np.count_nonzero((mask >= 128) & region) / np.count_nonzero(region))
