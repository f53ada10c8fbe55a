"""MS-Celeb-1M TSV (``FaceImageCroppedWithAlignment.tsv``): one face per line, base64 JPEG.

Columns, tab-separated: Freebase MID (the identity), image search rank, image URL, page URL,
face id, face rectangle (base64), face data (base64 JPEG). The file is streamed; random access
uses an index of line offsets built by one pass over the file.
"""

from __future__ import annotations

import base64
import binascii
from typing import Iterator

import numpy as np

from ... import storage
from ...core import userfiles
from ...core.errors import InputError
from . import BadFace, FaceRecord, face_record

#: the longest line read (a face of 256 MB in base64): a file with a longer one is refused, not read
#: into memory whole
MAX_LINE = 350 << 20


def _lines(f, where):
    """The lines of the open file ``f`` (of ``where``), none longer than :data:`MAX_LINE`."""
    while True:
        line = f.readline(MAX_LINE + 1)
        if not line:
            return
        if len(line) > MAX_LINE:
            raise InputError(f"{where}: a line of more than {MAX_LINE:,} bytes at byte {f.tell() - len(line):,}; "
                             "not an MS-Celeb TSV of faces")
        yield line


COLUMNS = ("mid", "image_search_rank", "image_url", "page_url", "face_id", "face_rectangle", "face_data")


def parse_line(line: bytes) -> tuple[str, str, bytes]:
    """(identity, face id, JPEG bytes) of one TSV line; BadFace when malformed."""
    fields = line.rstrip(b"\r\n").split(b"\t")
    if len(fields) != len(COLUMNS):
        raise BadFace(f"{len(fields)} columns, expected {len(COLUMNS)}", reason="wrong number of columns")
    mid = fields[0].decode("utf-8", "replace")
    face_id = f"{mid}/{fields[1].decode('utf-8', 'replace')}-{fields[4].decode('utf-8', 'replace')}"
    try:
        data = base64.b64decode(fields[6], validate=True)
    except (binascii.Error, ValueError):
        raise BadFace(f"{face_id}: face data is not valid base64", reason="face data is not valid base64") from None
    return mid, face_id, data


class TsvFaces:
    """An MS-Celeb TSV on a local disk or in object storage, read where it is: indexed by streaming
    it once, then each face read from its line's offset (in object storage, one ranged read of
    :data:`RANGE_BYTES`; the stream in blocks of :data:`STREAM_BYTES`)."""

    format = "tsv"
    RANGE_BYTES = 64 << 10
    STREAM_BYTES = 16 << 20

    def __init__(self, location):
        self.path = location
        head, self.name = storage.split(location)
        self.folder = storage.folder(head)
        self.entry = self.folder.entry(self.name)
        if self.entry is None:
            raise InputError(f"{location} does not exist")
        if self.entry.kind != "file":
            userfiles.check_regular(self.folder.where(self.name), "face source")
        self.offsets = self._index()
        self._f = None

    def fingerprint(self) -> str:
        """The file's size and version (its modification time, or the store's ETag)."""
        return self.folder.fingerprint([self.name])

    def _open(self, random: bool = False):
        """The file, for streaming through it or (``random``) for reading one line at an offset."""
        return self.folder.open_read(self.name, "face source", self.RANGE_BYTES if random else self.STREAM_BYTES)

    def _index(self) -> np.ndarray:
        offsets = [0]
        pos = 0
        with self._open() as f:
            for line in _lines(f, self.path):
                pos += len(line)
                offsets.append(pos)
        starts = np.asarray(offsets[:-1], dtype=np.int64)
        ends = np.asarray(offsets[1:], dtype=np.int64)
        return starts[ends - starts > 1]  # skip empty lines

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_f"] = None
        return state

    def __len__(self) -> int:
        return len(self.offsets)

    def _line(self, index: int) -> bytes:
        if self._f is None:
            self._f = self._open(random=True)
        self._f.seek(int(self.offsets[index]))
        return self._f.readline(MAX_LINE)

    def identity(self, index: int) -> str:
        return self._line(index).split(b"\t", 1)[0].decode("utf-8", "replace")

    def get(self, index: int) -> FaceRecord:
        try:
            mid, face_id, data = parse_line(self._line(index))
        except BadFace as e:
            raise BadFace.wrap(f"line {index + 1}", e) from None
        try:
            return face_record(index, face_id, mid, data)
        except BadFace as e:
            raise BadFace.wrap(face_id, e) from None

    def __iter__(self) -> Iterator[FaceRecord | BadFace]:
        with self._open() as f:
            index = 0
            for line in _lines(f, self.path):
                if len(line.strip()) == 0:
                    continue
                try:
                    mid, face_id, data = parse_line(line)
                    yield face_record(index, face_id, mid, data)
                except BadFace as e:
                    yield BadFace.wrap(f"line {index + 1}", e, index)
                index += 1


def open_source(location) -> TsvFaces:
    """The tsv face source at ``location``: a local file, or an object in object storage."""
    return TsvFaces(location)
