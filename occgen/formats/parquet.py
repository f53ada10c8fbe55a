"""Parquet shards: the format of every occgen folder.  :class:`ShardWriter` writes one shard a part
(a row group) at a time, compressed per column, and gives its manifest entry; the readers open a
folder's shards through its manifest, each checked against the sha256 its writer recorded, and
:func:`verify` checks a whole folder."""

from __future__ import annotations

import functools
import hashlib
import io
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator

import pyarrow as pa
import pyarrow.parquet as pq

from .. import storage
from ..core import faults, userfiles
from ..core.errors import NotReadable, WriteFailed
from . import schema as schemas
from .manifest import MANIFEST, SHARD_NAME, entry_problem, read_manifest, shard_entries, shard_name


@functools.lru_cache(maxsize=None)
def column_compression(table: str, raw_images: frozenset[str] = frozenset(), codec: str = "zstd") -> dict[str, str]:
    """Parquet compression per leaf column of ``table``.

    Encoded image bytes (JPEG, compressed PNG) are stored as they are: zstd cannot shrink them
    further and only costs time.  The image columns named in ``raw_images`` hold uncompressed
    PNG, and zstd compresses those (several times faster than PNG's own deflate, to and from).
    """
    tschema = schemas.load(table)
    empty = io.BytesIO()
    pq.write_table(tschema.arrow_schema().empty_table(), empty)
    empty.seek(0)
    leaves = pq.ParquetFile(empty).schema
    stored = {c["name"] for c in tschema.columns if c["type"] == "image"} - set(raw_images)
    out = {}
    for i in range(len(leaves)):
        path = leaves.column(i).path
        top, _, leaf = path.partition(".")
        out[path] = "none" if top in stored and leaf == "bytes" else codec
    return out


def write_shard(out_dir: str | os.PathLike, index: int, table: str, rows: list[dict] | pa.Table,
                raw_images: Iterable[str] = (), types: dict[str, str] | None = None,
                labels: tuple[str, ...] | None = None) -> dict:
    """Write ``rows`` (dicts, or an Arrow table of the table's schema) as shard ``index`` of
    ``table`` in ``out_dir``, in one go; return its manifest entry (see :class:`ShardWriter`)."""
    with ShardWriter(out_dir, index, table, raw_images, types, labels=labels) as writer:
        writer.write(rows)
    return writer.entry


#: samples (or scenes) a stage builds and writes at a time: one row group.  Small parts keep a
#: worker's data in its core's cache (docs/PERFORMANCE.md has the figures).
PART_ROWS = 64


