"""The shard store: Parquet shards, ``manifest.json``, resume and verification.

An output folder holds ``part-NNNNN.parquet`` shards and one ``manifest.json``.  A shard is always
written under a temporary name in the same folder and renamed when whole, so a shard that is visible
is complete.  The manifest is rewritten (also through a temporary file and a rename) after each
shard, and records for every finished shard its rows, bytes, sha256 and counters.

Running a stage again on the same folder with the same configuration resumes it: shards that exist
and match the manifest are kept, the rest are computed again.  Because every shard is a pure
function of the configuration and its index, a resumed run ends with the same bytes as a run that
was never interrupted.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import os
import shutil
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import pyarrow as pa
import pyarrow.parquet as pq

from . import __version__, faults
from . import schema as schemas

MANIFEST = "manifest.json"
SHARD_PATTERN = "part-{:05d}.parquet"
_TMP_MARK = ".tmp-"


class OutputConflict(Exception):
    """The output folder holds something that this run must not overwrite."""


class StoreError(Exception):
    """A folder is not a readable occgen output."""


class WriteFailed(StoreError):
    """A shard or manifest could not be written (disk full, no permission, ...); nothing partial
    is left behind, and what was written before stays as it was."""

    def __init__(self, path, error: OSError | str):
        reason = error if isinstance(error, str) else (error.strerror or str(error))
        super().__init__(f"cannot write {path}: {reason}")
        self.path, self.reason = str(path), reason

    def __reduce__(self):  # travels back from worker processes intact
        return (type(self), (self.path, self.reason))


def shard_name(index: int) -> str:
    return SHARD_PATTERN.format(index)


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _temporary_name(path: Path) -> Path:
    return path.with_name(f"{path.name}{_TMP_MARK}{os.getpid()}")


@contextmanager
def staged(path: Path):
    """A temporary name beside ``path`` for the block to write and rename; on any failure it is
    removed, and an OSError becomes a :class:`WriteFailed` naming ``path``."""
    tmp = _temporary_name(path)
    try:
        yield tmp
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise WriteFailed(path, e) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _flush_to_disk(path: Path) -> None:
    """fsync a file or a folder, as a :class:`WriteFailed` naming it when that fails."""
    try:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as e:
        raise WriteFailed(path, e) from None


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    with staged(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        faults.reached("manifest_written")
        os.replace(tmp, path)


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
                raw_images: Iterable[str] = ()) -> dict:
    """Write ``rows`` (dicts, or an Arrow table of the table's schema) as shard ``index`` of
    ``table`` in ``out_dir``, in one go; return its manifest entry (see :class:`ShardWriter`)."""
    with ShardWriter(out_dir, index, table, raw_images) as writer:
        writer.write(rows)
    return writer.entry


#: samples (or scenes) a stage builds and writes at a time: one row group.  Small parts keep a
#: worker's data in its core's cache; 250-sample parts cost two workers a sixth more CPU per
#: sample than 64-sample ones on a 2-core machine.
PART_ROWS = 64


class ShardWriter:
    """Write shard ``index`` of ``table`` in ``out_dir`` a part at a time, each part one Parquet
    row group, so that a worker holds one part in memory and not the whole shard.

    Use as a context manager; :attr:`entry` is the shard's manifest entry once the block ends.
    The shard is written to a temporary file and renamed when complete (an error inside the block
    leaves nothing); it is flushed to disk when the whole run completes (see
    :meth:`Output.record`).  Columns are compressed with zstd, except encoded image bytes (see
    :func:`column_compression`).  Every column but image bytes carries min/max statistics (on
    image bytes they mean nothing and cost time).  Dictionary encoding stays on for every column:
    it stores each image that ``pairs`` repeats on a scene's trial rows once (writing ``pairs``
    takes half the time it does without), as long as a scene's rows are in one part.
    """

    def __init__(self, out_dir: str | os.PathLike, index: int, table: str, raw_images: Iterable[str] = ()):
        self.table, self.index = table, index
        self.path = Path(out_dir) / shard_name(index)
        self.tschema = schemas.load(table)
        self.arrow_schema = self.tschema.arrow_schema()
        self.compression = column_compression(table, frozenset(raw_images))
        self.rows = 0
        self.entry: dict | None = None

    def __enter__(self) -> "ShardWriter":
        self._tmp = _temporary_name(self.path)
        try:
            self._writer = pq.ParquetWriter(self._tmp, self.arrow_schema, compression=self.compression,
                                            write_statistics=[c for c in self.compression if not c.endswith(".bytes")])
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
            except Exception:
                pass  # the error that ended the block is the one to report
            self._tmp.unlink(missing_ok=True)
            return False
        try:
            if not self.rows:  # a shard with no rows still holds the schema
                self._writer.write_table(self.arrow_schema.empty_table())
            self._writer.close()
            faults.reached("shard_written")
            os.replace(self._tmp, self.path)
            faults.reached("shard_renamed")
        except OSError as e:
            self._tmp.unlink(missing_ok=True)
            raise WriteFailed(self.path, e) from None
        except BaseException:
            self._tmp.unlink(missing_ok=True)
            raise
        self.entry = {"index": self.index, "file": self.path.name, "rows": self.rows,
                      "bytes": self.path.stat().st_size, "sha256": file_sha256(self.path)}
        return False


def add_counters(total: dict, part: dict) -> dict:
    """Add ``part`` into ``total`` (nested dicts of numbers), in place; return ``total``."""
    for key, value in part.items():
        if isinstance(value, dict):
            add_counters(total.setdefault(key, {}), value)
        else:
            total[key] = total.get(key, 0) + value
    return total


@dataclass
class Output:
    """An output folder opened for one run of a stage."""

    path: Path
    table: str
    job: dict
    num_shards: int
    shards: dict[int, dict] = field(default_factory=dict)

    @property
    def done(self) -> set[int]:
        return set(self.shards)

    def record(self, entry: dict, counters: dict) -> None:
        """Record a finished shard and rewrite the manifest.

        When it is the last one, every shard is flushed to disk before the manifest says the run
        is complete.  Shards are not flushed one by one: waiting for the disk after each shard
        cost two workers a tenth of their speed here, and a shard lost to a power cut before that
        is found by its size and sha256 when the run is resumed, and made again.
        """
        entry = dict(entry, counters=counters)
        self.shards[entry["index"]] = entry
        if self.complete:
            for e in self.shards.values():
                _flush_to_disk(self.path / e["file"])
            _flush_to_disk(self.path)  # the renames
        self._write_manifest()

    def counters(self) -> dict:
        total: dict = {}
        for index in sorted(self.shards):
            add_counters(total, self.shards[index]["counters"])
        return total

    @property
    def complete(self) -> bool:
        return len(self.shards) == self.num_shards

    def manifest(self) -> dict:
        entries = [self.shards[i] for i in sorted(self.shards)]
        return {
            "table": self.table,
            "schema_version": schemas.load(self.table).version,
            "occgen_version": __version__,
            "command": self.job.get("command"),
            "config": self.job["config"],
            "seed": self.job.get("seed"),
            "num_shards": self.num_shards,
            "complete": self.complete,
            "rows": sum(e["rows"] for e in entries),
            "bytes": sum(e["bytes"] for e in entries),
            "counters": self.counters(),
            "updated": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "shards": entries,
        }

    def _write_manifest(self) -> None:
        text = json.dumps(self.manifest(), indent=2, sort_keys=False) + "\n"
        _atomic_write_bytes(self.path / MANIFEST, text.encode())


def _ours(name: str) -> bool:
    return name == MANIFEST or name.startswith("part-") or _TMP_MARK in name or \
        (name.startswith("objects-") and name.endswith(".pack"))


def open_output(path: str | os.PathLike, table: str, config: dict, num_shards: int,
                command: str | None = None, seed: int | None = None,
                overwrite: bool = False) -> Output:
    """Open ``path`` for a run of ``table`` with ``config``, resuming when the config matches.

    * empty or missing folder: start fresh;
    * a manifest with the same table and config: keep every shard whose file matches its manifest
      entry (size and sha256), redo the rest;
    * anything else: refuse with :class:`OutputConflict`, unless ``overwrite`` is set, in which case
      occgen's own files in the folder are removed first.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputConflict(f"{path} exists and is not a folder")
    path.mkdir(parents=True, exist_ok=True)
    config = json.loads(json.dumps(config))  # normalise tuples etc. as the manifest stores them
    job = {"command": command or " ".join(["occgen"] + sys.argv[1:]), "config": config, "seed": seed}
    manifest_path = path / MANIFEST
    existing = sorted(p.name for p in path.iterdir())
    out = Output(path=path, table=table, job=job, num_shards=num_shards)

    if overwrite:
        for name in existing:
            if _ours(name):
                p = path / name
                shutil.rmtree(p) if p.is_dir() else p.unlink()
        existing = sorted(p.name for p in path.iterdir())
    for name in existing:  # leftovers of a killed writer are never valid
        if _TMP_MARK in name:
            (path / name).unlink()
    existing = [n for n in existing if _TMP_MARK not in n]

    if not existing:
        out._write_manifest()
        return out
    if MANIFEST not in existing:
        raise OutputConflict(f"{path} is not empty and holds no occgen manifest; "
                             "choose an empty folder or pass --overwrite")
    try:
        old = json.loads(manifest_path.read_text())
    except (OSError, ValueError) as e:
        raise OutputConflict(f"{manifest_path} is unreadable ({e}); pass --overwrite to start again") from None
    if old.get("table") != table or old.get("config") != config:
        diff = _config_diff(old.get("config") or {}, config) if old.get("table") == table else \
            f"it holds table {old.get('table')!r}"
        raise OutputConflict(f"{path} was made by a different run ({diff}); "
                             "pass --overwrite to replace it, or choose another folder")
    for entry in old.get("shards", []):
        shard = path / entry["file"]
        if shard.is_file() and shard.stat().st_size == entry["bytes"] and file_sha256(shard) == entry["sha256"] \
                and entry["index"] < num_shards:
            out.shards[entry["index"]] = entry
    out._write_manifest()
    return out


