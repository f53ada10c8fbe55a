"""Faces from an image folder in the identity layout ``Name/Name_0001.jpg``."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

from .. import storage, userfiles
from ..errors import InputError
from ..stage import files_fingerprint
from . import BadFace, FaceRecord, face_record

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".webp"}


class FolderFaces:
    format = "folder"

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"face folder {self.root} does not exist")
        self.files = sorted(p for p in self.root.glob("*/*")
                            if p.suffix.lower() in IMAGE_SUFFIXES and not p.is_dir())
        for p in self.files:
            if not p.is_file():  # a FIFO, a device, a socket, or a link to one: never opened
                userfiles.check_regular(p, "face")
            try:
                f"{p.parent.name}/{p.name}".encode("utf-8")
            except UnicodeEncodeError:
                raise InputError(f"{self.root}: the name {os.fsencode(p.parent.name + '/' + p.name)!r} is not valid "
                                 "UTF-8; face ids and identities are recorded as UTF-8 text: rename it") from None
        if not self.files:
            raise InputError(f"{self.root} holds no images in the layout Name/Name_0001.jpg")
        self._prefix = len(str(self.files[0].parent.parent)) + 1

    def __len__(self) -> int:
        return len(self.files)

    def fingerprint(self) -> str:
        """Every image's path, size and modification time (see :func:`occgen.stage.files_fingerprint`)."""
        return files_fingerprint(self.files, self.root)

    def identity(self, index: int) -> str:
        return self.files[index].parent.name

    def face_id(self, index: int) -> str:
        """``Name/Name_0001.jpg``: the file's path inside the folder (a string slice, since
        ``Path.relative_to`` costs more than decoding a small face)."""
        return str(self.files[index])[self._prefix:]

    def get(self, index: int) -> FaceRecord:
        path = self.files[index]
        try:
            data = userfiles.read_bytes(path, "face")
        except userfiles.UnsafeFile as e:
            raise BadFace(str(e), reason="unreadable") from None
        except OSError as e:
            raise BadFace(f"{self.face_id(index)}: unreadable ({e.strerror})", reason="unreadable") from None
        try:
            return face_record(index, self.face_id(index), self.identity(index), data)
        except BadFace as e:
            raise BadFace.wrap(self.face_id(index), e) from None

    def __iter__(self) -> Iterator[FaceRecord | BadFace]:
        for i in range(len(self)):
            try:
                yield self.get(i)
            except BadFace as e:
                yield BadFace(str(e), i, getattr(e, "reason", None))


class RemoteFolderFaces:
    """Faces from an image prefix in object storage, in the same identity layout
    (``s3://bucket/faces/Name/Name_0001.jpg``): listed once, each face read when drawn."""

    format = "folder"

    def __init__(self, url: str):
        self.root = url.rstrip("/")
        self.folder = storage.folder(self.root)
        self.entries = [e for e in self.folder.tree(2)
                        if e.name.count("/") == 1 and os.path.splitext(e.name)[1].lower() in IMAGE_SUFFIXES]
        if not self.entries:
            raise InputError(f"{self.root} holds no images in the layout Name/Name_0001.jpg")

    def __len__(self) -> int:
        return len(self.entries)

    def fingerprint(self) -> str:
        """Every image's name, size and ETag, from the listing."""
        import hashlib

        h = hashlib.sha256()
        for e in self.entries:
            h.update(f"{e.name}\t{e.size}\t{e.version}\n".encode())
        return h.hexdigest()

    def identity(self, index: int) -> str:
        return self.entries[index].name.split("/", 1)[0]

    def face_id(self, index: int) -> str:
        return self.entries[index].name

    def get(self, index: int) -> FaceRecord:
        name = self.entries[index].name
        if self.entries[index].size > userfiles.LIMITS["face"]:
            raise BadFace(f"{name}: larger than a face can be", reason="unreadable")
        try:
            data = self.folder.read(name, "face")
        except storage.NotFound:
            raise BadFace(f"{name}: unreadable (gone since it was listed)", reason="unreadable") from None
        try:
            return face_record(index, name, self.identity(index), data)
        except BadFace as e:
            raise BadFace.wrap(name, e) from None

    __iter__ = FolderFaces.__iter__


def open_source(path) -> "FolderFaces":
    """The folder face source at ``path``: a local one, or one in object storage."""
    return RemoteFolderFaces(path) if storage.is_url(path) else FolderFaces(path)
