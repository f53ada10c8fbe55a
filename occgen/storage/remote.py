"""A prefix in an object store, through fsspec (``s3://`` with s3fs, ``gs://`` with gcsfs, and
whatever other filesystem fsspec opens).  A PUT, or a completed multipart upload, is atomic: an
object is visible whole or not at all, so there is no temporary name and no rename.
:meth:`Folder.create` is a conditional write (``If-None-Match: *``).  Credentials and endpoints
come from the store's own environment (``AWS_ACCESS_KEY_ID``, ``AWS_ENDPOINT_URL``,
``AWS_PROFILE``, the Google defaults ...)."""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import shutil
import tempfile
from pathlib import Path
from urllib.parse import quote

from ..core import faults, stopping
from ..core.errors import InputError, WriteFailed, first_line
from ..core.userfiles import LIMITS, UnsafeFile
from .folder import Entry, Folder, NotFound, StorageError
from .location import EXTRAS, member_name


class _BucketTypeLookup(logging.Filter):
    """gcsfs asks a bucket's layout (hierarchical or not) of a control plane, and warns when it
    cannot (an emulator has none; credentials may not reach it), then goes on as the plain
    filesystem: what occgen reads and writes is the same either way, so that warning says
    nothing a user can act on."""

    def filter(self, record: logging.LogRecord) -> bool:
        text = record.getMessage()
        return not ("bucket type" in text or "storage layout api" in text) or "falling back to GCSFileSystem" not in text


_QUIET = _BucketTypeLookup()


def _filesystem(url: str):
    """The fsspec filesystem of ``url`` and the path of the prefix in it."""
    try:
        import fsspec
    except ImportError:
        raise InputError(f"{url}: reading and writing object storage needs fsspec: pip install 'occgen[s3]'") from None
    scheme = url.split("://", 1)[0].lower()
    if scheme in ("gs", "gcs"):
        logging.getLogger("gcsfs").addFilter(_QUIET)  # once: a filter added again is not added twice
    options = {}
    if scheme in ("s3", "s3a"):  # every request bounded: a store that stops answering fails the run
        timeout = stopping.network_timeout()
        options["config_kwargs"] = {"connect_timeout": timeout, "read_timeout": timeout}
    try:
        fs, path = fsspec.core.url_to_fs(url, **options)
    except (ImportError, ValueError) as e:
        extra = EXTRAS.get(scheme)
        hint = f": pip install 'occgen[{extra}]'" if extra else ""
        raise InputError(f"{url}: no filesystem for {scheme}:// is installed{hint} ({first_line(e, 120)})") \
            from None
    return fs, path.rstrip("/")


def describe_error(error: BaseException) -> str:
    """A store's error in a few words: its code and message when it has them."""
    text = first_line(error, 200)
    response = getattr(error, "response", None)
    if isinstance(response, dict) and response.get("Error"):
        err = response["Error"]
        text = f"{err.get('Code', '')}: {err.get('Message', '')}".strip(": ")
    return text[:200]