def _config_diff(old: dict, new: dict) -> str:
    keys = sorted(set(old) | set(new))
    changed = [k for k in keys if old.get(k) != new.get(k)]
    parts = [f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in changed[:3]]
    return "config differs: " + "; ".join(parts) if parts else "config differs"


# ---------------------------------------------------------------------------------------------
# reading

def read_manifest(path: str | os.PathLike) -> dict:
    path = Path(path)
    mpath = path / MANIFEST
    if not mpath.is_file():
        raise StoreError(f"{path} holds no {MANIFEST}: not an occgen output folder")
    try:
        return json.loads(mpath.read_text())
    except ValueError as e:
        raise StoreError(f"{mpath} is not valid JSON: {e}") from None


def shard_paths(path: str | os.PathLike) -> list[Path]:
    """The shard files of a finished (or partly finished) output folder, in index order."""
    path = Path(path)
    manifest = read_manifest(path)
    return [path / e["file"] for e in sorted(manifest["shards"], key=lambda e: e["index"])]


def iter_rows(path: str | os.PathLike, columns: list[str] | None = None,
              batch_size: int = 256) -> Iterator[dict]:
    """Stream the rows of an output folder as dicts, shard by shard, in bounded memory."""
    for shard in shard_paths(path):
        pf = pq.ParquetFile(shard)
        for batch in pf.iter_batches(batch_size=batch_size, columns=columns):
            yield from batch.to_pylist()


