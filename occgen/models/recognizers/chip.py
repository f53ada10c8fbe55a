"""The fixed warp from the canonical 112x112 crop to dlib's 150x150 chip, apart from the network
so that a runtime without PyTorch (the exported ONNX recognizer) makes the same chips.  The warp
was fitted once by ``scripts/fit_dlib_chip.py`` (see :mod:`occgen.models.recognizers.dlib`)."""

from __future__ import annotations

import cv2
import numpy as np

#: maps 112-crop pixel coordinates to dlib chip pixel coordinates (fitted on lfw-10x10)
CHIP_FROM_CROP = np.array([
    [1.532553, 0.000015, -12.2025],
    [-0.000015, 1.532553, -34.2086],
])


def crop_to_chip(faces: np.ndarray, size: int = 150) -> np.ndarray:
    """dlib chips (N, size, size, 3) from canonical crops (N, 112, 112, 3)."""
    m = CHIP_FROM_CROP * (size / 150.0)
    return np.stack([cv2.warpAffine(f, m, (size, size), flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_REPLICATE) for f in faces])