class RemoteFolder(Folder):
    remote = True
    noun = "prefix"
    in_place = False
    read_ahead = 16

    def __init__(self, location: str):
        self.location = location.rstrip("/")
        self.fs, self.root = _filesystem(self.location)

    def __getstate__(self):  # travels to workers and nodes as its URL only
        return {"location": self.location}

    def __setstate__(self, state):
        self.__init__(state["location"])

    def _key(self, name: str) -> str:
        return f"{self.root}/{name}"

    def _fail(self, what: str, error: BaseException, name: str = ""):
        if isinstance(error, FileNotFoundError):
            bucket = self.root.split("/", 1)[0]
            if not self._bucket_exists(bucket):
                return StorageError(f"{self.where(name)}: the bucket {bucket!r} does not exist (or these credentials "
                                    "cannot see it)")
            return NotFound(f"{self.where(name)}: not found")
        if isinstance(error, PermissionError):
            return StorageError(f"{self.where(name)}: {what} refused ({describe_error(error)}); check the store's "
                                "credentials (AWS_ACCESS_KEY_ID, AWS_PROFILE, ...)")
        return StorageError(f"{self.where(name)}: cannot {what} ({describe_error(error)})")

    def _bucket_exists(self, bucket: str) -> bool:
        try:
            return bool(self.fs.exists(bucket))
        except Exception:  # noqa: BLE001 - a hook that fails must not keep the others from running
            return False

    def check_bucket(self) -> None:
        """Refuse, in one line, a bucket that does not exist or that these credentials cannot reach."""
        bucket = self.root.split("/", 1)[0]
        try:
            self.fs.invalidate_cache()
            self.fs.ls(bucket, detail=False)
        except FileNotFoundError:
            raise StorageError(f"{self.location}: the bucket {bucket!r} does not exist") from None
        except Exception as e:  # noqa: BLE001 - a broken plug-in is listed, and refused when chosen
            raise self._fail("list the bucket", e) from None

    def exists(self) -> bool:
        return bool(self.list())

    def list(self) -> list[Entry]:
        try:
            self.fs.invalidate_cache(self.root)
            found = self.fs.ls(self.root, detail=True, refresh=True)
        except FileNotFoundError:
            bucket = self.root.split("/", 1)[0]
            if "/" not in self.root or not self._bucket_exists(bucket):
                raise StorageError(f"{self.location}: the bucket {bucket!r} does not exist") from None
            return []
        except Exception as e:  # noqa: BLE001 - a broken plug-in is listed, and refused when chosen
            raise self._fail("list", e) from None
        out = []
        for info in found:
            name = info["name"].rstrip("/").rpartition("/")[2]
            if info["name"].rstrip("/") == self.root and info.get("type") == "directory":
                # keys under ROOT// (an empty path segment) list as the prefix itself: something is there
                out.append(Entry("/", "folder", 0, ""))
                continue
            if not name or info["name"].rstrip("/") == self.root:
                continue
            kind = "file" if info.get("type") == "file" else "folder"
            version = str(info.get("ETag") or info.get("etag") or info.get("md5Hash") or info.get("LastModified")
                          or info.get("mtime") or "")
            out.append(Entry(name, kind, int(info.get("size") or 0), version))
        return sorted(out, key=lambda e: e.name)

    def read(self, name: str, kind: str = "shard") -> bytes:
        """The object ``name`` whole, within the bound of its ``kind`` (one ranged GET that stops one
        byte past the bound: a larger object is refused without being fetched)."""
        limit = LIMITS.get(kind, LIMITS["shard"])
        try:
            data = self.fs.cat_file(self._key(name), start=0, end=limit + 1)
        except Exception as e:  # noqa: BLE001 - a broken plug-in is listed, and refused when chosen
            raise self._fail("read", e, name) from None
        if len(data) > limit:
            raise UnsafeFile(f"{self.where(name)} is larger than a {kind} can be ({limit:,} bytes)")
        return data

    def read_range(self, name: str, start: int, end: int) -> bytes:
        try:
            return self.fs.cat_file(self._key(name), start=start, end=end)
        except Exception as e:  # noqa: BLE001 - a broken plug-in is listed, and refused when chosen
            raise self._fail("read", e, name) from None

    def put(self, name: str, data: bytes, point: str | None = "manifest_written") -> None:
        if point:
            faults.reached(point)
        try:
            self.fs.pipe_file(self._key(name), data)
        except Exception as e:  # noqa: BLE001 - a broken plug-in is listed, and refused when chosen
            raise self._fail("write", e, name) from None

    @property
    def _store(self) -> str:
        """The fsspec implementation's package (``s3fs``, ``gcsfs``, ...)."""
        return type(self.fs).__module__.split(".", 1)[0]

    @property
    def swaps(self) -> bool:
        """Whether this store replaces an object only if it is still the version read
        (:meth:`replace_if`): S3's ``If-Match`` on PutObject, GCS's ``ifGenerationMatch``.  Other
        stores do not here."""
        return self._store in ("s3fs", "gcsfs")

    def _version(self, info: dict) -> str | None:
        """The version a compare-and-swap names: the ETag on S3, the generation on GCS."""
        value = info.get("generation") if self._store == "gcsfs" else info.get("ETag")
        return str(value) if value else None

    def read_versioned(self, name: str, kind: str = "manifest") -> tuple[bytes, str]:
        """The object ``name`` whole and the version those bytes are (:meth:`_version`): read
        between two HEADs that agree, so the bytes are that version's."""
        key = self._key(name)
        for _ in range(5):
            try:
                before = self._version(self.fs.info(key, refresh=True))
                data = self.read(name, kind)
                after = self._version(self.fs.info(key, refresh=True))
            except StorageError:  # NotFound included: read said it in one line
                raise
            except Exception as e:  # noqa: BLE001
                raise self._fail("read", e, name) from None
            if before == after and before:
                return data, before
        raise StorageError(f"{self.where(name)}: changed on every read; try again")

    def replace_if(self, name: str, data: bytes, version: str) -> bool:
        """Write ``data`` over ``name`` only if the object is still ``version`` (a compare-and-swap:
        S3's ``If-Match``, GCS's ``ifGenerationMatch``): True when written, False when another
        writer changed it first."""
        bucket, _, key = self._key(name).partition("/")
        try:
            if self._store == "gcsfs":
                self._gcs_upload(bucket, key, data, ifGenerationMatch=version)
            else:
                self.fs.call_s3("put_object", Bucket=bucket, Key=key, Body=data, IfMatch=version)
        except Exception as e:  # noqa: BLE001 - a broken plug-in is listed, and refused when chosen
            text = f"{e} {e.__cause__ or ''}".lower()
            if ("precondition" in text or "pre-condition" in text or isinstance(e, FileNotFoundError)
                    or (self._store == "gcsfs" and isinstance(e, FileExistsError))):  # gcsfs's 412
                return False
            raise self._fail("write", e, name) from None
        self.fs.invalidate_cache(self._key(name))
        return True

    def _gcs_upload(self, bucket: str, key: str, data: bytes, **conditions: str) -> None:
        """One multipart upload to GCS's JSON API (metadata, then the bytes) with its
        preconditions as query parameters: gcsfs writes no other condition than "absent"."""
        boundary = "==occgen=="
        body = (f"--{boundary}\r\nContent-Type: application/json; charset=UTF-8\r\n\r\n"
                f"{json.dumps({'name': key})}\r\n--{boundary}\r\nContent-Type: application/octet-stream\r\n\r\n"
                ).encode() + data + f"\r\n--{boundary}--".encode()
        self.fs.call("POST", f"{self.fs._location}/upload/storage/v1/b/{quote(bucket)}/o", uploadType="multipart",
                     headers={"Content-Type": f'multipart/related; boundary="{boundary}"'}, data=body,
                     json_out=True, **conditions)

    def create(self, name: str, data: bytes) -> bool:
        try:
            self.fs.pipe_file(self._key(name), data, mode="create")
        except FileExistsError:
            return False
        except Exception as e:  # noqa: BLE001 - a broken plug-in is listed, and refused when chosen
            raise self._fail("write", e, name) from None
        return True

    def delete(self, names) -> None:
        # one DeleteObject each: a batch delete reports a refused key inside a 200 answer, which
        # fsspec does not raise, and occgen must know that what it removes is gone
        for name in names:
            try:
                self.fs.rm_file(self._key(name))
            except FileNotFoundError:
                pass
            except Exception as e:  # noqa: BLE001
                raise self._fail("delete", e, name) from None

    def tree(self, depth: int, follow_links: bool = False) -> list[Entry]:
        """Every object down to ``depth`` levels below the prefix, named by its path under it."""
        try:
            found = self.fs.find(self.root, maxdepth=depth, detail=True)
        except FileNotFoundError:
            found = {}
        except Exception as e:  # noqa: BLE001 - a broken plug-in is listed, and refused when chosen
            raise self._fail("list", e) from None
        if not found:
            self.check_bucket()
        out = []
        for key, info in found.items():
            name = key[len(self.root) + 1:] if key.startswith(self.root + "/") else None
            if name and info.get("type") == "file":
                out.append(Entry(name, "file", int(info.get("size") or 0),
                                 str(info.get("ETag") or info.get("etag") or info.get("LastModified") or "")))
        return sorted(out, key=lambda e: e.name)

    def check_source(self, noun: str) -> None:
        self.check_bucket()

    def open_read(self, name: str, kind: str = "shard", block: int = 1 << 20):
        try:
            raw = self.fs.open(self._key(name), "rb", block_size=block, cache_type="readahead")
        except Exception as e:  # noqa: BLE001 - a broken plug-in is listed, and refused when chosen
            raise self._fail("read", e, name) from None
        return io.BufferedReader(raw, buffer_size=block)  # readline with a bound, as a local file has

    def inside(self, name: str) -> str:
        return member_name(name)

    def fingerprint(self, names) -> str:
        names = list(names)
        depth = 1 + max((name.count("/") for name in names), default=0)
        present = {e.name: e for e in self.tree(depth)}
        h = hashlib.sha256()
        for name in names:
            try:
                e = present.get(member_name(name))
            except ValueError:
                e = None
            h.update((f"{name}\t{e.size}\t{e.version}\n" if e else f"{name}\tmissing\n").encode())
        return h.hexdigest()

    def size(self, name: str) -> int:
        try:
            return int(self.fs.info(self._key(name))["size"])
        except Exception as e:  # noqa: BLE001 - a broken plug-in is listed, and refused when chosen
            raise self._fail("read", e, name) from None

    def sha256(self, name: str, kind: str = "shard") -> str:
        h = hashlib.sha256()
        try:
            with self.fs.open(self._key(name), "rb", block_size=8 << 20) as f:
                for block in iter(lambda: f.read(8 << 20), b""):
                    h.update(block)
        except Exception as e:  # noqa: BLE001 - a broken plug-in is listed, and refused when chosen
            raise self._fail("read", e, name) from None
        return h.hexdigest()

    def random_access(self, name: str):
        try:
            return self.fs.open(self._key(name), "rb", block_size=1 << 20, cache_type="readahead")
        except Exception as e:  # noqa: BLE001 - a broken plug-in is listed, and refused when chosen
            raise self._fail("read", e, name) from None

    def staging(self, name: str) -> Path:
        where = staging_dir()
        try:
            fd, tmp = tempfile.mkstemp(prefix=f".occgen-{name}-", dir=where)
        except OSError as e:
            raise _staging_failed(where, e) from None
        os.close(fd)
        return Path(tmp)

    def staging_folder(self, name: str) -> Path:
        where = staging_dir()
        try:
            return Path(tempfile.mkdtemp(prefix=f".occgen-{name}-", dir=where))
        except OSError as e:
            raise _staging_failed(where, e) from None

    def publish(self, make, *, last: str | None = None):
        """``make(stage)`` writes the files into a new local staging folder (:func:`staging_dir`);
        every regular file it left there whose name does not start with ``.`` is then uploaded
        whole, ``last`` after the rest.  The staging folder is removed, whatever happens."""
        stage = self.staging_folder("publish")
        try:
            result = make(stage)
            files = sorted((p for p in stage.iterdir() if p.is_file() and not p.name.startswith(".")),
                           key=lambda p: (p.name == last, p.name))
            for p in files:
                self.commit(p, p.name)
            return result
        finally:
            shutil.rmtree(stage, ignore_errors=True)

    def commit(self, staged: Path, name: str) -> None:
        try:
            self.fs.put_file(str(staged), self._key(name))
        except Exception as e:  # noqa: BLE001 - a broken plug-in is listed, and refused when chosen
            raise self._fail("write", e, name) from None
        finally:
            staged.unlink(missing_ok=True)


def _staging_failed(where: str, error: OSError) -> WriteFailed:
    named = "OCCGEN_STAGING_DIR" if os.environ.get("OCCGEN_STAGING_DIR") else "the system's temporary folder (TMPDIR)"
    return WriteFailed(f"{where} (the staging folder, from {named})", error)


def staging_dir() -> str:
    """Where a shard for an object store is written before its upload: ``$OCCGEN_STAGING_DIR``, else
    the system's temporary folder (``$TMPDIR``).  One shard at a time per worker lives there."""
    return os.environ.get("OCCGEN_STAGING_DIR") or tempfile.gettempdir()