def read_table(path: str | os.PathLike, columns: list[str] | None = None) -> pa.Table:
    """All shards of an output folder as one Arrow table (for small folders)."""
    paths = shard_paths(path)
    if not paths:
        table = read_manifest(path)["table"]
        return schemas.load(table).arrow_schema().empty_table()
    return pa.concat_tables([pq.read_table(p, columns=columns) for p in paths])


def verify(path: str | os.PathLike) -> list[str]:
    """Check every shard against the manifest (presence, rows, bytes, sha256, schema).

    Returns one line per problem; an empty list means the folder is intact.
    """
    path = Path(path)
    manifest = read_manifest(path)
    problems = []
    tschema = schemas.load(manifest["table"])
    listed = set()
    for entry in manifest["shards"]:
        shard = path / entry["file"]
        listed.add(entry["file"])
        if not shard.is_file():
            problems.append(f"{entry['file']}: missing")
            continue
        if shard.stat().st_size != entry["bytes"]:
            problems.append(f"{entry['file']}: {shard.stat().st_size} bytes, manifest says {entry['bytes']}")
            continue
        if file_sha256(shard) != entry["sha256"]:
            problems.append(f"{entry['file']}: sha256 differs from the manifest")
            continue
        try:
            meta = pq.read_metadata(shard)
            rows = meta.num_rows
            why = tschema.mismatch(meta.schema.to_arrow_schema())
        except Exception as e:  # noqa: BLE001 - any unreadable shard is a problem to report
            problems.append(f"{entry['file']}: unreadable Parquet ({e})")
            continue
        if rows != entry["rows"]:
            problems.append(f"{entry['file']}: {rows} rows, manifest says {entry['rows']}")
        if why:
            problems.append(f"{entry['file']}: schema mismatch: {why}")
    if not manifest.get("complete"):
        missing = manifest.get("num_shards", 0) - len(manifest["shards"])
        problems.append(f"run incomplete: {missing} of {manifest.get('num_shards')} shards not written")
    for extra in sorted(p.name for p in path.glob("part-*.parquet")):
        if extra not in listed:
            problems.append(f"{extra}: not in the manifest")
    return problems
