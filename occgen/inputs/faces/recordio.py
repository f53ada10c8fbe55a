"""insightface RecordIO (``train.rec`` + ``train.idx``), read without mxnet.

The format, as dmlc-core and mxnet write it:

* **Framing.** Each record is one or more parts. A part is the magic word ``0xced7230a``
  (uint32, little-endian), a uint32 ``lrec`` whose top 3 bits are the continuation flag
  (0 whole record, 1 first part, 2 middle part, 3 last part) and whose low 29 bits are the part's
  length, then the data, padded with zeros to a multiple of 4 bytes. A writer splits a record at
  each 4-byte-aligned occurrence of the magic word in its data; a reader joins the parts with the
  magic word between them.
* **IRHeader.** The record's data starts with ``struct 'IfQQ'``: ``flag`` (uint32), ``label``
  (float32), ``id`` and ``id2`` (uint64). When ``flag > 0``, ``flag`` float32 labels follow the
  header and replace ``label``. The rest is the encoded image.
* **Index.** ``train.idx`` is text, one ``key<TAB>byte offset`` per record.
* **Header record 0** (insightface). Its labels ``[a, b]`` say that records ``1 .. a-1`` are images
  and records ``a .. b-1`` are identities, each identity's labels giving its image range.
"""

from __future__ import annotations

import hashlib
import os
import struct
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Iterator

import numpy as np

from ... import storage
from ...core import userfiles
from ...core.errors import InputError
from . import BadFace, FaceRecord, face_record

MAGIC = 0xCED7230A
_MAGIC_BYTES = struct.pack("<I", MAGIC)
_HEADER = struct.Struct("<IfQQ")
_LEN_MASK = (1 << 29) - 1


class RecordError(ValueError):
    """A record that cannot be read; the message says why."""


@dataclass
class IRHeader:
    flag: int
    label: float | np.ndarray
    id: int
    id2: int


# ------------------------------------------------------------------------------------ framing

def pack_record(data: bytes) -> bytes:
    """One record framed as dmlc RecordIO writes it (split at aligned magic words, padded)."""
    out = bytearray()
    n = len(data)
    if n >= 1 << 29:
        raise InputError("a RecordIO record must be shorter than 2**29 bytes")
    start = 0
    for i in range(0, n - n % 4, 4):
        if data[i:i + 4] == _MAGIC_BYTES:
            out += _MAGIC_BYTES + struct.pack("<I", ((1 if start == 0 else 2) << 29) | (i - start))
            out += data[start:i]
            start = i + 4
    out += _MAGIC_BYTES + struct.pack("<I", ((3 if start else 0) << 29) | (n - start))
    out += data[start:]
    out += b"\x00" * (-(n - start) % 4)
    return bytes(out)


#: the largest record read (a face image with its header): a longer one is refused, not read
MAX_RECORD = 256 << 20


def read_record(f: BinaryIO) -> bytes | None:
    """The next record's data from ``f``, or None at a clean end of file; RecordError if broken
    or longer than :data:`MAX_RECORD` (over all its parts)."""
    parts = []
    total = 0
    while True:
        head = f.read(8)
        if not head:
            if parts:
                raise RecordError("file ends inside a multi-part record")
            return None
        if len(head) < 8:
            raise RecordError("truncated record header")
        magic, lrec = struct.unpack("<II", head)
        if magic != MAGIC:
            raise RecordError(f"bad magic word 0x{magic:08x}")
        cflag, length = lrec >> 29, lrec & _LEN_MASK
        total += length
        if total > MAX_RECORD:
            raise RecordError(f"a record of more than {MAX_RECORD:,} bytes; no face is that large")
        body = f.read(length)
        if len(body) < length:
            raise RecordError(f"truncated record: {len(body)} of {length} bytes")
        f.read(-length % 4)
        if cflag == 0:
            if parts:
                raise RecordError("whole record inside a multi-part record")
            return body
        if cflag == 1:
            parts = [body]
        elif cflag in (2, 3):
            if not parts:
                raise RecordError("continuation part without a first part")
            parts.append(body)
            if cflag == 3:
                return _MAGIC_BYTES.join(parts)
        else:
            raise RecordError(f"bad continuation flag {cflag}")


def pack_item(header: IRHeader, image: bytes) -> bytes:
    """IRHeader plus image bytes (mxnet ``recordio.pack``)."""
    label = header.label
    if isinstance(label, (list, tuple, np.ndarray)):
        labels = np.asarray(label, dtype=np.float32)
        return _HEADER.pack(labels.size, 0.0, header.id, header.id2) + labels.tobytes() + image
    return _HEADER.pack(0, float(label), header.id, header.id2) + image


def unpack_item(data: bytes) -> tuple[IRHeader, bytes]:
    if len(data) < _HEADER.size:
        raise RecordError(f"record of {len(data)} bytes is shorter than its IRHeader")
    flag, label, id1, id2 = _HEADER.unpack_from(data)
    rest = data[_HEADER.size:]
    if flag > 0:
        if len(rest) < 4 * flag:
            raise RecordError(f"record announces {flag} labels but is too short")
        labels = np.frombuffer(rest[:4 * flag], dtype="<f4").copy()
        return IRHeader(flag, labels, id1, id2), rest[4 * flag:]
    return IRHeader(flag, label, id1, id2), rest


