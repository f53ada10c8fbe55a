"""A folder on a local disk: every object written whole under a hidden temporary name and renamed,
never through a symlink; a listing that tells regular files from symlinks, folders and special
files, which occgen never touches."""

from __future__ import annotations

import hashlib
import os
import shutil
import stat
from contextlib import contextmanager
from pathlib import Path

from ..core import faults, userfiles
from ..core.errors import InputError, WriteFailed
from .folder import Entry, Folder
from .location import local_path

#: what marks a temporary file: ``.NAME.tmp-PID`` beside the file it becomes
TMP_MARK = ".tmp-"


def base_of_temporary(name: str) -> str | None:
    """The name a temporary file stands for (``.part-00001.parquet.tmp-123`` -> ``part-00001.parquet``),
    or None when ``name`` is not one of occgen's temporary files."""
    if TMP_MARK not in name:
        return None
    base, _, pid = name.rpartition(TMP_MARK)
    if not pid.isdigit():
        return None
    return base[1:] if base.startswith(".") else base


def file_sha256(path: Path, kind: str = "shard") -> str:
    """The sha256 of a regular file of ``kind`` (a FIFO or a device is refused, never read)."""
    h = hashlib.sha256()
    with userfiles.open_regular(path, kind) as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def temporary_name(path: Path) -> Path:
    """A hidden name beside ``path`` (readers of the folder skip it) for writing it whole."""
    return path.with_name(f".{path.name}{TMP_MARK}{os.getpid()}")


def refuse_unsafe_target(path: Path) -> None:
    """Refuse to write at ``path`` when a symlink, a folder or a special file stands there: occgen
    never writes through a symlink, nor replaces what it did not write."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    except OSError as e:
        raise WriteFailed(path, e) from None
    if not stat.S_ISREG(st.st_mode):
        kind = "a symlink" if stat.S_ISLNK(st.st_mode) else ("a folder" if stat.S_ISDIR(st.st_mode)
                                                             else "a special file")
        raise WriteFailed(path, f"{kind} stands there; occgen never writes through or over one")


def fresh_temporary(path: Path) -> Path:
    """The temporary name beside ``path``, created as a new, empty regular file of this process's
    own (``O_EXCL``, without following a symlink).  A symlink, folder or special file at ``path``
    or at the temporary name is refused; a stale regular file of the temporary name (a killed
    run's) is removed first.  Any failure is a :class:`WriteFailed` naming ``path``."""
    tmp = temporary_name(path)
    try:
        refuse_unsafe_target(path)
        refuse_unsafe_target(tmp)
        tmp.unlink(missing_ok=True)
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0),
                         0o644))
    except OSError as e:
        raise WriteFailed(path, e) from None
    return tmp


@contextmanager
def staged(path: Path):
    """A temporary name beside ``path`` for the block to write and rename, created fresh (never
    through a symlink); on any failure it is removed, and an OSError becomes a
    :class:`WriteFailed` naming ``path``.  A symlink, folder or special file at ``path`` itself is
    refused before anything is written."""
    tmp = fresh_temporary(path)
    try:
        yield tmp
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise WriteFailed(path, e) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def flush_to_disk(path: Path) -> None:
    """fsync a file or a folder, as a :class:`WriteFailed` naming it when that fails."""
    try:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as e:
        raise WriteFailed(path, e) from None


