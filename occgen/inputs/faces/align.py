"""Offline alignment of face photos to the canonical ArcFace 112x112 crop with dlib.

dlib's HOG detector finds the faces; when it finds none, dlib's CNN face detector (the MMOD model
that ``face_recognition_models`` ships) looks again; and, only when asked (``centre_fallback``, for
protocols whose photos are centred on the face, as LFW's and CPLFW's are), a box of a third of the
photo's side at its centre stands in.  Of the faces found, among those at least half as large as
the largest, the one nearest the photo's centre is taken.  dlib's 68-point model gives the five ArcFace points (eye
centres as the mean of each eye's six points, the nose tip, the two mouth corners), and a
least-squares similarity transform (Umeyama) maps them onto the template.
"""

from __future__ import annotations

import importlib.util
import os
from functools import lru_cache

import cv2
import numpy as np

from ...sim import template


class NoFace(ValueError):
    """No face was found in the photo."""


def similarity_transform(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The 2x3 similarity (rotation, uniform scale, translation) that best maps ``src`` onto ``dst``."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    s0, d0 = src - mu_s, dst - mu_d
    cov = d0.T @ s0 / len(src)
    u, sig, vt = np.linalg.svd(cov)
    sign = np.ones(2)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[-1] = -1
    rot = u @ np.diag(sign) @ vt
    var_s = (s0 ** 2).sum() / len(src)
    scale = (sig * sign).sum() / var_s
    t = mu_d - scale * rot @ mu_s
    return np.hstack([scale * rot, t[:, None]])


def five_points(shape68: np.ndarray) -> np.ndarray:
    """ArcFace's five points from dlib's 68: left eye centre, right eye centre, nose tip, mouth corners."""
    p = np.asarray(shape68, np.float64)
    return np.stack([p[36:42].mean(0), p[42:48].mean(0), p[30], p[48], p[54]])


def warp_to_template(rgb: np.ndarray, points5: np.ndarray) -> np.ndarray:
    m = similarity_transform(points5, template.landmarks())
    w, h = template.size()
    return cv2.warpAffine(rgb, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def model_path(name: str) -> str:
    """Path of a model file shipped by the ``face_recognition_models`` package."""
    spec = importlib.util.find_spec("face_recognition_models")
    if spec is None or spec.origin is None:
        raise ImportError("face alignment needs dlib and its models: pip install 'occgen[faces]'")
    path = os.path.join(os.path.dirname(spec.origin), "models", name)
    if not os.path.isfile(path):
        raise ImportError(f"face_recognition_models has no {name}")
    return path


@lru_cache(maxsize=1)
def _dlib_models():
    try:
        import dlib
    except ImportError:
        raise ImportError("face alignment needs dlib: pip install 'occgen[faces]'") from None
    return dlib.get_frontal_face_detector(), dlib.shape_predictor(model_path("shape_predictor_68_face_landmarks.dat"))


@lru_cache(maxsize=1)
def _cnn_detector():
    import dlib

    return dlib.cnn_face_detection_model_v1(model_path("mmod_human_face_detector.dat"))


#: how a face was found: by the HOG detector, by the CNN detector, or assumed at the centre
PATHS = ("hog", "cnn", "centre")
#: the side of the centre box, as a fraction of the photo's shorter side
CENTRE_BOX = 1 / 3


def locate_face(rgb: np.ndarray, upsample: int = 1, centre_fallback: bool = False) -> tuple[np.ndarray, str]:
    """The 68 landmarks of the chosen face in ``rgb`` and how it was found (one of :data:`PATHS`);
    :class:`NoFace` when no detector finds one and ``centre_fallback`` is off."""
    _, points, how = find_face(rgb, upsample, centre_fallback)
    return points, how


def find_face(rgb: np.ndarray, upsample: int = 1, centre_fallback: bool = False
              ) -> tuple[tuple[int, int, int, int], np.ndarray, str]:
    """The chosen face in ``rgb``: its box (left, top, right, bottom), its 68 landmarks and how it
    was found.  Of several faces, the one nearest the centre among those at least half the size
    of the largest."""
    import dlib

    detector, predictor = _dlib_models()
    h, w = rgb.shape[:2]
    rects, how = list(detector(rgb, upsample)), "hog"
    if not rects:
        rects, how = [d.rect for d in _cnn_detector()(rgb, upsample)], "cnn"
    if rects:
        largest = max(r.area() for r in rects)
        big = [r for r in rects if r.area() >= 0.5 * largest]
        centre = np.array([w / 2, h / 2])
        rect = min(big, key=lambda r: np.hypot(*(np.array([r.center().x, r.center().y]) - centre)))
    elif centre_fallback:
        half = CENTRE_BOX * min(w, h) / 2
        rect, how = dlib.rectangle(int(w / 2 - half), int(h / 2 - half), int(w / 2 + half), int(h / 2 + half)), "centre"
    else:
        raise NoFace("no face found (HOG and CNN detectors)")
    box = (int(rect.left()), int(rect.top()), int(rect.right()), int(rect.bottom()))
    shape = predictor(rgb, dlib.rectangle(*box))
    return box, np.array([[shape.part(i).x, shape.part(i).y] for i in range(68)], np.float64), how


def detect_landmarks(rgb: np.ndarray, upsample: int = 1) -> np.ndarray:
    """The 68 landmarks of the chosen face in ``rgb``; :class:`NoFace` when there is none."""
    return locate_face(rgb, upsample)[0]


def align(rgb: np.ndarray) -> np.ndarray:
    """The canonical 112x112 RGB crop of the chosen face in an unaligned photo."""
    return warp_to_template(rgb, five_points(detect_landmarks(rgb)))


def canonical_with_path(rgb: np.ndarray, centre_fallback: bool = False) -> tuple[np.ndarray, str]:
    """The canonical crop and how it was made: ``aligned`` (the photo already was the crop) or
    one of :data:`PATHS`."""
    w, h = template.size()
    if rgb.shape[:2] == (h, w):
        return rgb, "aligned"
    points, how = locate_face(rgb, centre_fallback=centre_fallback)
    return warp_to_template(rgb, five_points(points)), how


def canonical(rgb: np.ndarray) -> np.ndarray:
    """Pass an already aligned 112x112 crop through; align anything else."""
    w, h = template.size()
    if rgb.shape[:2] == (h, w):
        return rgb
    return align(rgb)
