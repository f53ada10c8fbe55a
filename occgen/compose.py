"""``compose``: the 2D occlusion generator.  Paste objects on aligned faces, labelled by the move
that clears them.

Sample, then apply: every random choice of sample ``i`` is drawn first, from a generator seeded by
``(seed, COMPOSE_STAGE, i)``, into a plain record; rendering is then a pure function of that record
and the pixels (:func:`occgen.camera.view`).  Output therefore never depends on worker count.

Placement.  An occluder comes from one side of the image (the label is the move that clears it:
from the left -> move right, and so on).  Its extent across the direction of approach is drawn
relative to the face region's extent on that axis, and its offset across that axis is drawn too.
Then it slides in from its side: the overlap with the face region at every whole-pixel position is
computed at once (one matrix product of the binary alpha with the region), and the position whose
occlusion is nearest the target is taken, before the peak and while the occluder's centre is still
on its own side of the face region's centre.  When the object cannot reach the
target within ``tolerance`` it is enlarged (``rescales``), then replaced (``redraws``).
"""

from __future__ import annotations

import hashlib
import math
import os
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from . import camera, faults, imageio, store, template
from .camera import SIDE_OF_LABEL, Scene
from .faces import BadFace, FaceSource, open_faces
from .objectpack import ObjectPack, PackError, write_pack

TABLE = "scenes"
#: image columns written as uncompressed PNG and compressed by the shard's zstd instead: PNG's
#: own deflate is several times slower to encode and to decode
RAW_IMAGES = ("mask", "occluder")
COMPOSE_STAGE = 1
SIDES = ("left", "right", "top", "bottom")


class ComposeError(ValueError):
    """Input that makes a compose run meaningless (no objects, no faces)."""


@dataclass(frozen=True)
class ComposeConfig:
    faces: str
    objects: str
    num: int
    seed: int = 0
    faces_format: str | None = None
    occlusion: tuple[float, float] = (0.2, 0.6)
    none_fraction: float = 0.2
    none_beside: float = 0.5
    object_split: str = "train"
    gain: tuple[float, float] = (1.5, 4.0)
    scale: tuple[float, float] = (0.9, 1.5)
    across: float = 0.25
    soften: float = 0.8
    tolerance: float = 0.02
    max_rescales: int = 3
    max_redraws: int = 10
    jpeg_quality: int = 95
    samples_per_shard: int = 1000
    identities: tuple[str, ...] | None = None
    exclude_identities: tuple[str, ...] = ()
    inputs: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------------------------------------
# inputs

@dataclass
class ObjectBank:
    """The objects of one split of an extract output, drawn by index.

    The bank itself holds ids and categories only.  The objects' PNG bytes come from an object
    pack (:mod:`occgen.objectpack`), written once per run by :meth:`open_pack`, from which every
    worker reads the objects it draws: memory does not grow with the number of objects.
    """

    ids: list[str]
    categories: list[str]
    folder: str
    split: str
    fingerprint: bytes
    pack: ObjectPack | None = None

    def __len__(self) -> int:
        return len(self.ids)

    def png(self, j: int) -> bytes:
        if self.pack is None:
            raise RuntimeError("the object bank has no pack yet: call open_pack(folder) first")
        return self.pack[j]

    def pack_path(self, directory: str | os.PathLike) -> Path:
        return Path(directory) / f"objects-{self.split}.pack"

    def open_pack(self, directory: str | os.PathLike) -> Path:
        """Open this bank's pack in ``directory``, writing it first unless a whole one for the
        same objects is there already (a resumed run)."""
        path = self.pack_path(directory)
        try:
            pack = ObjectPack(path)
            if pack.fingerprint == self.fingerprint and len(pack) == len(self.ids):
                self.pack = pack
                return path
        except PackError:
            pass
        write_pack(path, self.fingerprint, len(self.ids), self._stream_png())
        self.pack = ObjectPack(path)
        return path

    def _stream_png(self):
        for shard in store.shard_paths(self.folder):
            for batch in pq.ParquetFile(shard).iter_batches(batch_size=64, columns=["split", "image"]):
                for split, image in zip(batch.column("split").to_pylist(), batch.column("image").to_pylist()):
                    if split == self.split:
                        yield image["bytes"]


