"""Faces from an image folder in the identity layout ``Name/Name_0001.jpg``: on a local disk or
under a prefix in object storage (``s3://bucket/faces/Name/Name_0001.jpg``), listed once through
its :class:`~occgen.storage.Folder`, each face read when drawn."""

from __future__ import annotations

import hashlib
import os
from typing import Iterator

from ... import storage
from ...core import userfiles
from ...core.errors import InputError
from . import BadFace, FaceRecord, face_record

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".webp"}


class FolderFaces:
    format = "folder"

    def __init__(self, location):
        self.folder = storage.folder(location)
        self.root = self.folder.where()
        if not self.folder.exists():
            raise InputError(f"face folder {self.root} does not exist")
        self.entries = [e for e in self.folder.tree(2, follow_links=True)
                        if e.name.count("/") == 1 and e.kind != "folder"
                        and os.path.splitext(e.name)[1].lower() in IMAGE_SUFFIXES]
        # in the order of the names' parts (identity, then file), as a path sorts
        self.entries.sort(key=lambda e: e.name.split("/"))
        for e in self.entries:
            if e.kind == "special":  # a FIFO, a device, a socket, or a link to one: never opened
                userfiles.check_regular(self.folder.where(e.name), "face")
            try:
                e.name.encode("utf-8")
            except UnicodeEncodeError:
                raise InputError(f"{self.root}: the name {os.fsencode(e.name)!r} is not valid UTF-8; face ids and "
                                 "identities are recorded as UTF-8 text: rename it") from None
        if not self.entries:
            raise InputError(f"{self.root} holds no images in the layout Name/Name_0001.jpg")

    def __len__(self) -> int:
        return len(self.entries)

    def fingerprint(self) -> str:
        """Every image's name in the folder, size and version (its modification time, or the
        store's ETag), from the listing: a renamed, replaced, added or removed face changes it."""
        h = hashlib.sha256()
        for e in self.entries:
            h.update((f"{e.name}\t{e.size}\t{e.version}\n" if e.kind != "missing" else f"{e.name}\tmissing\n").encode())
        return h.hexdigest()

    def identity(self, index: int) -> str:
        return self.entries[index].name.split("/", 1)[0]

    def face_id(self, index: int) -> str:
        """``Name/Name_0001.jpg``: the file's path inside the folder."""
        return self.entries[index].name

    def get(self, index: int) -> FaceRecord:
        name = self.entries[index].name
        try:
            data = self.folder.read(name, "face")
        except userfiles.UnsafeFile as e:
            raise BadFace(str(e), reason="unreadable") from None
        except storage.NotFound:
            raise BadFace(f"{name}: unreadable (gone since it was listed)", reason="unreadable") from None
        except OSError as e:
            raise BadFace(f"{name}: unreadable ({e.strerror})", reason="unreadable") from None
        try:
            return face_record(index, name, self.identity(index), data)
        except BadFace as e:
            raise BadFace.wrap(name, e) from None

    def __iter__(self) -> Iterator[FaceRecord | BadFace]:
        for i in range(len(self)):
            try:
                yield self.get(i)
            except BadFace as e:
                yield BadFace(str(e), i, getattr(e, "reason", None))


def open_source(location) -> FolderFaces:
    """The folder face source at ``location``: a local folder, or a prefix in object storage."""
    return FolderFaces(location)
