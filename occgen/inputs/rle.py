"""COCO run-length masks, decoded straight into the object's tight box.

A COCO RLE lists, in column-major order over the whole image, the lengths of alternating runs of
0s and 1s, starting with 0s.  Its compressed form (the ``counts`` string of pycocotools) writes
each count in 5-bit groups as the characters ``chr(48 + g)``: bit 0x20 of a character says that
another group follows, bit 0x10 of the last group is the sign, and from the fourth count on each
is stored as the difference from the count two places before it.

pycocotools decodes a mask at the full image size, one byte at a time.  Extract needs only the
object's box, so :func:`decode_window` works from the runs: it finds the tight box of the
foreground runs and fills just that window.  The pixels are exactly those of ``pycocotools``'
``decode``.
"""

from __future__ import annotations

import numpy as np


class BadRle(ValueError):
    """Run-length data that does not describe a mask of the stated size; the message says why."""


def counts_from_string(counts: bytes | str) -> np.ndarray:
    """The run lengths (int64) of a compressed COCO RLE ``counts`` string."""
    if isinstance(counts, str):
        counts = counts.encode("ascii", "replace")
    chars = np.frombuffer(counts, np.uint8).astype(np.int64) - 48
    if chars.size == 0:
        raise BadRle("RLE counts string is empty")
    if chars.min() < 0 or chars.max() > 63:
        raise BadRle("RLE counts string has characters outside the COCO alphabet")
    more = (chars & 0x20) != 0
    if more[-1]:
        raise BadRle("RLE counts string ends inside a count")
    ends = np.flatnonzero(~more)
    starts = np.concatenate([[0], ends[:-1] + 1])
    lengths = ends - starts + 1
    if lengths.max() > 12:
        raise BadRle("RLE counts string holds a count too large for any image")
    position = np.arange(chars.size) - np.repeat(starts, lengths)
    values = np.add.reduceat((chars & 0x1F) << (5 * position), starts)
    negative = (chars[ends] & 0x10) != 0
    values = np.where(negative, values - (1 << (5 * lengths)), values)
    # from the fourth count on, each is the difference from the count two places before
    runs = values.copy()
    runs[1::2] = np.cumsum(values[1::2])
    runs[2::2] = np.cumsum(values[2::2])
    return runs


def decode_window(runs: np.ndarray, height: int, width: int) -> tuple[np.ndarray, int, int]:
    """The tight box of an RLE's foreground: ``(mask, x0, y0)``, mask a uint8 0/1 array.

    ``runs`` are the run lengths over the ``height`` x ``width`` image (column-major, 0s first).
    Raises :class:`BadRle` when they do not cover the image exactly, or the mask is empty.
    """
    runs = np.asarray(runs, dtype=np.int64)
    if runs.size and runs.min() < 0:
        raise BadRle("RLE has a negative run length")
    total = int(runs.sum())
    if total != height * width:
        raise BadRle(f"RLE covers {total} pixels, the image has {height * width}")
    ends = np.cumsum(runs)
    start, stop = (ends - runs)[1::2], ends[1::2]
    nonempty = stop > start
    start, stop = start[nonempty], stop[nonempty]
    if start.size == 0:
        raise BadRle("mask is empty")
    col0, row0 = np.divmod(start, height)
    col1, row1 = np.divmod(stop - 1, height)
    x0, x1 = int(col0.min()), int(col1.max()) + 1
    if (col1 > col0).any():  # a run wraps from the bottom of a column to the top of the next
        y0, y1 = 0, height
    else:
        y0, y1 = int(row0.min()), int(row1.max()) + 1
    box_h, box_w = y1 - y0, x1 - x0
    # each run is contiguous in the window's column-major order too: lay out the gaps and the runs
    first = (col0 - x0) * box_h + (row0 - y0)
    length = stop - start
    pieces = np.empty(2 * first.size + 1, np.int64)
    pieces[0] = first[0]
    pieces[2:-1:2] = first[1:] - (first[:-1] + length[:-1])
    pieces[1::2] = length
    pieces[-1] = box_h * box_w - (first[-1] + length[-1])
    values = np.zeros(pieces.size, np.uint8)
    values[1::2] = 1
    column_major = np.repeat(values, pieces)
    return np.ascontiguousarray(column_major.reshape(box_w, box_h).T), x0, y0
