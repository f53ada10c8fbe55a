"""Verification protocols: each yields its pairs in file order with same/different labels.

``lfw``
    ``pairs.txt``: a header (``folds pairs``, or one number), then ``name n1 n2`` for a matched
    pair and ``name1 n1 name2 n2`` for a mismatched one; images in ``Name/Name_0001.jpg``.
``cplfw``
    ``Name_N.jpg label`` lines, two per pair (label 1 same, 0 different), with or without a header
    line; images in one folder (or ``Name/`` subfolders).
``bin``
    insightface's ``.bin``: a pickle of (encoded images, issame list), two images per pair.  It is
    read with a restricted unpickler that admits only bytes, lists, tuples, bools and numpy arrays
    of those; anything else is refused before it can run.
"""

from __future__ import annotations

import io
import math
import os
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import storage
from ..core import userfiles
from ..core.errors import InputError, OccgenError, first_line


class ProtocolError(OccgenError, ValueError):
    """A pair list that cannot be read."""


@dataclass(frozen=True)
class Face:
    """One image of a pair: a path, or the encoded bytes of a ``.bin``."""

    key: str
    path: str | None = None
    data: bytes | None = None

    def read(self) -> bytes:
        """The image's bytes: from the ``.bin``, or the photo at its path or URL."""
        if self.data is not None:
            return self.data
        return storage.read_member(self.path, "photo")


@dataclass(frozen=True)
class Pair:
    first: Face
    second: Face
    same: bool


class Pairs(list):
    """The pairs of a protocol file, in file order; ``skipped`` lists the lines that could not be
    read, each with its reason (they are reported, and the rest is evaluated)."""

    def __init__(self, pairs=(), skipped=()):
        super().__init__(pairs)
        self.skipped = list(skipped)
        self.warnings: list[str] = []


def _nonempty(pairs: Pairs, path: str) -> Pairs:
    if not pairs:
        raise ProtocolError(f"{path}: no readable pair" + (f" ({pairs.skipped[0]})" if pairs.skipped else ""))
    return pairs


def _lfw_path(images: str, name: str, number: str) -> Face:
    key = f"{name}/{name}_{int(number):04d}.jpg"
    return Face(key, os.path.join(images, key))


def read_lfw(pairs_path: str, images: str) -> list[Pair]:
    lines = read_text_lines(pairs_path)
    if not lines:
        raise ProtocolError(f"{pairs_path} is empty")
    header = lines[0].split()
    if not header or not all(h.isdigit() for h in header) or len(header) > 2:
        raise ProtocolError(f"{pairs_path}: the first line should be 'folds pairs_per_fold', not {lines[0]!r}")
    pairs = Pairs()
    for n, line in enumerate(lines[1:], start=2):
        f = line.split()
        if not f:
            continue
        if len(f) == 3 and f[1].isdigit() and f[2].isdigit():
            pairs.append(Pair(_lfw_path(images, f[0], f[1]), _lfw_path(images, f[0], f[2]), True))
        elif len(f) == 4 and f[1].isdigit() and f[3].isdigit():
            pairs.append(Pair(_lfw_path(images, f[0], f[1]), _lfw_path(images, f[2], f[3]), False))
        else:
            pairs.skipped.append(f"line {n}: expected 'name n1 n2' or 'name1 n1 name2 n2', got {line[:80]!r}")
    if len(header) == 2:
        want = int(header[0]) * int(header[1]) * 2
        if want != len(pairs) + len(pairs.skipped):
            pairs.skipped.append(f"header promises {header[0]} folds of {header[1]}+{header[1]} pairs ({want}), "
                                 f"the file has {len(pairs) + len(pairs.skipped)}")
    return _nonempty(pairs, pairs_path)


def _cplfw_face(images: storage.Folder, name: str, present: set[str]) -> Face:
    """A CPLFW image, in the folder itself or in its person's subfolder; ``present``: the names in
    the images folder (from one listing)."""
    if name not in present:
        nested = f"{name.rsplit('_', 1)[0]}/{name}"
        if nested in present:
            return Face(name, images.where(nested))
    return Face(name, images.where(name))


