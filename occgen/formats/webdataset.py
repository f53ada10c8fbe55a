"""WebDataset tar shards, for training that streams its data (``occgen export --format webdataset``).

Each row becomes one sample of a tar shard, written with the ``webdataset`` library's own tar
writer: its key is the row's ``sample_id`` (ten digits; a pairs row adds its trial, ``_t0`` ...
or ``_n`` for a none scene's row; an objects row uses its ``object_id``), each image column is a
member ``KEY.COLUMN.jpg`` or ``.png`` holding the stored bytes as they are (never decoded or
encoded again), and the other columns go in ``KEY.json``.  The shards are ``shard-NNNNNN.tar``
with ``samples_per_shard`` samples each.  The members carry no time stamps (mtime 0), so an
export of the same folder gives the same bytes.  Each shard is written as a staged file (beside
it, or locally for a bucket) and renamed or uploaded whole once closed, so a failed or killed
export never leaves a truncated ``shard-*.tar``.
"""

from __future__ import annotations

import json
import math
import re

import numpy as np

from ..core import imageio
from ..core.errors import InputError

SUMMARY = "tar shards for streaming training (the webdataset extra)"
SHARD_PATTERN = "shard-%06d.tar"


def owns(name: str) -> bool:
    return bool(re.fullmatch(r"shard-\d{6,}\.tar", name))


def _library():
    try:
        import webdataset
    except ImportError:
        raise ImportError("export --format webdataset needs the webdataset library: "
                          "pip install 'occgen[webdataset]'") from None
    return webdataset


def _extension(cell: dict, column: str) -> str:
    data = cell["bytes"]
    if data[:3] == b"\xff\xd8\xff":
        return "jpg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    raise InputError(f"column {column!r} holds an image that is neither JPEG nor PNG")


def _plain(value):
    """A column value as JSON: floats stay floats (NaN as null), lists as lists."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in value]
    return value


def sample_key(table: str, row: dict) -> str:
    """The sample's key in the tar: its ``sample_id`` (a pairs row adds its trial), or an object's id."""
    if table == "objects":
        return str(row["object_id"]).replace(".", "_").replace("/", "_")
    key = f"{int(row['sample_id']):010d}"
    if table == "pairs":
        key += "_n" if row.get("trial_index") is None else f"_t{int(row['trial_index'])}"
    return key


def sample(table: str, images, row: dict) -> dict:
    """The WebDataset sample of one row: its key, its images as members, the rest as JSON."""
    out = {"__key__": sample_key(table, row)}
    meta = {}
    for name, value in row.items():
        if name in images:
            if value is not None and value.get("bytes"):
                out[f"{name}.{_extension(value, name)}"] = value["bytes"]
        else:
            meta[name] = _plain(value)
    out["json"] = json.dumps(meta, sort_keys=True).encode()
    return out


def decode_image(key: str, data: bytes):
    """A ``webdataset`` decoder handler for occgen's image members: ``.decode(decode_image)``.

    A ``.jpg`` or ``.png`` member becomes a ``torch.uint8`` tensor in (C, H, W) order with every
    channel the file holds: a face or a view 3, a mask 1, an RGBA occluder or object 4.  (The
    generic ``.decode("torchrgb8")`` makes every image RGB, so it drops the occluder's alpha and
    triples the mask.)  Other members are left to the next handler (``json`` to webdataset's own)."""
    if key.rsplit(".", 1)[-1].lower() not in ("jpg", "jpeg", "png"):
        return None
    import torch

    pixels = imageio.decode_any(data)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    return torch.from_numpy(np.ascontiguousarray(pixels.transpose(2, 0, 1)))


class _Shard:
    """One tar shard being written: a staged file, committed under its name when whole."""

    def __init__(self, wds, target, name: str):
        self.target, self.name, self.samples = target, name, 0
        self.staged = target.staging(name)
        self.stream = open(self.staged, "wb")
        self.tar = wds.TarWriter(self.stream, encoder=False, mtime=0)  # an int: a float mtime costs each member a PAX header

    def write(self, sample: dict) -> None:
        self.tar.write(sample)
        self.samples += 1

    def commit(self) -> int:
        """Close it and give it its name; its size."""
        self.tar.close()
        self.stream.close()
        size = self.staged.stat().st_size
        self.target.commit(self.staged, self.name)
        return size

    def discard(self) -> None:
        """Cut short: it is not whole, and never gets its name."""
        try:
            self.tar.close()
        except Exception:  # noqa: BLE001 - a hook that fails must not keep the others from running
            pass
        self.stream.close()
        self.staged.unlink(missing_ok=True)


def write(parts, target, options) -> dict:
    """Write the rows of ``parts`` as tar shards into ``target``; each is staged and committed whole."""
    wds = _library()
    written, size, count = [], 0, 0
    shard = _Shard(wds, target, SHARD_PATTERN % 0)  # an empty folder still gives one (empty) shard
    try:
        for part in parts:
            for row in part.to_pylist():
                if shard.samples >= options.samples_per_shard:
                    size += shard.commit()
                    written.append(shard.name)
                    shard = _Shard(wds, target, SHARD_PATTERN % len(written))
                shard.write(sample(options.table, options.images, row))
                count += 1
        size += shard.commit()
        written.append(shard.name)
    except BaseException:
        shard.discard()
        raise
    return {"samples": count, "samples_per_shard": options.samples_per_shard, "shards": written, "bytes": size}
