"""Fit the fixed similarity warp from the canonical ArcFace 112 crop to dlib's 150x150 chip.

For every photo of a folder (default: the lfw-10x10 sample photos) it aligns the photo to the
112 crop as occgen does (HOG detector, 68 points, five ArcFace points, similarity), asks dlib
where each pixel of its own 150x150 chip comes from (5-point model, padding 0.25), maps those
photo positions into the 112 crop and fits one similarity over all photos.  The result is the
``CHIP_FROM_CROP`` matrix of ``occgen/models/recognizers/dlib.py``.

    python scripts/fit_dlib_chip.py [PHOTO_DIR]
"""

from __future__ import annotations

import glob
import os
import sys

import numpy as np

from occgen.core.imageio import decode_rgb
from occgen.inputs.faces import align


def chip_correspondences(rgb: np.ndarray, step: int = 10):
    """(points in the 112 crop, the same points in dlib's chip) for one photo."""
    import dlib

    detector = dlib.get_frontal_face_detector()
    sp5 = dlib.shape_predictor(align.model_path("shape_predictor_5_face_landmarks.dat"))
    pts68 = align.detect_landmarks(rgb)
    to_crop = align.similarity_transform(align.five_points(pts68), align.template.landmarks())
    rects = detector(rgb, 1)
    centre = pts68.mean(0)
    rect = min(rects, key=lambda r: np.hypot(r.center().x - centre[0], r.center().y - centre[1]))
    details = dlib.get_face_chip_details(sp5(rgb, rect), 150, 0.25)
    h, w = rgb.shape[:2]
    xs = np.tile(np.arange(w, dtype=np.float32), (h, 1))
    ys = np.tile(np.arange(h, dtype=np.float32)[:, None], (1, w))
    src_x = np.asarray(dlib.extract_image_chip(xs, details))
    src_y = np.asarray(dlib.extract_image_chip(ys, details))
    r, c = np.mgrid[5:145:step, 5:145:step]
    photo = np.stack([src_x[r, c].ravel(), src_y[r, c].ravel(), np.ones(r.size)], 1)
    crop = photo @ to_crop.T
    chip = np.stack([c.ravel(), r.ravel()], 1).astype(np.float64)
    return crop, chip


def main(folder: str) -> None:
    crops, chips = [], []
    for path in sorted(glob.glob(os.path.join(folder, "*", "*.jpg"))):
        with open(path, "rb") as f:
            rgb = decode_rgb(f.read())
        try:
            crop, chip = chip_correspondences(rgb)
        except align.NoFace:
            continue
        crops.append(crop)
        chips.append(chip)
    m = align.similarity_transform(np.concatenate(crops), np.concatenate(chips))
    residual = np.linalg.norm(np.concatenate(crops) @ m[:, :2].T + m[:, 2] - np.concatenate(chips), axis=1)
    print(f"{len(crops)} photos; residual median {np.median(residual):.2f} px, p90 {np.percentile(residual, 90):.2f} px")
    print("CHIP_FROM_CROP = np.array([")
    for row in m:
        print(f"    [{row[0]:.6f}, {row[1]:.6f}, {row[2]:.4f}],")
    print("])")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "lfw-10x10"))
