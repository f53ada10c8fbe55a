"""The array cache: arrays a training builds once (feature maps, decoded views), kept as ``.npy``
files and read back memory-mapped by this run and later ones.

A cache is documented as reusable and shareable, so it is an input like the object pack: its maker
writes the sha256 of each of its files into ``digest.json``, and a reader checks them all before it
trusts a byte.  A cache that is damaged, truncated or changed is made again, with a warning; the
values a model learns from are checked again after any read by the training itself.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from pathlib import Path
from typing import Callable

import numpy as np

from ..core.errors import OccgenWarning, WriteFailed
from .loop import TrainError

#: the file of a cache folder that holds the sha256 of each of the others
DIGEST = "digest.json"


def _is_ours(name: str) -> bool:
    return name.endswith(".npy") or name in ("meta.npz", DIGEST)


def _digests(folder: Path) -> dict:
    """The sha256 of each array file of ``folder``, by name."""
    out = {}
    for path in sorted(folder.iterdir()):
        if path.name != DIGEST and _is_ours(path.name):
            h = hashlib.sha256()
            with open(path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
            out[path.name] = h.hexdigest()
    return out


def _read(folder: Path) -> dict:
    """The arrays of cache ``folder`` once its files are the ones its maker recorded; ValueError why not."""
    try:
        recorded = json.loads((folder / DIGEST).read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"no readable {DIGEST} ({type(e).__name__})") from None
    if recorded != _digests(folder):
        raise ValueError("its files differ from those its maker recorded")
    with np.load(folder / "meta.npz", allow_pickle=False) as meta:
        out = {k: meta[k] for k in meta.files}
    for path in sorted(folder.glob("*.npy")):
        out[path.stem] = np.load(path, mmap_mode="r", allow_pickle=False)
    return out


def remove_arrays(folder: Path, quiet: bool = False) -> None:
    """Remove a cache folder of arrays that :func:`arrays_once` made: its ``.npy`` files and
    ``meta.npz``, regular files only, then the folder.  Never recursively: a folder that holds
    anything else, or that is a symlink, is left as it is (:class:`TrainError`, unless ``quiet``)."""
    if not folder.exists() and not folder.is_symlink():
        return
    foreign = []
    if folder.is_symlink() or not folder.is_dir():
        foreign = [folder.name]
    else:
        for entry in os.scandir(folder):
            if entry.is_file(follow_symlinks=False) and _is_ours(entry.name):
                os.unlink(entry.path)
            else:
                foreign.append(entry.name)
    if foreign:
        if quiet:
            return
        raise TrainError(f"the cache folder {folder} holds what occgen did not make ({', '.join(foreign[:5])}); "
                         "it removes nothing else: move it, or pass another --cache")
    folder.rmdir()


def arrays_once(folder: Path | None, build: Callable) -> dict:
    """The arrays ``build(new)`` makes: ``new(name, shape, dtype)`` gives it a writable array to
    fill, and it returns smaller arrays to keep beside them.  With ``folder`` they are made once,
    as ``.npy`` files (under a temporary name, renamed when whole), and read back memory-mapped by
    this run and later ones; without, they are made in memory."""
    made: dict = {}
    if folder is None:
        def in_memory(name, shape, dtype):
            made[name] = np.zeros(shape, dtype)
            return made[name]
        kept = build(in_memory)
        return {**made, **kept}
    if (folder / "meta.npz").is_file():
        try:
            return _read(folder)
        except (OSError, ValueError, EOFError) as e:  # a damaged .npy or .npz raises any of these
            warnings.warn(f"the training cache {folder} is damaged or changed ({e}); making it again",
                          OccgenWarning, stacklevel=3)
    tmp = Path(f"{folder}.tmp-{os.getpid()}")
    remove_arrays(tmp)
    tmp.mkdir(parents=True)

    def on_disk(name, shape, dtype):
        made[name] = np.lib.format.open_memmap(tmp / f"{name}.npy", mode="w+", dtype=dtype, shape=shape)
        return made[name]

    try:
        kept = build(on_disk)
        for a in made.values():
            a.flush()
        made.clear()  # the maps written are closed before they are hashed and renamed
        np.savez(tmp / "meta.npz", **kept)
        (tmp / DIGEST).write_text(json.dumps(_digests(tmp), indent=1))
        remove_arrays(folder)  # an incomplete or damaged cache of an earlier run
        os.replace(tmp, folder)
    except OSError as e:  # the inputs are read through storage, whose errors are its own: this is a write
        remove_arrays(tmp, quiet=True)
        raise WriteFailed(folder, e) from None
    except BaseException:
        remove_arrays(tmp, quiet=True)
        raise
    return _read(folder)


def cache_dir(cache: str | None, out_path: str) -> str:
    """Where a training keeps its arrays: ``cache``, by default ``.cache`` beside the checkpoint."""
    return cache or str(Path(out_path).parent / ".cache")
