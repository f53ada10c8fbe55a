"""Storage: one interface over a local folder and an object-store prefix.

Every stage reaches its output folder, and the occgen folders it reads, through a
:class:`Folder`: list what is directly in it, read an object whole or a byte range of it, write an
object whole, commit a finished local file as an object, create an object only when it does not
exist, and delete.  :func:`folder` opens one from a local path or a URL.

* :class:`LocalFolder`: a folder on a local disk.  An object is written under a hidden temporary
  name beside it and renamed when whole; nothing is ever written through a symlink; a listing
  tells regular files from symlinks, folders and special files, which occgen never touches.
* :class:`RemoteFolder`: a prefix in an object store, through fsspec (``s3://`` with s3fs,
  ``gs://`` with gcsfs, and whatever other filesystem fsspec opens).  A PUT, or a completed
  multipart upload, is atomic: an object is visible whole or not at all, so there is no
  temporary name and no rename.  :meth:`Folder.create` is a conditional write
  (``If-None-Match: *``).  Credentials and endpoints come from the store's own environment
  (``AWS_ACCESS_KEY_ID``, ``AWS_ENDPOINT_URL``, ``AWS_PROFILE``, the Google defaults ...).

A location is a URL when it has a scheme (``s3://bucket/prefix``); ``file://`` URLs and plain
paths are local folders.
"""

from __future__ import annotations

import hashlib
import os
import re
import stat
import tempfile
from dataclasses import dataclass
from pathlib import Path

from . import stopping
from .errors import InputError, OccgenError, first_line

_SCHEME = re.compile(r"^([a-zA-Z][a-zA-Z0-9+.-]*)://")
#: the extra that installs each scheme's filesystem
EXTRAS = {"s3": "s3", "s3a": "s3", "gs": "gcs", "gcs": "gcs"}


class StorageError(OccgenError):
    """A store that cannot be reached or used: no such bucket, refused credentials, a server
    that does not answer.  The message is one line naming the location."""


class NotFound(StorageError):
    """No object of that name (in a bucket that exists)."""


def is_url(location) -> bool:
    """Whether ``location`` names an object-store prefix (a URL with a scheme other than ``file``)."""
    if not isinstance(location, str):
        return False
    match = _SCHEME.match(location)
    return match is not None and match.group(1).lower() != "file"


def check_prefix(location) -> None:
    """Refuse an output URL that is not a plain prefix: one with a query or a fragment
    (``s3://b/out?versionId=1``, which a store would write as one odd key), or with an empty path
    segment (``s3://b/out//x``, whose objects a listing of ``s3://b/out/x`` does not see)."""
    if not is_url(location):
        return
    _, _, rest = location.partition("://")
    if "?" in rest or "#" in rest:
        raise InputError(f"{location}: an output URL is a plain prefix, without a query or a fragment "
                         "('?' or '#')")
    if "//" in rest.rstrip("/"):
        raise InputError(f"{location}: an output URL has no empty path segment ('//')")


def local_only(location, what: str) -> None:
    """Refuse, before any work, a URL where ``what`` (a checkpoint, a report folder) is written to
    a local disk only."""
    if is_url(location):
        raise InputError(f"{location} is a URL; {what} is written to a local disk only "
                         "(docs/pipeline.md#object-storage lists what takes URLs)")


def local_path(location) -> Path:
    """The local path of a location that is not a URL (``file://`` stripped)."""
    text = os.fspath(location)
    if text.startswith("file://"):
        text = text[len("file://"):]
    return Path(text)


def join(location, name: str):
    """The location of ``name`` inside the folder ``location``: a URL string for a URL, a
    :class:`~pathlib.Path` for a local folder."""
    if is_url(location):
        return location.rstrip("/") + "/" + name
    return local_path(location) / name


def split(location) -> tuple[str, str]:
    """A member's location as (its folder's location, its name)."""
    if is_url(location):
        head, _, name = location.rstrip("/").rpartition("/")
        return head, name
    path = local_path(location)
    return str(path.parent), path.name