def write_recordio(rec_path: str | Path, items: list[tuple[IRHeader, bytes]]) -> None:
    """Write ``train.rec`` and its ``.idx`` with keys 0, 1, 2, ... (for tests and small exports)."""
    rec_path = Path(rec_path)
    lines = []
    with open(rec_path, "wb") as f:
        for key, (header, image) in enumerate(items):
            lines.append(f"{key}\t{f.tell()}\n")
            f.write(pack_record(pack_item(header, image)))
    rec_path.with_suffix(".idx").write_text("".join(lines))


# ------------------------------------------------------------------------------------- reader

class RecordIOFaces:
    """Faces of an insightface RecordIO (``train.rec`` with its ``train.idx``, or the folder or
    prefix that holds them), on a local disk or in object storage (``s3://bucket/ms1m``), read where
    it is: random access through the index, each face one read of its record (in object storage a
    ranged read of :data:`RANGE_BYTES` from its offset, never the whole file), or streaming in order
    (blocks of :data:`STREAM_BYTES`)."""

    format = "recordio"
    #: bytes fetched per random read: one record (an aligned 112x112 JPEG is 5-15 KB) in one request
    RANGE_BYTES = 64 << 10
    #: bytes fetched per read while streaming the whole file in order
    STREAM_BYTES = 16 << 20

    def __init__(self, location):
        if not str(location).rstrip("/").endswith(".rec") and storage.folder(location).exists():
            location = storage.join(location, "train.rec")
        head, self.name = storage.split(location)
        self.folder = storage.folder(head)
        self.rec = self.folder.where(self.name)
        self.entry = self.folder.entry(self.name)
        if self.entry is None:
            raise InputError(f"{self.rec} does not exist")
        if self.entry.kind != "file":
            userfiles.check_regular(self.rec, "face source")
        self.idx_entry = self.folder.entry(os.path.splitext(self.name)[0] + ".idx")
        if self.idx_entry is not None and self.idx_entry.kind != "file":
            userfiles.check_regular(self.folder.where(self.idx_entry.name), "list")
        self.size = self.entry.size
        #: the byte offset of each key (None without an index file)
        self.offsets = RecordIndex(*self._index()) if self.idx_entry is not None else None
        self._f = None
        self.header0 = None
        self.keys = self._image_keys()
        self._identity_cache: dict[int, str] = {}

    def fingerprint(self) -> str:
        """The .rec and .idx files' sizes and versions (modification times, or the store's ETags)."""
        return self.folder.fingerprint([self.name, os.path.splitext(self.name)[0] + ".idx"])

    def _index(self, path: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The index: a small one parsed in memory; a large one memory-mapped from an array file
        made once per ``.idx`` (by its location, size and version) in the temporary folder, so the
        workers of a run share its pages instead of each holding a copy (``path``: that file's
        name, made again where it is not, on another node)."""
        e = self.idx_entry
        where = self.folder.where(e.name)
        if path is None:
            if e.size < SHARED_INDEX_KEYS * 8:  # fewer keys than that, for sure
                return parse_index(self.folder.read(e.name, "list"), where)
            tag = hashlib.sha256(f"{where}\t{e.size}\t{e.version}".encode()).hexdigest()[:24]
            path = os.path.join(tempfile.gettempdir(), f"occgen-recordio-index-{tag}.npy")
        if not os.path.isfile(path):
            keys, offsets = parse_index(self.folder.read(e.name, "list"), where)
            if keys.size < SHARED_INDEX_KEYS:
                return keys, offsets
            tmp = f"{path}.tmp-{os.getpid()}"
            np.save(tmp, np.stack([keys, offsets]))
            os.replace(tmp + ".npy", path)
        both = np.load(path, mmap_mode="r")
        return both[0], both[1]

    def _file(self) -> BinaryIO:
        if self._f is None:
            self._f = self.folder.open_read(self.name, "face source", self.RANGE_BYTES)
        return self._f

    def _stream(self) -> BinaryIO:
        return self.folder.open_read(self.name, "face source", self.STREAM_BYTES)

    def __getstate__(self):
        # a worker gets the index by the name of its memory-mapped file, and no identity cache
        state = dict(self.__dict__, _f=None, _identity_cache={})
        if self.offsets is not None and isinstance(self.offsets.keys, np.memmap):
            state["offsets"] = self.offsets.keys.filename
            if self.keys is self.offsets.keys:
                state["keys"] = None
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        if isinstance(self.offsets, str):  # the name of the shared index file
            self.offsets = RecordIndex(*self._index(self.offsets))
            if self.keys is None:
                self.keys = self.offsets.keys

    def read_key(self, key: int) -> tuple[IRHeader, bytes]:
        if self.offsets is None:
            raise RecordError("random access needs the .idx file")
        off = self.offsets.get(key)
        if off is None:
            raise RecordError(f"key {key} is not in the index")
        if off + 8 > self.size:
            raise RecordError(f"index points past the end of the file (key {key}, offset {off})")
        f = self._file()
        f.seek(off)
        data = read_record(f)
        if data is None:
            raise RecordError(f"no record at offset {off}")
        return unpack_item(data)

    def _image_keys(self) -> list[int]:
        if self.offsets is None:
            return []
        try:
            h0, _ = self.read_key(0) if 0 in self.offsets else (None, b"")
        except RecordError:
            h0 = None
        if h0 is not None and h0.flag > 0:
            a, b = int(h0.label[0]), int(h0.label[1])
            self.header0 = (a, b)
            return range(1, a)
        return self.offsets.keys

    def __len__(self) -> int:
        return len(self.keys)

    def identity(self, index: int) -> str:
        if index not in self._identity_cache:
            try:
                header, _ = self.read_key(self.keys[index])
                self._identity_cache[index] = _label_identity(header)
            except RecordError as e:
                raise BadFace.wrap(f"record {self.keys[index]}", e) from None
        return self._identity_cache[index]

    def get(self, index: int) -> FaceRecord:
        key = self.keys[index]
        try:
            header, image = self.read_key(key)
        except RecordError as e:
            raise BadFace.wrap(f"record {key}", e) from None
        try:
            return face_record(index, f"rec-{key}", _label_identity(header), image)
        except BadFace as e:
            raise BadFace.wrap(f"record {key}", e) from None

    def __iter__(self) -> Iterator[FaceRecord | BadFace]:
        """Stream the records in file order, without the index (header record 0 is skipped)."""
        with self._stream() as f:
            index = 0
            key = 0
            while True:
                try:
                    data = read_record(f)
                except RecordError as e:
                    yield BadFace.wrap(f"record {key}", e, index, "; the rest of the file cannot be framed")
                    return
                if data is None:
                    return
                try:
                    header, image = unpack_item(data)
                    if key == 0 and header.flag > 0 and self.header0 is not None:
                        key += 1
                        continue
                    if self.header0 is not None and key >= self.header0[0]:
                        return  # identity records follow the images
                    yield face_record(index, f"rec-{key}", _label_identity(header), image)
                except (RecordError, BadFace) as e:
                    yield BadFace.wrap(f"record {key}", e, index)
                index += 1
                key += 1


class RecordIndex:
    """Key -> byte offset, over the sorted arrays of an index."""

    def __init__(self, keys: np.ndarray, offsets: np.ndarray):
        self.keys, self.values = keys, offsets

    def get(self, key: int) -> int | None:
        pos = int(np.searchsorted(self.keys, key))
        return int(self.values[pos]) if pos < len(self.keys) and int(self.keys[pos]) == key else None

    def __getitem__(self, key: int) -> int:
        off = self.get(key)
        if off is None:
            raise KeyError(key)
        return off

    def __contains__(self, key: int) -> bool:
        return self.get(key) is not None

    def __len__(self) -> int:
        return len(self.keys)


def parse_index(text: bytes, idx: str) -> tuple[np.ndarray, np.ndarray]:
    """The keys (sorted) and byte offsets of the ``.idx`` file ``idx`` whose bytes are ``text``, as
    int64 arrays."""
    lines = text.count(b"\n") + (1 if text and not text.endswith(b"\n") else 0)
    values = None
    if b" " not in text and b"\n\n" not in text and text.count(b"\t") == lines:  # the usual file: parse in C
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            try:
                values = np.fromstring(text, dtype=np.int64, sep="\t")
            except (ValueError, DeprecationWarning):
                values = None
        if values is not None and values.size != 2 * lines:
            values = None
    if values is None:  # anything unusual: line by line, naming the first bad line
        pairs = []
        for n, line in enumerate(text.decode("utf-8", "replace").splitlines(), 1):
            if not line.strip():
                continue
            try:
                key, off = line.split("\t")
                pairs.append((int(key), int(off)))
            except ValueError:
                raise InputError(f"{idx}:{n}: not 'key<TAB>offset'") from None
        values = np.asarray(pairs, np.int64).reshape(-1)
    keys, offsets = values[0::2], values[1::2]
    if keys.size and not (np.diff(keys) > 0).all():
        order = np.argsort(keys, kind="stable")
        keys, offsets = keys[order], offsets[order]
        keep = np.append(keys[1:] != keys[:-1], True)  # a repeated key: its last line wins
        keys, offsets = keys[keep], offsets[keep]
    return np.ascontiguousarray(keys), np.ascontiguousarray(offsets)


#: indexes of more keys than this are kept in a memory-mapped file that every worker shares
SHARED_INDEX_KEYS = 100_000


def _label_identity(header: IRHeader) -> str:
    label = header.label
    value = float(label[0]) if isinstance(label, np.ndarray) else float(label)
    return str(int(value)) if value.is_integer() else str(value)


def open_source(location) -> RecordIOFaces:
    """The recordio face source at ``location``: on a local disk, or in object storage."""
    return RecordIOFaces(location)
