"""The protocol's faces, aligned once: each photo of the pairs to the canonical 112x112 crop, in
worker processes, and kept in the cache folder under the photo's fingerprint, so that a second
evaluation of the same photos (another model, another fold of them, a subset) aligns nothing.

An entry is the sha256 of the photo's bytes with the aligner's version and ``centre_fallback``:
a photo that changes, or another aligner, is aligned again; a photo that moves is not.  A face
that no detector found is kept as such (it is not looked for again); a photo that could not be
read is not kept.  Entries are written under a temporary name and renamed, so a run that stops,
or two runs at once, leave only whole entries; an entry that cannot be read is aligned again.
"""

from __future__ import annotations

import hashlib
import io
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core import imageio
from ..core.progress import Progress, plan
from ..inputs.faces.align import NoFace, canonical_with_path
from ..runtime import engine
from ..storage import NotFound, WriteFailed
from ..storage.local import staged
from . import protocols

#: the aligner's version in the cache's keys: raised when alignment changes what it makes
ALIGNER_VERSION = 1

#: the cache's subfolder
FOLDER = f"aligned-faces-v{ALIGNER_VERSION}"

#: photos a worker aligns per task
CHUNK = 32


def fingerprint(data: bytes, centre_fallback: bool) -> str:
    """The cache key of a photo's bytes, aligned with or without the centre fallback."""
    h = hashlib.sha256(data)
    h.update(f"|aligner {ALIGNER_VERSION}|centre {int(bool(centre_fallback))}".encode())
    return h.hexdigest()


class FaceCache:
    """Aligned crops by fingerprint, in ``folder`` (None: no cache)."""

    def __init__(self, folder: str | os.PathLike | None):
        self.folder = Path(folder) / FOLDER if folder is not None else None

    def _path(self, key: str) -> Path:
        return self.folder / key[:2] / f"{key}.npz"

    def get(self, key: str) -> tuple[np.ndarray | None, str] | None:
        """(crop or None, how it was found) for a kept entry, else None."""
        if self.folder is None:
            return None
        try:
            with np.load(self._path(key), allow_pickle=False) as z:
                how = str(z["how"])
                crop = z["crop"] if "crop" in z.files else None
        except (OSError, ValueError, KeyError):  # none kept, or a damaged entry: align again
            return None
        if crop is not None and (crop.shape != (112, 112, 3) or crop.dtype != np.uint8):
            return None
        return crop, how

    def put(self, key: str, crop: np.ndarray | None, how: str) -> None:
        """Keep an entry; a cache that cannot be written is skipped (the run goes on)."""
        if self.folder is None:
            return
        path = self._path(key)
        buffer = io.BytesIO()
        np.savez_compressed(buffer, how=np.array(how), **({"crop": crop} if crop is not None else {}))
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with staged(path) as tmp:
                tmp.write_bytes(buffer.getvalue())
                os.replace(tmp, path)
        except (OSError, WriteFailed):  # a read-only or full cache folder
            pass


def align_one(data: bytes | None, centre_fallback: bool) -> tuple[np.ndarray | None, str]:
    """A photo's canonical crop and how it was found, or (None, why not); ``data`` None: the
    photo could not be read."""
    if data is None:
        return None, "unreadable"
    try:
        return canonical_with_path(imageio.decode_rgb(data), centre_fallback)
    except NoFace:
        return None, "not_found"
    except imageio.BadImage:
        return None, "unreadable"


def read_photo(face: protocols.Face) -> bytes | None:
    """The photo's bytes; None when it is missing or not readable (counted, as an unreadable
    photo is); a store that fails stops the run."""
    try:
        return face.read()
    except (OSError, NotFound):
        return None


@dataclass(frozen=True)
class AlignTask:
    """Align chunk ``i`` of ``faces`` (in a worker), keeping each crop in the cache: each item a
    face, its cache key and the photo's bytes where they were read for the key (else None)."""

    faces: tuple
    centre_fallback: bool
    cache: str | None
    start_method = "forkserver"

    def __call__(self, i: int) -> tuple[int, list]:
        cache, out = FaceCache(self.cache), []
        for face, key, data in self.faces[i * CHUNK:(i + 1) * CHUNK]:
            data = data if data is not None else read_photo(face)  # read once: for its key, or here
            crop, how = align_one(data, self.centre_fallback)
            if data is not None and how != "unreadable":
                cache.put(key or fingerprint(data, self.centre_fallback), crop, how)
            out.append((face.key, crop, how))
        return i, out


def align_faces(pairs: list, centre_fallback: bool, progress: Progress | None = None, workers: int = 1,
                cache_dir: str | os.PathLike | None = None
                ) -> tuple[dict[str, np.ndarray | None], dict[str, str], dict[str, int], dict[str, int]]:
    """Every face of ``pairs`` aligned once: the crops (None where none was found), how each was
    found, the count of each way, and how many came from the cache (``reused``) and were aligned
    (``aligned``).  ``workers`` processes align what the cache (``cache_dir``; None: none) does not
    hold; ``progress`` is planned in photos."""
    unique = list({f.key: f for p in pairs for f in (p.first, p.second)}.values())
    cache = FaceCache(cache_dir)
    faces: dict[str, np.ndarray | None] = {}
    how_found: dict[str, str] = {}
    bar = plan(progress, len(unique), "photo", "align")
    todo = []
    for face in unique:
        data = read_photo(face) if cache.folder is not None else None
        key = fingerprint(data, centre_fallback) if data is not None else None
        kept = cache.get(key) if key is not None else None
        if kept is not None:
            faces[face.key], how_found[face.key] = kept
            bar.advance(1)
        else:
            todo.append((face, key, data))
    task = AlignTask(tuple(todo), centre_fallback, None if cache_dir is None else str(cache_dir))
    chunks = (len(todo) + CHUNK - 1) // CHUNK
    for _, done in engine.run_local(task, range(chunks), workers=min(workers, max(chunks, 1))):
        for key, crop, how in done:
            faces[key], how_found[key] = crop, how
        bar.advance(len(done))
    bar.close()
    alignment: dict[str, int] = {}
    for face in unique:  # counted in the pairs' order, whatever order the workers finished in
        alignment[how_found[face.key]] = alignment.get(how_found[face.key], 0) + 1
    return faces, how_found, alignment, {"reused": len(unique) - len(todo), "aligned": len(todo)}