def load_objects(folder: str, split: str) -> ObjectBank:
    """The objects of ``split`` from an extract output folder, in shard order (without their
    pixels: see :meth:`ObjectBank.open_pack`)."""
    manifest = store.read_manifest(folder)
    if manifest.get("table") != "objects":
        raise ComposeError(f"{folder} holds table {manifest.get('table')!r}, not objects")
    table = store.read_table(folder, columns=["object_id", "split", "category"])
    ids, cats = [], []
    for oid, sp, cat in zip(*(table.column(c).to_pylist() for c in ["object_id", "split", "category"])):
        if sp == split:
            ids.append(oid)
            cats.append(cat)
    if not ids:
        raise ComposeError(f"{folder} holds no objects of split {split!r}")
    shards = "".join(e["sha256"] for e in sorted(manifest["shards"], key=lambda e: e["index"]))
    digest = hashlib.sha256(f"{shards}/{split}".encode()).digest()
    return ObjectBank(ids, cats, str(folder), split, digest)


def fingerprint(cfg: ComposeConfig, faces: FaceSource) -> dict:
    """What identifies the inputs, so a resumed run can tell they did not change."""
    manifest = store.read_manifest(cfg.objects)
    objects_hash = hashlib.sha256("".join(e["sha256"] for e in manifest["shards"]).encode()).hexdigest()
    return {"objects_sha256": objects_hash, "faces_format": faces.format, "faces_count": len(faces)}


# ---------------------------------------------------------------------------------------------
# placement

def _across_position(side: str, h: int, w: int, across_offset: float) -> int:
    """The occluder's fixed coordinate across its approach: centred on the face region, then offset."""
    rx0, ry0, rx1, ry1 = template.face_region_box()
    if side in ("left", "right"):
        return int(round((ry0 + ry1) / 2 + across_offset - h / 2))
    return int(round((rx0 + rx1) / 2 + across_offset - w / 2))


def across_extent(side: str) -> int:
    """The face region's extent across the approach from ``side``."""
    rx0, ry0, rx1, ry1 = template.face_region_box()
    return ry1 - ry0 if side in ("left", "right") else rx1 - rx0


def slide_positions(binary: np.ndarray, side: str, fixed: int) -> tuple[np.ndarray, np.ndarray]:
    """Whole-pixel positions along the approach axis, in approach order, and the overlap at each."""
    region = template.face_region()
    H, W = region.shape
    h, w = binary.shape
    if side == "left":
        pos = np.arange(-w, W + 1)
    elif side == "right":
        pos = np.arange(W, -w - 1, -1)
    elif side == "top":
        pos = np.arange(-h, H + 1)
    else:
        pos = np.arange(H, -h - 1, -1)
    axis = "x" if side in ("left", "right") else "y"
    return pos, camera.overlaps_along(binary, region, fixed, pos, axis)


def place(occluder: np.ndarray, side: str, across_offset: float, target: float, tolerance: float
          ) -> tuple[int, int, float] | None:
    """Slide ``occluder`` in from ``side`` to the position whose occlusion is nearest ``target``.

    Returns ``(x, y, occlusion)`` or None when no position comes within ``tolerance``.
    """
    binary = (occluder[..., 3] >= 128).astype(np.uint8)
    h, w = binary.shape
    rx0, ry0, rx1, ry1 = template.face_region_box()
    fixed = _across_position(side, h, w, across_offset)
    pos, counts = slide_positions(binary, side, fixed)
    occ = counts / template.face_region_area()
    # the occluder's centre stays on its own side of the face region's centre, so the label is
    # the unambiguous, shorter way out
    centre = {"left": pos + w / 2 <= (rx0 + rx1) / 2, "right": pos + w / 2 >= (rx0 + rx1) / 2,
              "top": pos + h / 2 <= (ry0 + ry1) / 2, "bottom": pos + h / 2 >= (ry0 + ry1) / 2}[side]
    allowed = np.flatnonzero(centre)
    if not len(allowed):
        return None
    last = min(int(np.argmax(occ)), int(allowed[-1]))
    best = int(np.argmin(np.abs(occ[:last + 1] - target)))
    if abs(occ[best] - target) > tolerance:
        return None
    p = int(pos[best])
    x, y = (p, fixed) if side in ("left", "right") else (fixed, p)
    return x, y, float(occ[best])


