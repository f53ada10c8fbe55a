"""COCO instance annotations: the file read and checked, photos planned, masks decoded, and the
mask geometry that ``extract`` filters on (blobs, tight boxes, trimming to a coverage).

See ``docs/extract.md`` for the trimming rule.
"""

from __future__ import annotations

import math
import os

import cv2
import numpy as np
from pycocotools import mask as mask_utils

from .. import storage
from ..core import userfiles
from ..core.errors import InputError, OccgenError
from . import rle


class CocoFormatError(OccgenError, ValueError):
    """The annotation file is not COCO instances; the message names what is wrong."""


class BadMask(ValueError):
    """A segmentation that cannot be decoded; the message is the reason."""



# ---------------------------------------------------------------------------------------------
# the annotation file

def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


#: the largest photo side and area an annotation file may declare: what pycocotools and OpenCV
#: are given is checked against these first (an absurd size must never reach native code)
MAX_SIDE = 65_535
MAX_AREA = 100_000_000  # occgen.core.imageio.MAX_PIXELS


def _is_size(v) -> bool:
    return _is_int(v) and 0 < v <= MAX_SIDE


def load_coco(path: str | os.PathLike) -> dict:
    """Read a COCO instances file and check every record that the whole run depends on.

    File-level problems stop the run with a :class:`CocoFormatError` naming the record (its index
    and id) and the field: not JSON, a missing list, an image without a positive integer width and
    height or a file name, duplicate image, category or annotation ids, an annotation without an
    integer id.  An annotation's own problems are left for :func:`plan_photos`, which counts each
    and skips it.
    """
    try:
        data = userfiles.parse_json(storage.read_member(path, "annotations"), path, finite=False)
    except (FileNotFoundError, storage.NotFound):
        raise CocoFormatError(f"{path}: no such file") from None
    except userfiles.UnsafeFile:
        raise
    except (storage.StorageError, InputError) as e:
        raise CocoFormatError(str(e)) from None
    return _checked_coco(data, path)


def _checked_coco(data, path) -> dict:
    if not isinstance(data, dict):
        raise CocoFormatError(f"{path}: top level is {type(data).__name__}, expected a COCO object")
    for key in ("images", "annotations", "categories"):
        if key not in data:
            hint = " (a captions or keypoints-only file?)" if key == "categories" else ""
            raise CocoFormatError(f"{path}: no {key!r} list; not a COCO instances file{hint}")
        if not isinstance(data[key], list):
            raise CocoFormatError(f"{path}: {key!r} is {type(data[key]).__name__}, expected a list")
    if not data["images"]:
        raise CocoFormatError(f"{path}: 'images' is empty")

    def fail(kind: str, index: int, record, field: str, why: str):
        rid = record.get("id") if isinstance(record, dict) else None
        raise CocoFormatError(f"{path}: {kind}[{index}] (id {rid!r}): {field!r} {why}")

    seen: set[int] = set()
    for i, img in enumerate(data["images"]):
        if not isinstance(img, dict):
            fail("images", i, img, "entry", "is not an object")
        if not _is_int(img.get("id")):
            fail("images", i, img, "id", "is missing or not an integer")
        if not isinstance(img.get("file_name"), str) or not img["file_name"]:
            fail("images", i, img, "file_name", "is missing or not a non-empty string")
        for field in ("width", "height"):
            if not _is_size(img.get(field)):
                fail("images", i, img, field, f"is missing or not an integer from 1 to {MAX_SIDE}")
        if img["width"] * img["height"] > MAX_AREA:
            fail("images", i, img, "width", f"x height is over the {MAX_AREA:,}-pixel limit")
        if img["id"] in seen:
            fail("images", i, img, "id", "repeats an earlier image's id")
        seen.add(img["id"])
    seen = set()
    for i, cat in enumerate(data["categories"]):
        if not isinstance(cat, dict) or not _is_int(cat.get("id")):
            fail("categories", i, cat, "id", "is missing or not an integer")
        if not isinstance(cat.get("name"), str):
            fail("categories", i, cat, "name", "is missing or not a string")
        if cat["id"] in seen:
            fail("categories", i, cat, "id", "repeats an earlier category's id")
        seen.add(cat["id"])
    seen = set()
    segmented = 0
    for i, ann in enumerate(data["annotations"]):
        if not isinstance(ann, dict) or not _is_int(ann.get("id")):
            fail("annotations", i, ann, "id", "is missing or not an integer")
        if ann["id"] in seen:
            fail("annotations", i, ann, "id", "repeats an earlier annotation's id")
        seen.add(ann["id"])
        segmented += "segmentation" in ann
    if data["annotations"] and not segmented:
        raise CocoFormatError(f"{path}: annotations have no 'segmentation'; "
                              "not an instances file (captions or keypoints?)")
    return data