class ShardWriter:
    """Write shard ``index`` of ``table`` in ``out_dir`` a part at a time, each part one Parquet
    row group, so that a worker holds one part in memory and not the whole shard.  ``types``
    picks the type of columns that can be written as more than one (:meth:`TableSchema.with_types`);
    ``slim`` writes the table's slim rows (:meth:`TableSchema.slim`); ``labels`` names the label
    classes (the folder's move set's names, :mod:`occgen.sim.moves`).

    Use as a context manager; :attr:`entry` is the shard's manifest entry once the block ends.
    The shard is written to a temporary file and renamed when complete (an error inside the block
    leaves nothing); it is flushed to disk when the whole run completes (see
    :meth:`occgen.runtime.output.Output.record`).  Columns are compressed with zstd, except encoded image bytes (see
    :func:`column_compression`).  Every column but image bytes carries min/max statistics (on
    image bytes they mean nothing and cost time).  Dictionary encoding stays on for every column:
    it stores each image that ``pairs`` repeats on a scene's trial rows once, as long as a
    scene's rows are in one part; only lists of floats (feature maps, embeddings) skip it, and
    float32 and float64 lists are stored byte-stream-split, which zstd compresses better and
    faster.  (float16 lists are not: duckdb does not read that encoding for them.)
    """

    def __init__(self, out_dir: str | os.PathLike, index: int, table: str, raw_images: Iterable[str] = (),
                 types: dict[str, str] | None = None, slim: bool = False, labels: tuple[str, ...] | None = None):
        self.table, self.index = table, index
        self.folder = storage.folder(out_dir)
        self.name = shard_name(index)
        self.path = storage.join(out_dir, self.name)
        self.tschema = schemas.load(table).with_types(types).with_labels(labels)
        if slim:
            self.tschema = self.tschema.slim()
        self.arrow_schema = self.tschema.arrow_schema()
        names = set(self.tschema.names)
        self.compression = {leaf: codec for leaf, codec in column_compression(table, frozenset(raw_images)).items()
                            if leaf.split(".")[0] in names}
        self.rows = 0
        self.entry: dict | None = None

    def __enter__(self) -> "ShardWriter":
        self._tmp = self.folder.staging(self.name)
        floats = {c["name"] for c in self.tschema.columns if c["type"].startswith("list<float")}
        wide = {c["name"] for c in self.tschema.columns if c["type"] in ("list<float32>", "list<float64>")}
        try:
            self._writer = pq.ParquetWriter(self._tmp, self.arrow_schema, compression=self.compression,
                                            write_statistics=[c for c in self.compression if not c.endswith(".bytes")],
                                            use_dictionary=[c for c in self.compression if c.split(".")[0] not in floats],
                                            use_byte_stream_split=[c for c in self.compression if c.split(".")[0] in wide])
        except OSError as e:
            self._tmp.unlink(missing_ok=True)
            raise WriteFailed(self.path, e) from None
        return self

    def write(self, rows: list[dict] | pa.Table) -> None:
        """Append ``rows`` (dicts, or an Arrow table of the table's schema) as one row group."""
        if isinstance(rows, pa.Table):
            why = self.tschema.mismatch(rows.schema)
            if why:
                raise ValueError(f"table {self.table!r}: {why}")
            data = pa.Table.from_arrays(rows.columns, schema=self.arrow_schema)
        else:
            data = pa.table({name: [r[name] for r in rows] for name in self.arrow_schema.names},
                            schema=self.arrow_schema)
        for name in self.tschema.required():
            if data.column(name).null_count:
                raise ValueError(f"table {self.table!r}: column {name!r} holds nulls")
        if data.num_rows:
            try:
                self._writer.write_table(data, row_group_size=min(data.num_rows, 1024))
            except OSError as e:
                raise WriteFailed(self.path, e) from None
            self.rows += data.num_rows

    def __exit__(self, kind, error, tb):
        """Rename the finished shard; on any error remove the temporary file and let the error
        through (an error of the block itself unchanged: an OSError only becomes
        :class:`WriteFailed` when writing the shard raised it)."""
        if kind is not None:
            try:
                self._writer.close()
            except Exception:  # noqa: BLE001 - the server is still starting
                pass  # the error that ended the block is the one to report
            self._tmp.unlink(missing_ok=True)
            return False
        try:
            if not self.rows:  # a shard with no rows still holds the schema
                self._writer.write_table(self.arrow_schema.empty_table())
            self._writer.close()
            faults.reached("shard_written")
            size, digest = self._tmp.stat().st_size, storage.file_sha256(self._tmp)
            self.folder.commit(self._tmp, self.name)  # a rename, or an upload: visible only whole
            faults.reached("shard_renamed")
        except OSError as e:
            self._tmp.unlink(missing_ok=True)
            raise WriteFailed(self.path, e) from None
        except BaseException:
            self._tmp.unlink(missing_ok=True)
            raise
        self.entry = {"index": self.index, "file": self.name, "rows": self.rows, "bytes": size, "sha256": digest}
        return False


@contextmanager
def shard_errors(path):
    """Any failure to reach or decode the shard at ``path`` as one :class:`NotReadable` naming it."""
    try:
        yield
    except NotReadable:
        raise
    except userfiles.UnsafeFile as e:
        raise NotReadable(str(e)) from None
    except (pa.ArrowException, OSError, ValueError, KeyError) as e:
        reason = getattr(e, "strerror", None) or (str(e).splitlines() or [type(e).__name__])[0][:160]
        raise NotReadable(f"{path}: not a readable Parquet shard ({reason})") from None


def shard_metadata(entry: dict) -> pq.FileMetaData:
    """The Parquet footer of the shard of a manifest entry (:func:`shard_entries`), once its file
    is known to be a regular file of the size its writer recorded; :class:`NotReadable` naming it
    otherwise (a truncated or replaced shard, a FIFO in its place)."""
    path = entry["path"]
    head, name = storage.split(path)
    folder = storage.folder(head)
    with shard_errors(path):  # the size from a listing or a HEAD, then the footer alone, by byte ranges
        size = folder.size(name)
        if size != entry["bytes"]:
            raise NotReadable(f"{path}: {size} bytes, its manifest says {entry['bytes']} (truncated or "
                             "replaced); occgen inspect --verify lists every problem")
        return pq.read_metadata(folder.random_access(name))


def shard_paths(path: str | os.PathLike) -> list[Path]:
    """The shard files of a finished (or partly finished) output folder, in index order."""
    return [e["path"] for e in shard_entries(path)]


def open_shard(path: str | os.PathLike, sha256: str | None = None) -> pq.ParquetFile:
    """A shard opened for reading, its bytes checked against ``sha256`` (the hash its writer
    recorded) as they are read: the one pass that decoding makes anyway.  A shard that is not a
    regular file, that changed since it was written, or that is not Parquet gives a
    :class:`NotReadable` naming it."""
    with shard_errors(path):
        data = storage.read_member(path, "shard")
        if sha256 is not None and hashlib.sha256(data).hexdigest() != sha256:
            raise NotReadable(f"{path}: its content differs from the sha256 its writer recorded (changed or damaged "
                             "since it was written); make the folder again")
        return pq.ParquetFile(pa.BufferReader(_arrow_owned(data)))