def place_beside(occluder: np.ndarray, side: str, across_offset: float, margin: int) -> tuple[int, int] | None:
    """A position ``margin`` pixels short of touching the face region, coming from ``side``."""
    binary = (occluder[..., 3] >= 128).astype(np.uint8)
    fixed = _across_position(side, *binary.shape, across_offset)
    pos, counts = slide_positions(binary, side, fixed)
    touching = np.flatnonzero(counts)
    if not len(touching):
        return None
    i = max(0, int(touching[0]) - margin)
    if counts[: i + 1].any():
        return None
    p = int(pos[i])
    return (p, fixed) if side in ("left", "right") else (fixed, p)


# ---------------------------------------------------------------------------------------------
# the shard function

def sized_occluder(obj: np.ndarray, side: str, factor: float, soften: float) -> np.ndarray:
    """The occluder, ``factor`` times the face region's extent across its approach."""
    h, w = obj.shape[:2]
    s = factor * across_extent(side) / (h if side in ("left", "right") else w)
    nw, nh = max(2, int(round(w * s))), max(2, int(round(h * s)))
    return camera.make_occluder(obj, nw, nh, soften)


@dataclass
class Occlusion:
    """An object placed to reach a target occlusion (``occluder`` None when none could)."""

    object_index: int
    occluder: np.ndarray | None
    x: int
    y: int
    scale: float
    rescales: int
    redraws: int


def occlude(rng: np.random.Generator, cfg: ComposeConfig, side: str, target: float, n_objects: int,
            get_object) -> Occlusion:
    """Draw an object (``get_object(j)`` gives object j's RGBA), its scale and its offset across the
    approach, and slide it in from ``side`` until the face region is ``target`` occluded.

    An object that cannot reach the target is enlarged (up to ``cfg.max_rescales`` times by 1.25),
    then another is drawn (up to ``cfg.max_redraws`` times).
    """
    rescales = redraws = 0
    for _ in range(cfg.max_redraws + 1):
        j = int(rng.integers(n_objects))
        obj = get_object(j)
        factor = float(rng.uniform(*cfg.scale))
        offset = float(rng.uniform(-cfg.across, cfg.across)) * across_extent(side)
        for _ in range(cfg.max_rescales + 1):
            occluder = sized_occluder(obj, side, factor, cfg.soften)
            placed = place(occluder, side, offset, target, cfg.tolerance)
            if placed is not None:
                return Occlusion(j, occluder, placed[0], placed[1], factor, rescales, redraws)
            factor *= 1.25
            rescales += 1
        redraws += 1
    return Occlusion(-1, None, 0, 0, 0.0, rescales, redraws)


class _LRU(OrderedDict):
    def __init__(self, size: int):
        super().__init__()
        self.size = size

    def __reduce__(self):  # a pickled task (Ray) carries an empty cache, not its contents
        return (type(self), (self.size,))

    def get_or(self, key, make):
        if key in self:
            self.move_to_end(key)
            return self[key]
        value = make()
        self[key] = value
        if len(self) > self.size:
            self.popitem(last=False)
        return value


def _counters() -> dict:
    return {"samples": 0, "labels": {n: 0 for n in camera.LABELS}, "occlusion_histogram": {},
            "face_rejections": 0, "face_rejection_reasons": {}, "rescales": 0, "redraws": 0,
            "none_with_object": 0, "unplaceable": 0}