#: why an annotation record is skipped before its mask is looked at (see :func:`plan_photos`)
RECORD_REASONS = ("malformed_record", "unknown_image", "unknown_category", "bad_box")


def check_annotation(ann: dict, images: dict, categories: dict) -> tuple[str, str] | None:
    """``(reason, detail)`` when the annotation cannot be used, else None."""
    for field in ("image_id", "category_id"):
        if not _is_int(ann.get(field)):
            return "malformed_record", f"{field!r} is missing or not an integer"
    if "iscrowd" in ann and not (_is_int(ann["iscrowd"]) and ann["iscrowd"] in (0, 1)):
        return "malformed_record", "'iscrowd' is not 0 or 1"
    if "area" in ann and not (isinstance(ann["area"], (int, float)) and not isinstance(ann["area"], bool)
                              and math.isfinite(ann["area"])):
        return "malformed_record", "'area' is not a finite number"
    if "segmentation" not in ann:
        return "malformed_record", "'segmentation' is missing"
    bbox = ann.get("bbox")
    if not isinstance(bbox, list) or len(bbox) != 4 or \
            not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in bbox):
        return "malformed_record", "'bbox' is not four numbers"
    if ann["image_id"] not in images:
        return "unknown_image", "image_id not among the file's images"
    if ann["category_id"] not in categories:
        return "unknown_category", "category_id not among the file's categories"
    if not all(math.isfinite(v) for v in bbox):
        return "bad_box", "non-finite box"
    if min(bbox) < 0:
        return "bad_box", "negative box"
    if max(bbox) > 2 * MAX_SIDE:
        return "bad_box", "box far larger than any photo"
    return None


def plan_photos(coco: dict) -> tuple[list[dict], list[tuple[str, str, int]]]:
    """Group the usable instances by photo, in image-id order.

    Returns ``(photos, skipped)``: each photo is ``{"image_id", "file_name", "width", "height",
    "anns"}`` with its annotations in id order; ``skipped`` lists ``(reason, detail, ann_id)`` for
    every annotation :func:`check_annotation` refuses, in id order.
    """
    by_image: dict[int, list[dict]] = {}
    images = {img["id"]: img for img in coco["images"]}
    categories = {c["id"]: c for c in coco["categories"]}
    skipped = []
    for ann in coco["annotations"]:
        problem = check_annotation(ann, images, categories)
        if problem is None:
            by_image.setdefault(ann["image_id"], []).append(ann)
        else:
            skipped.append((*problem, ann["id"]))
    photos = []
    for image_id in sorted(by_image):
        img = images[image_id]
        photos.append({"image_id": image_id, "file_name": img["file_name"],
                       "width": img["width"], "height": img["height"],
                       "anns": sorted(by_image[image_id], key=lambda a: a["id"])})
    return photos, sorted(skipped, key=lambda s: s[2])


# ---------------------------------------------------------------------------------------------
# masks and trimming

#: polygons with more vertices are refused (counted as bad_mask) before the self-intersection test
MAX_POLYGON_VERTICES = 20_000
_BLOCK = 1024