def write_whole(path: str | os.PathLike, data: bytes, point: str | None = "manifest_written") -> None:
    """Write ``data`` as the file ``path``, whole or not at all (a temporary file renamed), never
    through a symlink; :class:`WriteFailed` naming ``path`` when it cannot.  ``point``: the kill
    point (:mod:`occgen.core.faults`) reached when the temporary file is whole."""
    path = Path(path)
    with staged(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if point:
            faults.reached(point)
        os.replace(tmp, path)


def _kind(st: os.stat_result) -> str:
    if stat.S_ISDIR(st.st_mode):
        return "folder"
    return "file" if stat.S_ISREG(st.st_mode) else "special"


class LocalFolder(Folder):
    remote = False
    noun = "folder"

    def __init__(self, location):
        self.location = str(local_path(location))
        self.path = Path(self.location)

    def exists(self) -> bool:
        return self.path.is_dir()

    def list(self) -> list[Entry]:
        return self._scan(self.path, "")

    @staticmethod
    def _scan(path: Path, prefix: str, follow_links: bool = False) -> list[Entry]:
        out = []
        with os.scandir(path) as entries:
            for e in entries:
                try:
                    st = e.stat(follow_symlinks=follow_links)
                except OSError:  # a link to nothing
                    out.append(Entry(prefix + e.name, "missing", 0, ""))
                    continue
                out.append(Entry(prefix + e.name, "symlink" if e.is_symlink() and not follow_links else _kind(st),
                                 st.st_size, str(st.st_mtime_ns)))
        return sorted(out, key=lambda e: e.name)

    def tree(self, depth: int, follow_links: bool = False) -> list[Entry]:
        """Everything down to ``depth`` levels below the folder, named by its path under it: the
        folders are walked (through a symlink only with ``follow_links``), and a folder at the
        last level is listed as one."""
        out, level = [], [(self.path, "")]
        for k in range(depth):
            deeper = []
            for path, prefix in level:
                for e in self._scan(path, prefix, follow_links):
                    if e.kind == "folder" and k + 1 < depth:
                        deeper.append((self.path / e.name, e.name + "/"))
                    else:
                        out.append(e)
            level = deeper
        return sorted(out, key=lambda e: e.name)

    def entry(self, name: str) -> Entry | None:
        try:
            st = os.stat(self.path / name)
        except FileNotFoundError:
            return None
        return Entry(name, _kind(st), st.st_size, str(st.st_mtime_ns))

    def check_source(self, noun: str) -> None:
        if not self.path.is_dir():
            raise InputError(f"{noun} {self.location} does not exist")

    def open_read(self, name: str, kind: str = "shard", block: int = 1 << 20):
        return userfiles.open_regular(self.path / name, kind)

    def inside(self, name: str) -> str:
        if os.path.isabs(name):
            raise ValueError(f"file name {name!r} is an absolute path")
        root = self.path.resolve()
        path = (root / name).resolve()
        if root != path and root not in path.parents:
            raise ValueError(f"file name {name!r} escapes its folder")
        return path.relative_to(root).as_posix()

    def fingerprint(self, names) -> str:
        h = hashlib.sha256()
        for name in names:
            path = self.path / name
            try:
                st = path.stat()
                h.update(f"{path}\t{st.st_size}\t{st.st_mtime_ns}\n".encode())
            except OSError:
                h.update(f"{path}\tmissing\n".encode())
        return h.hexdigest()

    def read(self, name: str, kind: str = "shard") -> bytes:
        return userfiles.read_bytes(self.path / name, kind)

    def read_range(self, name: str, start: int, end: int) -> bytes:
        with open(self.path / name, "rb") as f:
            f.seek(start)
            return f.read(end - start)

    def put(self, name: str, data: bytes, point: str | None = "manifest_written") -> None:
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
        """Remove each file ``name`` (a path under the folder), and the folders under it that this
        leaves empty."""
        for name in names:
            (self.path / name).unlink(missing_ok=True)
            parent = (self.path / name).parent
            while parent != self.path and self.path in parent.parents:
                try:
                    parent.rmdir()
                except OSError:
                    break
                parent = parent.parent

    def sha256(self, name: str, kind: str = "shard") -> str:
        return file_sha256(self.path / name, kind)

    def size(self, name: str) -> int:
        """The size of the regular file ``name`` (a FIFO, a device or a folder is refused)."""
        return userfiles.check_regular(self.path / name, "shard").st_size

    def random_access(self, name: str):
        return str(self.path / name)

    def staging(self, name: str) -> Path:
        return fresh_temporary(self.path / name)

    def staging_folder(self, name: str) -> Path:
        """A new, empty hidden folder inside this one (``.NAME.tmp-PID``) for files to commit."""
        path = temporary_name(self.path / name)
        if path.is_dir() and not path.is_symlink():  # a killed run's of this pid: ours
            shutil.rmtree(path)
        try:
            path.mkdir()
        except OSError as e:
            raise WriteFailed(path, e) from None
        return path

    def publish(self, make, *, last: str | None = None):
        """``make(folder)`` writes the files straight into this folder, each whole (:func:`write_whole`),
        ``last`` last."""
        return make(self.path)

    def commit(self, staged: Path, name: str) -> None:
        target = self.path / name
        if target.parent != self.path:  # a file under a folder of the output (a Lance dataset's)
            target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staged, target)

    def sync(self, names) -> None:
        for name in names:
            flush_to_disk(self.path / name)
        flush_to_disk(self.path)  # the renames