def same_or_inside(a, b) -> str | None:
    """How location ``a`` stands to ``b``: ``"same"``, ``"inside"`` (a lies inside b),
    ``"contains"`` (a contains b), or None when they are apart.  A URL and a local path are
    always apart."""
    if is_url(a) != is_url(b):
        return None
    if is_url(a):
        x, y = _normal_url(a), _normal_url(b)
        if x == y:
            return "same"
        if x.startswith(y + "/"):
            return "inside"
        if y.startswith(x + "/"):
            return "contains"
        return None
    x, y = local_path(a).resolve(), local_path(b).resolve()
    if x == y:
        return "same"
    if y in x.parents:
        return "inside"
    if x in y.parents:
        return "contains"
    return None


def _normal_url(url: str) -> str:
    scheme, _, rest = url.partition("://")
    scheme = {"s3a": "s3", "gcs": "gs"}.get(scheme.lower(), scheme.lower())
    return scheme + "://" + re.sub("/+", "/", rest).strip("/")


@dataclass(frozen=True)
class Entry:
    """One thing directly in a folder: ``kind`` is ``file`` for a regular file or an object,
    else ``symlink``, ``folder`` or ``special``; ``version`` is what changes when it is rewritten
    (modification time, or the store's ETag)."""

    name: str
    kind: str
    size: int
    version: str


class Folder:
    """The interface both backends give (see the module's text)."""

    location: str
    remote: bool
    #: whether :meth:`replace_if` (a compare-and-swap on an object's version) is there
    swaps: bool = False

    def where(self, name: str = "") -> str:
        """The location of ``name`` in this folder, as text for messages."""
        return str(join(self.location, name)) if name else str(self.location)

    def list(self) -> list[Entry]: ...
    def exists(self) -> bool: ...
    def read(self, name: str, kind: str = "shard") -> bytes: ...
    def read_range(self, name: str, start: int, end: int) -> bytes: ...
    def put(self, name: str, data: bytes, point: str | None = "manifest_written") -> None:
        """Write the object ``name`` whole; ``point``: the kill point reached just before it is
        visible (:mod:`occgen.faults`)."""

    def create(self, name: str, data: bytes) -> bool: ...
    def delete(self, names) -> None: ...

    def staging(self, name: str) -> Path:
        """A new, empty local file in which to write ``name`` before :meth:`commit`."""
        ...

    def commit(self, staged: Path, name: str) -> None:
        """Make the finished local file ``staged`` (from :meth:`staging`) the object ``name``, whole."""
        ...

    def sync(self, names) -> None:
        """Make what was committed durable (a local disk's fsync; an object store's PUT already is)."""

    def sha256(self, name: str) -> str:
        return hashlib.sha256(self.read(name)).hexdigest()


# ------------------------------------------------------------------------------------- local