@dataclass
class ComposeTask:
    cfg: ComposeConfig
    objects: ObjectBank
    faces: object
    face_indices: np.ndarray
    out_dir: str
    #: decoded faces and objects kept for reuse within a worker (0: decode every draw)
    face_cache: int = 4096
    object_cache: int = 2048

    def __post_init__(self):
        self._faces = _LRU(self.face_cache)
        self._objects = _LRU(self.object_cache)

    @property
    def num_shards(self) -> int:
        return max(1, math.ceil(self.cfg.num / self.cfg.samples_per_shard))

    def samples_in(self, index: int) -> int:
        n = self.cfg.samples_per_shard
        return max(0, min(self.cfg.num, (index + 1) * n) - index * n)

    def _face(self, i: int):
        """(record, JPEG, decoded JPEG) of face ``i``; raises BadFace.  Failures are cached too, so
        an unusable face is decoded (and aligned) once, however often it is drawn."""
        def load():
            try:
                rec = self.faces.get(i)
            except BadFace as e:
                return e
            if rec.jpeg is not None:  # already the aligned crop as a JPEG: stored as it came
                return rec, rec.jpeg, rec.image
            jpeg = imageio.encode_jpeg(rec.image, self.cfg.jpeg_quality)
            return rec, jpeg, imageio.decode_rgb(jpeg)  # the face's pixels as render will decode them
        result = self._faces.get_or(i, load)
        if isinstance(result, BadFace):
            raise result
        return result

    def _object(self, j: int) -> np.ndarray:
        return self._objects.get_or(j, lambda: imageio.decode_any(self.objects.png(j)))

    def draw(self, sample_id: int, counters: dict) -> dict:
        """Draw and render sample ``sample_id``; return its row."""
        cfg = self.cfg
        rng = np.random.default_rng([cfg.seed, COMPOSE_STAGE, sample_id])
        label = 0 if rng.random() < cfg.none_fraction else int(rng.integers(1, 5))
        gain = float(rng.uniform(*cfg.gain))
        for _ in range(64):
            fi = int(self.face_indices[rng.integers(len(self.face_indices))])
            try:
                rec, face_jpeg, face = self._face(fi)
                break
            except BadFace as e:
                counters["face_rejections"] += 1
                reason = e.reason
                counters["face_rejection_reasons"][reason] = counters["face_rejection_reasons"].get(reason, 0) + 1
        else:
            raise ComposeError("64 face draws in a row were unusable; check the face source")
        row = {"sample_id": sample_id, "face_id": rec.face_id, "identity": rec.identity, "face_index": fi,
               "object_id": "", "category": "", "label": label, "side": "", "occlusion_target": 0.0,
               "parallax_gain": gain, "object_x": 0.0, "object_y": 0.0, "object_width": 0,
               "object_height": 0, "object_scale": 0.0, "soften": cfg.soften, "rescales": 0, "redraws": 0}
        occluder = None
        if label:
            side = SIDE_OF_LABEL[label]
            target = float(rng.uniform(*cfg.occlusion))
            row["occlusion_target"] = target
            row["side"] = side
            placed = occlude(rng, cfg, side, target, len(self.objects), self._object)
            row["rescales"], row["redraws"] = placed.rescales, placed.redraws
            if placed.occluder is None:
                counters["unplaceable"] += 1
                raise ComposeError(f"sample {sample_id}: no object reached occlusion {target:.2f} "
                                   f"after {cfg.max_redraws} redraws")
            j, occluder, x, y, factor = placed.object_index, placed.occluder, placed.x, placed.y, placed.scale
        elif rng.random() < cfg.none_beside:
            side = SIDES[int(rng.integers(4))]
            j = int(rng.integers(len(self.objects)))
            factor = float(rng.uniform(*cfg.scale))
            offset = float(rng.uniform(-cfg.across, cfg.across)) * across_extent(side)
            margin = int(rng.integers(1, 12))
            occluder = sized_occluder(self._object(j), side, factor, cfg.soften)
            spot = place_beside(occluder, side, offset, margin)
            if spot is None:
                occluder = None
            else:
                x, y = spot
                row["side"] = side
                counters["none_with_object"] += 1
        if occluder is not None:
            row.update(object_id=self.objects.ids[j], category=self.objects.categories[j], object_x=float(x),
                       object_y=float(y), object_width=int(occluder.shape[1]), object_height=int(occluder.shape[0]),
                       object_scale=factor)
            scene = Scene(face=face, occluder=occluder, x=float(x), y=float(y), gain=gain)
        else:
            scene = Scene(face=face, occluder=None, x=0.0, y=0.0, gain=gain)
        image, mask = camera.view(scene)
        occlusion = template.occlusion(mask)
        row.update(
            face=imageio.image_cell(face_jpeg, f"{sample_id}_face.jpg"),
            image=imageio.image_cell(imageio.encode_jpeg(image, cfg.jpeg_quality), f"{sample_id}.jpg"),
            mask=imageio.image_cell(imageio.encode_png(mask, level=0), f"{sample_id}_mask.png"),
            occluder=imageio.image_cell(imageio.encode_png(occluder, level=0), f"{sample_id}_occluder.png")
            if occluder is not None else None,
            occlusion=occlusion,
        )
        counters["samples"] += 1
        counters["labels"][camera.LABELS[label]] += 1
        counters["rescales"] += row["rescales"]
        counters["redraws"] += row["redraws"]
        bucket = f"{math.floor(occlusion * 10) / 10:.1f}"
        counters["occlusion_histogram"][bucket] = counters["occlusion_histogram"].get(bucket, 0) + 1
        faults.reached("compose_sample")
        return row

    def __call__(self, index: int) -> tuple[dict, dict]:
        n = self.cfg.samples_per_shard
        counters = _counters()
        first, end = index * n, min(self.cfg.num, (index + 1) * n)
        with store.ShardWriter(self.out_dir, index, TABLE, RAW_IMAGES) as writer:
            for start in range(first, end, store.PART_ROWS):
                writer.write([self.draw(i, counters) for i in range(start, min(end, start + store.PART_ROWS))])
        return writer.entry, counters