def self_intersects(points: np.ndarray) -> bool:
    """Whether two non-adjacent edges of the closed polygon ``points`` (n, 2) properly cross.

    Edge ``i`` runs from vertex ``i`` to vertex ``i + 1``.  Edges ``i`` and ``j`` cross when each
    one's end points lie strictly on opposite sides of the other.  The test goes block by block
    (1,024 edges against 1,024), so its memory stays a few MB whatever the polygon's size.
    """
    n = len(points)
    if n < 4:
        return False
    ring = np.concatenate([points, points[:1]])  # vertex 0 again at the end
    a, d = ring[:-1], ring[1:] - ring[:-1]

    def splits(rows: slice, cols: slice) -> np.ndarray:
        """``[i, j]``: edge i (of ``rows``) separates the two ends of edge j (of ``cols``)."""
        ends = ring[cols.start:cols.stop + 1]
        rel_x = ends[None, :, 0] - a[rows, None, 0]
        rel_y = ends[None, :, 1] - a[rows, None, 1]
        turn = np.sign(d[rows, None, 0] * rel_y - d[rows, None, 1] * rel_x)
        return turn[:, :-1] * turn[:, 1:] < 0

    for r0 in range(0, n, _BLOCK):
        rows = slice(r0, min(n, r0 + _BLOCK))
        for c0 in range(r0, n, _BLOCK):
            cols = slice(c0, min(n, c0 + _BLOCK))
            crosses = splits(rows, cols) & splits(cols, rows).T
            i = np.arange(rows.start, rows.stop)[:, None]
            j = np.arange(cols.start, cols.stop)[None, :]
            crosses &= j >= i + 2  # neither the same edge nor neighbours
            crosses &= ~((i == 0) & (j == n - 1))  # the first and last edges share a vertex
            if crosses.any():
                return True
    return False


def decode_mask(segmentation, height: int, width: int) -> tuple[np.ndarray, int, int]:
    """Decode a COCO segmentation (polygons, uncompressed or compressed RLE).

    Returns ``(mask, x, y)``: a uint8 0/1 mask of the object's tight box and the box's top-left
    corner in image pixels.  Polygons are rasterised by pycocotools at the full image size, exactly
    as COCO's own ``annToMask``; the run-length result is then decoded only inside the tight box
    (:mod:`occgen.inputs.rle`), which is much cheaper than a full-image mask for the small objects of
    large photos.
    """
    if isinstance(segmentation, list):
        if not segmentation:
            raise BadMask("empty polygon list")
        polys = []
        for poly in segmentation:
            if not isinstance(poly, list) or not poly:
                raise BadMask("empty polygon")
            if len(poly) % 2 or len(poly) < 6:
                raise BadMask(f"polygon with {len(poly)} coordinates (needs an even number, at least 6)")
            try:
                coords = np.asarray(poly, dtype=np.float64)
            except (TypeError, ValueError):
                raise BadMask("polygon with non-numeric coordinates") from None
            if not np.all(np.isfinite(coords)):
                raise BadMask("polygon with non-finite coordinates")
            xs, ys = coords[0::2], coords[1::2]
            # coordinates far outside the photo would overflow pycocotools' integer rasteriser
            if xs.min() < -width or xs.max() > 2 * width or ys.min() < -height or ys.max() > 2 * height:
                raise BadMask("polygon coordinates far outside the photo")
            if len(coords) // 2 > MAX_POLYGON_VERTICES:
                raise BadMask(f"polygon of {len(coords) // 2} vertices, over the {MAX_POLYGON_VERTICES} vertex limit")
            if self_intersects(coords.reshape(-1, 2)):
                raise BadMask("self-intersecting polygon")
            polys.append(coords)
        merged = mask_utils.merge(mask_utils.frPyObjects(polys, height, width))
        runs = rle.counts_from_string(merged["counts"])
    elif isinstance(segmentation, dict):
        size = segmentation.get("size")
        counts = segmentation.get("counts")
        if not isinstance(size, list) or len(size) != 2 or counts is None or not all(_is_int(v) for v in size):
            raise BadMask("RLE without an integer 'size' or without 'counts'")
        if [size[0], size[1]] != [height, width]:
            raise BadMask(f"RLE size {size} differs from the image's [{height}, {width}]")
        if isinstance(counts, list):
            try:
                runs = np.asarray(counts, dtype=np.int64)
            except (TypeError, ValueError, OverflowError):
                raise BadMask("uncompressed RLE with non-integer counts") from None
            if runs.ndim != 1:
                raise BadMask("uncompressed RLE counts are not a flat list")
        elif isinstance(counts, (str, bytes)):
            try:
                runs = rle.counts_from_string(counts)
            except rle.BadRle as e:
                raise BadMask(str(e)) from None
        else:
            raise BadMask("RLE counts are neither a list nor a string")
    else:
        raise BadMask(f"segmentation is {type(segmentation).__name__}")
    try:
        return rle.decode_window(runs, height, width)
    except rle.BadRle as e:
        raise BadMask(str(e)) from None