def read_cplfw(list_path: str, images: str) -> list[Pair]:
    images = storage.folder(images)
    present = {e.name for e in images.tree(2, follow_links=True)} if images.exists() else set()  # missing: per face
    rows = []  # (name, label or None when unreadable, line number, text)
    for n, line in enumerate(read_text_lines(list_path), start=1):
        f = line.split()
        if not f:
            continue
        ok = len(f) == 2 and f[1] in ("0", "1")
        if not ok and n == 1:  # a header line such as "name same_person"
            continue
        rows.append((f[0], (f[1] == "1") if ok else None, n, line))
    pairs = Pairs()
    if len(rows) % 2:
        pairs.skipped.append(f"{len(rows)} image lines, not two per pair: the last line {rows[-1][2]} is unpaired")
        rows = rows[:-1]
    for (a, la, na, ta), (b, lb, nb, tb) in zip(rows[::2], rows[1::2]):
        if la is None or lb is None:
            bad_n, bad_t = (na, ta) if la is None else (nb, tb)
            pairs.skipped.append(f"lines {na}-{nb}: line {bad_n} is not 'Name_N.jpg label': {bad_t[:80]!r}")
        elif la != lb:
            pairs.skipped.append(f"lines {na}-{nb}: the two lines of a pair disagree on the label")
        else:
            pairs.append(Pair(_cplfw_face(images, a, present), _cplfw_face(images, b, present), la))
    return _nonempty(pairs, list_path)


