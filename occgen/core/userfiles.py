"""Reading a user's files safely: regular files only, within a size bound that fits their kind,
text with or without a byte-order mark, and JSON that cannot crash the reader.

Every file a user names (a photo, a face, a pair or identity list, an annotation file, a
checkpoint, a model, a manifest) is read through here.  A FIFO, a character device or a socket
(or a symlink to one) is refused in one line and never opened for reading, so no command waits
forever on a pipe or reads an endless device until memory runs out.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import stat
from pathlib import Path

from .errors import InputError

#: the largest file of each kind that occgen reads (bytes)
LIMITS = {
    "photo": 256 << 20,
    "face": 256 << 20,
    "list": 512 << 20,
    "annotations": 16 << 30,
    "checkpoint": 8 << 30,
    "model": 8 << 30,
    "manifest": 256 << 20,
    "shard": 64 << 30,
    "face source": 1 << 42,
}

_SPECIAL = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
            (stat.S_ISSOCK, "a socket"), (stat.S_ISDIR, "a folder"))


class UnsafeFile(InputError):
    """A file that occgen will not read: not a regular file, or larger than its kind allows."""


def _what(mode: int) -> str | None:
    for test, name in _SPECIAL:
        if test(mode):
            return name
    return None if stat.S_ISREG(mode) else "not a regular file"


def check_regular(path: str | os.PathLike, kind: str) -> os.stat_result:
    """The ``stat`` of ``path`` (its target, for a symlink), which must be a regular file within
    the bound of ``kind``; :class:`UnsafeFile` naming it otherwise.  Nothing is opened.  A file
    that cannot be reached at all (missing, no permission) raises the ``OSError`` as it is."""
    st = os.stat(path)
    _check(path, kind, st)
    return st


def _check(path, kind: str, st: os.stat_result) -> None:
    what = _what(st.st_mode)
    if what is not None:
        raise UnsafeFile(f"{path} is {what}, not a regular file; occgen reads {kind} files only from regular files")
    limit = LIMITS[kind]
    if st.st_size > limit:
        raise UnsafeFile(f"{path} is {st.st_size:,} bytes, over the {limit:,}-byte bound for a {kind} file")


def open_regular(path: str | os.PathLike, kind: str) -> io.BufferedReader:
    """``path`` opened for reading in binary, once it is known to be a regular file within the
    bound of ``kind``.  The open itself never blocks (``O_NONBLOCK``), and the check is made on
    the file opened (``fstat``), so a file swapped for a FIFO in between is still refused."""
    check_regular(path, kind)
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        _check(path, kind, os.fstat(fd))
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return os.fdopen(fd, "rb")


def read_bytes(path: str | os.PathLike, kind: str) -> bytes:
    """The whole of a regular file of ``kind``, never more than its bound."""
    limit = LIMITS[kind]
    with open_regular(path, kind) as f:
        size = os.fstat(f.fileno()).st_size
        parts = [f.read(size + 1)]
        total = len(parts[0])
        while total > size and total <= limit:  # it grows while being read: go on, to the bound
            more = f.read(min(1 << 20, limit + 1 - total))
            if not more:
                break
            parts.append(more)
            total += len(more)
    data = parts[0] if len(parts) == 1 else b"".join(parts)
    if len(data) > limit:
        raise UnsafeFile(f"{path} is over the {limit:,}-byte bound for a {kind} file")
    return data


def decode_text(data: bytes, name) -> str:
    """UTF-8 text with or without a byte-order mark (a BOM is never part of the first line)."""
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise InputError(f"{name} is not UTF-8 text (byte {e.start}: {e.reason})") from None


def read_lines(path: str | os.PathLike, kind: str = "list") -> list[str]:
    """The lines of a UTF-8 text file (a byte-order mark dropped)."""
    return decode_text(read_bytes(path, kind), path).splitlines()


#: how deep JSON may nest: far more than any occgen or COCO file needs, far less than Python's stack
MAX_JSON_DEPTH = 64


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not a JSON number")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"the number {text[:40]} is out of range")
    return value


_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"')


def _depth(data: bytes) -> int:
    """The deepest nesting of brackets outside strings, found without parsing (strings dropped by
    a regular expression, then the brackets' running sum in NumPy)."""
    import numpy as np

    codes = np.frombuffer(_STRING.sub(b'""', data), np.uint8)
    steps = (np.isin(codes, (0x5B, 0x7B)).astype(np.int64) - np.isin(codes, (0x5D, 0x7D)))
    return int(np.cumsum(steps).max(initial=0))


def parse_json(data: bytes | str, name, finite: bool = True) -> object:
    """JSON from ``data`` (a byte-order mark allowed), with one-line errors: not JSON, nested
    deeper than :data:`MAX_JSON_DEPTH`, or a number that is not finite (``NaN``, ``Infinity``,
    ``1e999``)."""
    raw = data if isinstance(data, bytes) else data.encode("utf-8", "surrogatepass")
    # the C parser stops deep nesting with a RecursionError itself; small files (manifests,
    # configs, reports) are held to a much shallower depth, which code that walks them relies on
    if len(raw) <= 16 << 20 and _depth(raw) > MAX_JSON_DEPTH:
        raise InputError(f"{name}: JSON nested deeper than {MAX_JSON_DEPTH} levels")
    data = decode_text(raw, name) if isinstance(data, bytes) else data.removeprefix("\ufeff")
    try:
        if not finite:  # the caller checks each number where it is used (COCO records are counted, not fatal)
            return json.loads(data)
        return json.loads(data, parse_constant=_refuse_constant, parse_float=_finite_float)
    except RecursionError:
        raise InputError(f"{name}: JSON nested too deeply") from None
    except ValueError as e:
        raise InputError(f"{name} is not valid JSON ({e})") from None


def load_json(path: str | os.PathLike, kind: str, finite: bool = True) -> object:
    """A JSON file of ``kind`` read safely (see :func:`read_bytes` and :func:`parse_json`)."""
    return parse_json(read_bytes(path, kind), Path(path), finite)
