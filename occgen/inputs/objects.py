"""The objects an extract run wrote, as compose's scenes and eval's probes draw them: a split's
ids and categories (:class:`ObjectBank`), with their pixels read from the object pack."""

from __future__ import annotations

import hashlib
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

from .. import formats, storage
from ..core.errors import OccgenError, OccgenWarning
from ..formats import open_input
from .objectpack import ObjectPack, PackError, default_cache_dir, write_pack


class ObjectsError(OccgenError, ValueError):
    """An objects folder that holds no objects to draw."""


@dataclass
class ObjectBank:
    """The objects of one split of an extract output, drawn by index.

    The bank itself holds ids and categories only.  The objects' PNG bytes come from an object
    pack (:mod:`occgen.inputs.objectpack`) from which every worker reads the objects it draws: memory
    does not grow with the number of objects.  The pack is a cache: made once per objects folder,
    split and content, in the cache folder, and every later compose or eval on those objects
    reuses it (:meth:`open_pack`).
    """

    ids: list[str]
    categories: list[str]
    folder: str
    split: str
    fingerprint: bytes
    pack: ObjectPack | None = None
    #: the cache folder the pack was opened from; a worker on another node, where no pack of these
    #: objects is yet, makes its own there (once per node) from the objects folder
    cache_dir: str | None = None
    opened: bool = False
    #: the identity (:meth:`ObjectPack.identity`) of the pack file this bank checked or made: a copy
    #: of the bank in a worker that opens the same file does not read it whole again
    checked: tuple | None = None

    def __len__(self) -> int:
        return len(self.ids)

    def __getstate__(self):  # the pack travels as its path; on a node without it, it is made again
        return dict(self.__dict__, pack=None)

    def png(self, j: int) -> bytes:
        if self.pack is None:
            if not self.opened:
                raise RuntimeError("the object bank has no pack yet: call open_pack(folder) first")
            self.open_pack(self.cache_dir)
        return self.pack[j]

    def pack_path(self, cache_dir: str | os.PathLike | None = None) -> Path:
        """Where this bank's pack lives: in the cache folder (:func:`occgen.inputs.objectpack.default_cache_dir`),
        named by the objects' fingerprint, so runs on the same objects share it."""
        return Path(cache_dir or default_cache_dir()) / f"objects-{self.fingerprint.hex()[:40]}.pack"

    def open_pack(self, cache_dir: str | os.PathLike | None = None) -> Path:
        """Open this bank's pack from the cache folder, writing it there first when no pack of these
        objects is there.  The objects folder is only read: it may be read-only."""
        self.cache_dir, self.opened = (str(cache_dir) if cache_dir is not None else None), True
        path = self.pack_path(cache_dir)
        try:
            pack = ObjectPack(path)
            if pack.fingerprint == self.fingerprint and len(pack) == len(self.ids):
                identity = pack.identity()
                if identity != self.checked:  # a worker opening the file its planner checked skips it
                    pack.verify()  # a cache folder may be shared: its pack is checked like an input
                self.pack, self.checked = pack, identity
                return path
        except PackError as e:
            if path.exists():
                warnings.warn(f"{e}; making the object pack again", OccgenWarning, stacklevel=2)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise storage.WriteFailed(path.parent, e) from None
        write_pack(path, self.fingerprint, len(self.ids), self._stream_png())
        self.pack = ObjectPack(path)
        self.checked = self.pack.identity()
        return path

    def _stream_png(self):
        for e in formats.shard_entries(self.folder):
            for batch in formats.open_shard(e["path"], e["sha256"]).iter_batches(batch_size=64, columns=["split", "image"]):
                for split, image in zip(batch.column("split").to_pylist(), batch.column("image").to_pylist()):
                    if split == self.split:
                        yield image["bytes"]


def load_objects(folder: str, split: str) -> ObjectBank:
    """The objects of ``split`` from an extract output folder, in shard order (without their
    pixels: see :meth:`ObjectBank.open_pack`)."""
    manifest = open_input(folder, ["objects"])
    table = formats.read_table(folder, columns=["object_id", "split", "category"])
    ids, cats = [], []
    for oid, sp, cat in zip(*(table.column(c).to_pylist() for c in ["object_id", "split", "category"])):
        if sp == split:
            ids.append(oid)
            cats.append(cat)
    if not ids:
        raise ObjectsError(f"{folder} holds no objects of split {split!r}")
    shards = "".join(e["sha256"] for e in sorted(manifest["shards"], key=lambda e: e["index"]))
    digest = hashlib.sha256(f"{shards}/{split}".encode()).digest()
    return ObjectBank(ids, cats, str(folder), split, digest)