_ALLOWED = {("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
            ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
            ("numpy", "ndarray"), ("numpy", "dtype"), ("_codecs", "encode")}


class _RestrictedUnpickler(pickle.Unpickler):
    """Only the classes of :data:`_ALLOWED`, and no array larger than the pickle could fill: an
    array is made at its full size before its data is read, so a few bytes asking for a billion
    elements (objects, which numpy fills at once) would take gigabytes."""

    def __init__(self, file, size: int, **kwargs):
        super().__init__(file, **kwargs)
        self.size = size

    def find_class(self, module, name):
        if (module, name) not in _ALLOWED:
            raise ProtocolError(f"the pickle wants {module}.{name}; a .bin holds only bytes, lists, tuples, "
                                "bools and numpy arrays, so it was refused and nothing was run")
        found = super().find_class(module, name)
        if name != "_reconstruct":
            return found

        def reconstruct(subtype, shape, dtype, *rest):
            try:
                elements = math.prod(int(n) for n in (shape if isinstance(shape, tuple) else (shape,)))
            except (TypeError, ValueError):
                raise ProtocolError(f"an array of shape {shape!r}: not a shape") from None
            if elements > self.size:
                raise ProtocolError(f"an array of {elements:,} elements in a pickle of {self.size:,} bytes: "
                                    "more than its data could fill, so it was not made")
            return found(subtype, shape, dtype, *rest)
        return reconstruct


def _check_array(a: np.ndarray, path: str) -> None:
    if a.dtype.kind in "bS":
        return
    if a.dtype.kind == "O" and all(isinstance(v, (bytes, bool, np.bool_)) for v in a.ravel()):
        return
    if a.dtype.kind == "u" and a.dtype.itemsize == 1:  # an encoded image as a uint8 buffer
        return
    raise ProtocolError(f"{path}: numpy array of {a.dtype} is not bytes or bools")


def read_bin(path: str) -> list[Pair]:
    data = storage.read_member(path, "list")
    try:
        loaded = _RestrictedUnpickler(io.BytesIO(data), len(data), encoding="bytes").load()
    except ProtocolError as e:
        raise ProtocolError(f"{path}: {e}") from None
    except Exception as e:  # noqa: BLE001 - recorded, not fatal
        raise ProtocolError(f"{path}: not a readable .bin pickle ({type(e).__name__}: {first_line(e)})") from None
    if not isinstance(loaded, (tuple, list)) or len(loaded) != 2:
        raise ProtocolError(f"{path}: expected a pickle of (images, issame), got {type(loaded).__name__}")
    images, issame = loaded
    for part in (images, issame):
        if isinstance(part, np.ndarray):
            _check_array(part, path)
    images = [bytes(np.asarray(i).tobytes()) if isinstance(i, np.ndarray) else i for i in images]
    if not all(isinstance(i, bytes) for i in images):
        raise ProtocolError(f"{path}: the images are not all encoded bytes")
    if not all(isinstance(s, (bool, np.bool_)) for s in issame):
        bad = next(s for s in issame if not isinstance(s, (bool, np.bool_)))
        raise ProtocolError(f"{path}: the same/different flags must be booleans, found {type(bad).__name__} {bad!r}")
    issame = [bool(s) for s in issame]
    if len(images) != 2 * len(issame):
        raise ProtocolError(f"{path}: {len(images)} images for {len(issame)} pairs (expected two per pair)")
    return [Pair(Face(f"{2 * i}", data=images[2 * i]), Face(f"{2 * i + 1}", data=images[2 * i + 1]), s)
            for i, s in enumerate(issame)]


def read_text_lines(path: str) -> list[str]:
    """The lines of a text pair list (a byte-order mark dropped); :class:`ProtocolError` naming the
    file when it is not UTF-8."""
    try:
        return userfiles.decode_text(storage.read_member(path, "list"), path).splitlines()
    except storage.StorageError as e:
        raise ProtocolError(str(e)) from None
    except userfiles.UnsafeFile:
        raise
    except InputError as e:
        raise ProtocolError(str(e)) from None


#: the folds of every protocol's accuracy (insightface's protocol)
FOLDS = 10


def read_pairs(protocol: str, pairs: str, images: str | None = None, folds: int = FOLDS) -> Pairs:
    """The pairs of ``protocol`` (lfw, cplfw or bin), in file order, checked (:func:`check_pairs`)."""
    if protocol == "bin":
        found = Pairs(read_bin(pairs))
    elif images is None:
        raise ProtocolError(f"protocol {protocol} needs --images, the folder of its photos")
    elif protocol == "lfw":
        found = read_lfw(pairs, images)
    elif protocol == "cplfw":
        found = read_cplfw(pairs, images)
    else:
        raise ProtocolError(f"unknown protocol {protocol!r}: use lfw, cplfw or bin")
    return check_pairs(found, pairs, folds)


def check_pairs(pairs: Pairs, path: str, folds: int = FOLDS) -> Pairs:
    """Refuse a list too small for ``folds`` folds (each needs a same and a different pair to
    choose its threshold from); note in ``pairs.warnings`` repeated pairs and a list badly
    unbalanced between same and different pairs, which the report shows."""
    same = sum(p.same for p in pairs)
    different = len(pairs) - same
    if same < folds or different < folds:
        raise ProtocolError(f"{path}: {len(pairs)} pairs ({same} same, {different} different); the protocol's "
                            f"{folds} folds need at least {2 * folds} pairs, {folds} of each kind")
    seen: dict[tuple, int] = {}
    for p in pairs:
        key = tuple(sorted((p.first.key, p.second.key)))
        seen[key] = seen.get(key, 0) + 1
    repeats = sum(n - 1 for n in seen.values() if n > 1)
    if repeats:
        example = next(k for k, n in seen.items() if n > 1)
        pairs.warnings.append(f"{repeats} pairs repeat an earlier pair (for example {example[0]} / {example[1]}); "
                              "each is counted every time it appears")
    if min(same, different) < 0.4 * len(pairs):
        pairs.warnings.append(f"the pairs are unbalanced: {same} same and {different} different; accuracy then "
                              "rewards a threshold that favours the larger kind")
    return pairs


def write_lfw_pairs(path: str, images: str, people: list[str] | None = None, folds: int = 10, seed: int = 0) -> int:
    """Write an LFW-format ``pairs.txt`` for a ``Name/Name_NNNN.jpg`` folder: as many matched as
    mismatched pairs, drawn with ``seed`` among ``people`` (default: everyone), in ``folds`` folds
    of matched then mismatched pairs, as LFW's own file is laid out.  Returns the number of pairs."""
    import itertools
    import re

    people = sorted(people) if people else sorted(p.name for p in Path(images).iterdir() if p.is_dir())
    numbers = {}
    for person in people:
        found = [int(m.group(1)) for f in sorted((Path(images) / person).glob(f"{person}_*.jpg"))
                 if (m := re.fullmatch(re.escape(person) + r"_(\d+)\.jpg", f.name))]
        numbers[person] = found
    same = [(p, a, b) for p in people for a, b in itertools.combinations(numbers[p], 2)]
    diff = [(p, a, q, b) for p, q in itertools.combinations(people, 2) for a in numbers[p] for b in numbers[q]]
    per_fold = min(len(same), len(diff)) // folds
    if per_fold == 0:
        raise ProtocolError(f"{images}: too few photos for {folds} folds of matched and mismatched pairs")
    rng = np.random.default_rng(seed)
    same = [same[i] for i in rng.permutation(len(same))]
    diff = [diff[i] for i in rng.permutation(len(diff))]
    lines = [f"{folds}\t{per_fold}"]
    for f in range(folds):
        for pair in same[f * per_fold:(f + 1) * per_fold] + diff[f * per_fold:(f + 1) * per_fold]:
            lines.append("\t".join(str(x) for x in pair))
    Path(path).write_text("\n".join(lines) + "\n")
    return 2 * per_fold * folds
