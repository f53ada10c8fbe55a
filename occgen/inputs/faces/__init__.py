"""Face sources: each yields (face id, identity, aligned 112x112 RGB face) behind one interface.

* :class:`~occgen.inputs.faces.folder.FolderFaces`: an image folder in the identity layout
  ``Name/Name_0001.jpg`` (LFW, CASIA-WebFace, VGGFace2);
* :class:`~occgen.inputs.faces.recordio.RecordIOFaces`: insightface ``train.rec`` + ``train.idx``;
* :class:`~occgen.inputs.faces.tsv.TsvFaces`: MS-Celeb-1M ``FaceImageCroppedWithAlignment.tsv``.

Crops that are already 112x112 pass through as aligned; anything else is aligned with dlib
(:mod:`occgen.inputs.faces.align`).  A crop that is already a 112x112 colour JPEG keeps its own bytes
(:attr:`FaceRecord.jpeg`), so compose stores it as it came, without a second JPEG generation.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Protocol

import numpy as np

from ... import storage
from ...core import imageio
from ...core.errors import InputError, OccgenError
from ...core.registry import Registry
from . import align

#: the face sources by name, each a module with ``open_source(location) -> FaceSource``; a plug-in
#: adds one in the ``occgen.face_sources`` entry-point group, or with ``FACE_SOURCES.register``
FACE_SOURCES = Registry("face source", "occgen.face_sources", {
    "folder": "occgen.inputs.faces.folder", "recordio": "occgen.inputs.faces.recordio", "tsv": "occgen.inputs.faces.tsv"})
FORMATS = ("folder", "recordio", "tsv")  # the built-in ones, which detect_format tells apart


class BadFace(OccgenError, ValueError):
    """A face that could not be used; the message is the one-line reason.

    ``index`` is the face's index in its source when known (streaming readers set it).
    """

    def __init__(self, message: str, index: int | None = None, reason: str | None = None):
        super().__init__(message)
        self.index = index
        #: the kind of failure, without face ids or byte counts: what the counters are keyed by
        self.reason = reason or message

    @classmethod
    def wrap(cls, where: str, error: Exception, index: int | None = None, suffix: str = "") -> "BadFace":
        """``error`` prefixed with where it happened, keeping its reason."""
        reason = getattr(error, "reason", None) or str(error).split(": ")[0]
        return cls(f"{where}: {error}{suffix}", index, reason)

    def __reduce__(self):
        return (type(self), (str(self), self.index, self.reason))


@dataclass
class FaceRecord:
    index: int
    face_id: str
    identity: str
    image: np.ndarray  # (112, 112, 3) uint8 RGB, aligned
    #: the source bytes when they already are the aligned crop as a plain colour JPEG (``image`` is
    #: their decoding); None when the face was aligned, converted or came in another format
    jpeg: bytes | None = None


class FaceSource(Protocol):
    format: str

    def __len__(self) -> int: ...

    def fingerprint(self) -> str:
        """What identifies the source's files (names, sizes, modification times), for resume."""

    def identity(self, index: int) -> str:
        """The identity of face ``index``, without decoding it."""

    def get(self, index: int) -> FaceRecord:
        """Face ``index``, decoded and aligned; raises :class:`BadFace`."""

    def __iter__(self) -> Iterator[FaceRecord | BadFace]:
        """Every face in order, streaming; unusable ones come as :class:`BadFace` with ``index``."""


def to_canonical(data: bytes) -> np.ndarray:
    """Decode photo bytes and return the aligned 112x112 crop; :class:`BadFace` on failure."""
    try:
        rgb = imageio.decode_rgb(data)
    except imageio.BadImage as e:
        raise BadFace.wrap("photo", e) from None
    try:
        return align.canonical(rgb)
    except align.NoFace as e:
        raise BadFace.wrap("photo", e) from None


def face_record(index: int, face_id: str, identity: str, data: bytes) -> FaceRecord:
    """The record of a face from its photo bytes (see :func:`to_canonical`); ``jpeg`` is set when
    the bytes pass through unchanged.  Raises :class:`BadFace`."""

    image = to_canonical(data)
    w, h = image.shape[1], image.shape[0]
    passes = imageio.sniff_format(data) == "jpeg" and imageio.probe(data) == (w, h, "") \
        and b"Exif\x00\x00" not in data[:65536]  # an EXIF orientation would turn it in some readers
    return FaceRecord(index, face_id, identity, image, data if passes else None)


def detect_format(location) -> str:
    """The built-in format of the face source at ``location`` (a path or a URL): by its name's
    suffix, else a folder (or prefix) that holds ``train.rec`` is a RecordIO, any other an image
    folder."""
    text = str(location).rstrip("/")
    if text.endswith((".tsv", ".txt")):
        return "tsv"
    if text.endswith(".rec"):
        return "recordio"
    folder = storage.folder(location)
    if folder.exists():
        train = folder.entry("train.rec")
        return "recordio" if train is not None and train.kind == "file" else "folder"
    head, name = storage.split(location)
    if storage.folder(head).entry(name) is None:
        raise InputError(f"face source {location} does not exist")
    raise InputError(f"cannot tell the format of {location}; name it with --faces-format ({', '.join(FORMATS)})")


def open_faces(path: str | Path, fmt: str | None = None) -> FaceSource:
    """Open a face source, detecting its format unless ``fmt`` names it (one of
    :data:`FACE_SOURCES`: each a module whose ``open_source(path)`` opens it)."""
    fmt = fmt or detect_format(path)
    if fmt not in FACE_SOURCES.names():
        raise InputError(f"unknown face format {fmt!r} (one of {', '.join(FACE_SOURCES.names())})")
    return FACE_SOURCES.get(fmt).open_source(path)