def count_blobs(mask: np.ndarray) -> int:
    """Number of external contours of a 0/1 mask (8-connected pieces)."""
    contours, _ = cv2.findContours(mask.astype(np.uint8, copy=False), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return len(contours)


def tight_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1), end-exclusive, of the nonzero pixels."""
    ys = np.flatnonzero(mask.any(axis=1))
    xs = np.flatnonzero(mask.any(axis=0))
    return int(xs[0]), int(ys[0]), int(xs[-1]) + 1, int(ys[-1]) + 1


def trim_to_coverage(mask: np.ndarray, min_coverage: float, min_kept: float = 0.0
                     ) -> tuple[int, int, int, int] | None:
    """The crop (x0, y0, x1, y1) of ``mask`` that the trimming rule keeps, or None.

    Start from the tight box of the object.  While the object covers less than ``min_coverage`` of
    the box, remove the one edge line (top row, bottom row, left column or right column) that has
    the smallest fraction of object pixels; ties go top, bottom, left, right.  Give up (None) when
    the object pixels left would fall below ``min_kept`` of the whole object, or the box would
    become a single line.
    """
    x0, y0, x1, y1 = tight_box(mask)
    whole = int(np.count_nonzero(mask))
    if whole >= min_coverage * (x1 - x0) * (y1 - y0):
        return x0, y0, x1, y1
    # Sums of the four edge lines, kept up to date as lines are removed: removing a row takes one
    # pixel off each side column and brings in one new row, and so on.
    at = cv2.integral(mask.astype(np.uint8, copy=False), sdepth=cv2.CV_32S).item  # at(y, x)
    px = mask.item

    def total(ax0, ay0, ax1, ay1):
        return at(ay1, ax1) - at(ay0, ax1) - at(ay1, ax0) + at(ay0, ax0)

    top, bottom = total(x0, y0, x1, y0 + 1), total(x0, y1 - 1, x1, y1)
    left, right = total(x0, y0, x0 + 1, y1), total(x1 - 1, y0, x1, y1)
    floor = min_kept * whole
    inside = whole
    while inside < min_coverage * (x1 - x0) * (y1 - y0):
        w, h = x1 - x0, y1 - y0
        # the line with the smallest fraction; a row's sum is over w pixels, a column's over h,
        # so fractions are compared exactly as row_sum * h against column_sum * w
        if h > 1:
            side, row = (0, top) if top <= bottom else (1, bottom)
            if w > 1:
                column_side, column = (2, left) if left <= right else (3, right)
                if column * w < row * h:
                    side = column_side
        elif w > 1:
            side = 2 if left <= right else 3
        else:
            return None
        if side == 0:
            inside -= top
            left -= px(y0, x0)
            right -= px(y0, x1 - 1)
            y0 += 1
            top = total(x0, y0, x1, y0 + 1)
        elif side == 1:
            inside -= bottom
            left -= px(y1 - 1, x0)
            right -= px(y1 - 1, x1 - 1)
            y1 -= 1
            bottom = total(x0, y1 - 1, x1, y1)
        elif side == 2:
            inside -= left
            top -= px(y0, x0)
            bottom -= px(y1 - 1, x0)
            x0 += 1
            left = total(x0, y0, x0 + 1, y1)
        else:
            inside -= right
            top -= px(y0, x1 - 1)
            bottom -= px(y1 - 1, x1 - 1)
            x1 -= 1
            right = total(x1 - 1, y0, x1, y1)
        if inside < floor or (x1 - x0) < 2 or (y1 - y0) < 2:
            return None
    return x0, y0, x1, y1