def _arrow_owned(data: bytes) -> pa.Buffer:
    """``data`` copied into memory that Arrow allocated.  A reader over Python's own bytes lets
    go of them from Arrow's decoding threads, which need the interpreter to do it; a process that
    ends just after a read (a refusal, an error) would then abort in one of those threads as the
    interpreter shuts down.  The copy costs about a millisecond a megabyte, beside the decoding."""
    buffer = pa.allocate_buffer(len(data))
    memoryview(buffer).cast("B")[:] = data
    return buffer


def iter_rows(path: str | os.PathLike, columns: list[str] | None = None,
              batch_size: int = 256) -> Iterator[dict]:
    """Stream the rows of an output folder as dicts, shard by shard, in bounded memory."""
    for e in shard_entries(path):
        pf = open_shard(e["path"], e["sha256"])
        with shard_errors(e["path"]):
            for batch in pf.iter_batches(batch_size=batch_size, columns=columns):
                yield from batch.to_pylist()


def read_table(path: str | os.PathLike, columns: list[str] | None = None) -> pa.Table:
    """All shards of an output folder as one Arrow table (for small folders)."""
    entries = shard_entries(path)
    if not entries:
        table = read_manifest(path)["table"]
        return schemas.load(table).arrow_schema().empty_table()
    parts = []
    for e in entries:
        with shard_errors(e["path"]):
            parts.append(open_shard(e["path"], e["sha256"]).read(columns=columns))
    return pa.concat_tables(parts)


def verify(path: str | os.PathLike) -> list[str]:
    """Check every shard against the manifest (presence, rows, bytes, sha256, schema), and look for
    shards the manifest does not list.

    Returns one line per problem; an empty list means the folder is intact.  A damaged folder
    gives problems, never an exception (only a folder with no readable manifest raises
    :class:`NotReadable`).
    """
    manifest = read_manifest(path)
    folder = storage.folder(path)
    present = {e.name: e for e in folder.list()}
    problems = []
    try:
        tschema = schemas.load(manifest["table"]).of_folder(manifest)
    except (OSError, ValueError, KeyError):
        return [f"{MANIFEST}: table {manifest['table']!r} is not one occgen writes"]
    listed = set()
    claimed_rows = 0
    for k, entry in enumerate(manifest["shards"]):
        if not isinstance(entry, dict) or not all(key in entry for key in ("file", "rows", "bytes", "sha256")):
            problems.append(f"{MANIFEST}: shard entry {k} is malformed")
            continue
        why = entry_problem(entry)
        if why:  # a manifest is data: an entry naming anything but the folder's own shards is damage
            problems.append(f"{MANIFEST}: shard entry {k} {why}: not a shard of the folder; it was not read")
            continue
        name = str(entry["file"])
        listed.add(name)
        claimed_rows += entry["rows"] if isinstance(entry["rows"], int) else 0
        found = present.get(name)
        if found is None:
            problems.append(f"{name}: missing")
            continue
        if found.kind != "file":
            problems.append(f"{name}: not a regular file (a symlink, a folder or a special file); not read")
            continue
        if found.size != entry["bytes"]:
            problems.append(f"{name}: {found.size} bytes, manifest says {entry['bytes']}")
            continue
        digest, source = folder.sha256(name), folder.random_access(name)
        if digest != entry["sha256"]:
            problems.append(f"{name}: sha256 differs from the manifest")
            continue
        try:
            meta = pq.read_metadata(source)
            rows = meta.num_rows
            why = tschema.mismatch(meta.schema.to_arrow_schema())
        except Exception as e:  # noqa: BLE001 - a broken plug-in is listed, and refused when chosen
            problems.append(f"{name}: unreadable Parquet ({e})")
            continue
        if rows != entry["rows"]:
            problems.append(f"{name}: {rows} rows, manifest says {entry['rows']}")
        if why:
            problems.append(f"{name}: schema mismatch: {why}")
    if isinstance(manifest.get("rows"), int) and manifest["rows"] != claimed_rows:
        problems.append(f"{MANIFEST}: says {manifest['rows']} rows, its shard entries add up to {claimed_rows}")
    if manifest.get("complete") and manifest.get("num_shards") != len(manifest["shards"]):
        problems.append(f"{MANIFEST}: says complete with {manifest.get('num_shards')} shards, lists "
                        f"{len(manifest['shards'])}")
    if not manifest.get("complete"):
        total = manifest.get("num_shards")
        missing = (total - len(manifest["shards"])) if isinstance(total, int) else "some"
        problems.append(f"run incomplete: {missing} of {total} shards not written")
    total = manifest.get("num_shards") if isinstance(manifest.get("num_shards"), int) else 0
    for extra in sorted(n for n in present if n.endswith(".parquet") and not n.startswith(".")):
        if extra in listed:
            continue
        match = SHARD_NAME.fullmatch(extra)
        if match and int(match.group(1)) < total and not manifest.get("complete"):
            problems.append(f"{extra}: written but not recorded before the run stopped (resuming makes it again)")
        else:
            problems.append(f"{extra}: not in the manifest (not read as data; remove it, or readers that "
                            "open the whole folder will)")
    return problems