def prepare(cfg: ComposeConfig, out_dir: str, faces: FaceSource | None = None) -> ComposeTask:
    if cfg.num < 1:
        raise ComposeError("--num must be at least 1")
    a, b = cfg.occlusion
    if not 0 < a <= b < 1:
        raise ComposeError(f"--occlusion {a}:{b} must satisfy 0 < a <= b < 1")
    objects = load_objects(cfg.objects, cfg.object_split)
    faces = faces if faces is not None else open_faces(cfg.faces, cfg.faces_format)
    indices = np.arange(len(faces))
    if cfg.identities is not None or cfg.exclude_identities:
        keep = set(cfg.identities) if cfg.identities is not None else None
        drop = set(cfg.exclude_identities)
        chosen = []
        for i in range(len(faces)):
            try:
                ident = faces.identity(i)
            except BadFace:
                continue
            if (keep is None or ident in keep) and ident not in drop:
                chosen.append(i)
        indices = np.asarray(chosen, dtype=np.int64)
    if not len(indices):
        raise ComposeError(f"{cfg.faces} holds no faces to use")
    return ComposeTask(cfg=cfg, objects=objects, faces=faces, face_indices=indices, out_dir=out_dir)


def compose(cfg: ComposeConfig, out_dir: str, *, workers: int = 1, engine: str = "local",
            overwrite: bool = False, command: str | None = None, progress=None, on_plan=None) -> dict:
    """Run (or resume) ``compose`` into ``out_dir``; return the final manifest."""
    from .runner import run_stage

    faces = open_faces(cfg.faces, cfg.faces_format)  # once: opening a TSV reads the whole file
    if not cfg.inputs:
        cfg = ComposeConfig(**{**cfg.to_dict(), "inputs": fingerprint(cfg, faces)})
    task = prepare(cfg, out_dir, faces)
    if on_plan is not None:
        on_plan(cfg.num)
    manifest = run_stage(task, TABLE, cfg.to_dict(), out_dir, task.num_shards, units=task.samples_in,
                         workers=workers, engine=engine, overwrite=overwrite, command=command, seed=cfg.seed,
                         progress=progress, before=lambda: task.objects.open_pack(out_dir))
    # the pack is kept while shards remain to be done (a resumed run reuses it), then removed
    task.objects.pack_path(out_dir).unlink(missing_ok=True)
    return manifest