class LocalFolder(Folder):
    remote = False

    def __init__(self, location):
        self.location = str(local_path(location))
        self.path = Path(self.location)

    def exists(self) -> bool:
        return self.path.is_dir()

    def list(self) -> list[Entry]:
        out = []
        with os.scandir(self.path) as entries:
            for e in entries:
                st = e.stat(follow_symlinks=False)
                if e.is_symlink():
                    kind = "symlink"
                elif stat.S_ISDIR(st.st_mode):
                    kind = "folder"
                elif stat.S_ISREG(st.st_mode):
                    kind = "file"
                else:
                    kind = "special"
                out.append(Entry(e.name, kind, st.st_size, str(st.st_mtime_ns)))
        return sorted(out, key=lambda e: e.name)

    def read(self, name: str, kind: str = "shard") -> bytes:
        from . import userfiles

        return userfiles.read_bytes(self.path / name, kind)

    def read_range(self, name: str, start: int, end: int) -> bytes:
        with open(self.path / name, "rb") as f:
            f.seek(start)
            return f.read(end - start)

    def put(self, name: str, data: bytes, point: str | None = "manifest_written") -> None:
        from .store import write_whole

        write_whole(self.path / name, data, point)

    def create(self, name: str, data: bytes) -> bool:
        try:
            fd = os.open(self.path / name, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        return True

    def delete(self, names) -> None:
        for name in names:
            (self.path / name).unlink(missing_ok=True)

    def sha256(self, name: str) -> str:
        from .store import file_sha256

        return file_sha256(self.path / name)

    def staging(self, name: str) -> Path:
        from .store import _fresh_temporary

        return _fresh_temporary(self.path / name)

    def commit(self, staged: Path, name: str) -> None:
        os.replace(staged, self.path / name)

    def sync(self, names) -> None:
        from .store import _flush_to_disk

        for name in names:
            _flush_to_disk(self.path / name)
        _flush_to_disk(self.path)  # the renames


# ------------------------------------------------------------------------------------ remote

def _filesystem(url: str):
    """The fsspec filesystem of ``url`` and the path of the prefix in it."""
    try:
        import fsspec
    except ImportError:
        raise InputError(f"{url}: reading and writing object storage needs fsspec: pip install 'occgen[s3]'") from None
    scheme = url.split("://", 1)[0].lower()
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
        except Exception:  # noqa: BLE001 - unknown is "not seen"
            return False

    def check_bucket(self) -> None:
        """Refuse, in one line, a bucket that does not exist or that these credentials cannot reach."""
        bucket = self.root.split("/", 1)[0]
        try:
            self.fs.invalidate_cache()
            self.fs.ls(bucket, detail=False)
        except FileNotFoundError:
            raise StorageError(f"{self.location}: the bucket {bucket!r} does not exist") from None
        except Exception as e:  # noqa: BLE001 - every failure of the store is one line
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
        except Exception as e:  # noqa: BLE001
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
        from .userfiles import LIMITS, UnsafeFile

        limit = LIMITS.get(kind, LIMITS["shard"])
        try:
            data = self.fs.cat_file(self._key(name), start=0, end=limit + 1)
        except Exception as e:  # noqa: BLE001
            raise self._fail("read", e, name) from None
        if len(data) > limit:
            raise UnsafeFile(f"{self.where(name)} is larger than a {kind} can be ({limit:,} bytes)")
        return data

    def read_range(self, name: str, start: int, end: int) -> bytes:
        try:
            return self.fs.cat_file(self._key(name), start=start, end=end)
        except Exception as e:  # noqa: BLE001
            raise self._fail("read", e, name) from None

    def put(self, name: str, data: bytes, point: str | None = "manifest_written") -> None:
        from . import faults

        if point:
            faults.reached(point)
        try:
            self.fs.pipe_file(self._key(name), data)
        except Exception as e:  # noqa: BLE001
            raise self._fail("write", e, name) from None

    @property
    def swaps(self) -> bool:
        """Whether this store replaces an object only if it is still the version read
        (:meth:`replace_if`): S3's ``If-Match`` on PutObject.  Other stores do not here."""
        return type(self.fs).__module__.startswith("s3fs")

    def read_versioned(self, name: str, kind: str = "manifest") -> tuple[bytes, str]:
        """The object ``name`` whole and the version (ETag) those bytes are: read between two
        HEADs that agree, so the bytes are that version's."""
        key = self._key(name)
        for _ in range(5):
            try:
                before = self.fs.info(key, refresh=True).get("ETag")
                data = self.read(name, kind)
                after = self.fs.info(key, refresh=True).get("ETag")
            except StorageError:  # NotFound included: read said it in one line
                raise
            except Exception as e:  # noqa: BLE001
                raise self._fail("read", e, name) from None
            if before == after and before:
                return data, before
        raise StorageError(f"{self.where(name)}: changed on every read; try again")

    def replace_if(self, name: str, data: bytes, version: str) -> bool:
        """Write ``data`` over ``name`` only if the object is still ``version`` (a compare-and-swap,
        S3's ``If-Match``): True when written, False when another writer changed it first."""
        bucket, _, key = self._key(name).partition("/")
        try:
            self.fs.call_s3("put_object", Bucket=bucket, Key=key, Body=data, IfMatch=version)
        except Exception as e:  # noqa: BLE001
            text = f"{e} {e.__cause__ or ''}".lower()
            if "precondition" in text or "pre-condition" in text or isinstance(e, FileNotFoundError):
                return False
            raise self._fail("write", e, name) from None
        self.fs.invalidate_cache(self._key(name))
        return True

    def create(self, name: str, data: bytes) -> bool:
        try:
            self.fs.pipe_file(self._key(name), data, mode="create")
        except FileExistsError:
            return False
        except Exception as e:  # noqa: BLE001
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

    def tree(self, depth: int) -> list[Entry]:
        """Every object down to ``depth`` levels below the prefix, named by its path under it."""
        try:
            found = self.fs.find(self.root, maxdepth=depth, detail=True)
        except FileNotFoundError:
            found = {}
        except Exception as e:  # noqa: BLE001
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

    def size(self, name: str) -> int:
        try:
            return int(self.fs.info(self._key(name))["size"])
        except Exception as e:  # noqa: BLE001
            raise self._fail("read", e, name) from None

    def staging(self, name: str) -> Path:
        fd, tmp = tempfile.mkstemp(prefix=f".occgen-{name}-", dir=staging_dir())
        os.close(fd)
        return Path(tmp)

    def commit(self, staged: Path, name: str) -> None:
        try:
            self.fs.put_file(str(staged), self._key(name))
        except Exception as e:  # noqa: BLE001
            raise self._fail("write", e, name) from None
        finally:
            staged.unlink(missing_ok=True)


def staging_dir() -> str:
    """Where a shard for an object store is written before its upload: ``$OCCGEN_STAGING_DIR``, else
    the system's temporary folder (``$TMPDIR``).  One shard at a time per worker lives there."""
    return os.environ.get("OCCGEN_STAGING_DIR") or tempfile.gettempdir()


def publish(location: str, make, *, last: str | None = None):
    """Make files locally and put them in the prefix ``location`` of an object store: ``make(stage)``
    writes them into a new local staging folder (:func:`staging_dir`) and returns its result;
    every regular file it left there whose name does not start with ``.`` is then uploaded whole,
    ``last`` (the file that says the others are complete) after the rest.  The staging folder is
    removed, whatever happens.  The caller holds the prefix's lock."""
    import shutil

    target = folder(location)
    stage = Path(tempfile.mkdtemp(prefix=".occgen-publish-", dir=staging_dir()))
    try:
        result = make(stage)
        files = sorted((p for p in stage.iterdir() if p.is_file() and not p.name.startswith(".")),
                       key=lambda p: (p.name == last, p.name))
        for p in files:
            target.commit(p, p.name)
        return result
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def folder(location) -> Folder:
    """The folder at ``location``: a :class:`RemoteFolder` for a URL, else a :class:`LocalFolder`."""
    if isinstance(location, Folder):
        return location
    return RemoteFolder(location) if is_url(location) else LocalFolder(location)


def read_member(location, kind: str = "shard") -> bytes:
    """The bytes of the file or object at ``location`` (a path or a URL): a user's file of ``kind``
    read safely (:func:`occgen.userfiles.read_bytes`), or an object within the bound of its kind."""
    if not is_url(location):
        from . import userfiles

        return userfiles.read_bytes(local_path(location), kind)
    head, name = split(location)
    return RemoteFolder(head).read(name, kind)


def random_access(location):
    """What ``pyarrow.parquet.ParquetFile`` should open for ``location``: a local path as it is (read
    natively), or a seekable file over the object that reads only the byte ranges asked for (a
    footer, then row groups)."""
    if not is_url(location):
        return str(local_path(location))
    head, name = split(location)
    remote = RemoteFolder(head)
    try:
        return remote.fs.open(remote._key(name), "rb", block_size=1 << 20, cache_type="readahead")
    except Exception as e:  # noqa: BLE001
        raise remote._fail("read", e, name) from None


def member_sha256(location, kind: str) -> str:
    """The sha256 of the file or object at ``location``, read in blocks."""
    if not is_url(location):
        from .store import file_sha256

        return file_sha256(local_path(location), kind)
    head, name = split(location)
    remote = RemoteFolder(head)
    h = hashlib.sha256()
    try:
        with remote.fs.open(remote._key(name), "rb", block_size=8 << 20) as f:
            for block in iter(lambda: f.read(8 << 20), b""):
                h.update(block)
    except Exception as e:  # noqa: BLE001
        raise remote._fail("read", e, name) from None
    return h.hexdigest()


def fetch_many(folder: Folder, names, kind: str, in_flight: int = 16):
    """Yield ``(name, bytes or the OSError/StorageError it raised)`` for each of ``names``, in order,
    reading up to ``in_flight`` at once (threads): a store's latency overlaps, and at most
    ``in_flight`` objects are held at a time."""
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    def get(name):
        try:
            return folder.read(name, kind)
        except (OSError, OccgenError) as e:
            return e

    names = iter(names)
    with ThreadPoolExecutor(max_workers=in_flight) as pool:
        window = deque()
        for name in names:
            window.append((name, pool.submit(get, name)))
            if len(window) >= in_flight:
                done_name, future = window.popleft()
                yield done_name, future.result()
        while window:
            done_name, future = window.popleft()
            yield done_name, future.result()
