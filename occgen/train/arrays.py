"""The array cache: arrays a training builds once (feature maps, decoded views), kept as ``.npy``
files and read back memory-mapped by this run and later ones."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import numpy as np

from .loop import TrainError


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
            if entry.is_file(follow_symlinks=False) and (entry.name.endswith(".npy") or entry.name == "meta.npz"):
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
    if not (folder / "meta.npz").is_file():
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
            np.savez(tmp / "meta.npz", **kept)
            remove_arrays(folder)  # an incomplete cache of an earlier run
            os.replace(tmp, folder)
        except BaseException:
            remove_arrays(tmp, quiet=True)
            raise
    with np.load(folder / "meta.npz") as meta:
        out = {k: meta[k] for k in meta.files}
    for path in sorted(folder.glob("*.npy")):
        out[path.stem] = np.load(path, mmap_mode="r")
    return out


def cache_dir(cache: str | None, out_path: str) -> str:
    """Where a training keeps its arrays: ``cache``, by default ``.cache`` beside the checkpoint."""
    return cache or str(Path(out_path).parent / ".cache")
