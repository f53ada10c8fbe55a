"""``extract``: COCO instances cut out as RGBA occluders, filtered as the paper does.

Before anything else, an annotation record that cannot be used is counted and skipped:
``malformed_record`` (a missing or mistyped field), ``unknown_image`` (its image id is not among
the file's images), ``unknown_category``, ``bad_box`` (a non-finite or negative box).  Problems
that make the whole file doubtful stop the run instead (see :func:`occgen.inputs.coco.load_coco`).

Then, for every instance, in this order (each instance is counted under the first rule that drops it):

1. ``crowd``: ``iscrowd = 1`` annotations are skipped.
2. ``too_small``: the annotation box is narrower or shorter than ``min_size`` pixels.
3. ``bad_mask``: the segmentation cannot be decoded (malformed polygon, RLE of the wrong size,
   empty mask).
4. ``multi_blob``: the mask has more than one external contour (OpenCV ``findContours``).
5. ``coverage_not_reached``: trimming (below) cannot bring the object's coverage of its crop to
   ``min_coverage`` while keeping at least ``min_kept`` of the object, or trimming splits it.
6. ``bad_image``: the photo is missing, unreadable, escapes the images folder, or its size differs
   from the annotation's.

The rest are ``kept``.  See ``docs/extract.md`` for the trimming rule.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass, field

import numpy as np

from .. import storage
from ..core import faults, imageio, userfiles
from ..core.config import Config, setting
from ..core.errors import InputError, NotReadable
from ..formats import add_counters, write_shard
from ..inputs.coco import (
    RECORD_REASONS,
    BadMask,
    CocoFormatError,
    count_blobs,
    decode_mask,
    load_coco,
    plan_photos,
    trim_to_coverage,
)
from ..runtime.stage import ShardWork, Stage, run_stage
from ..storage import WriteFailed

TABLE = "objects"
#: the shards' photos and annotations, one JSON line a shard, while a run with worker processes
#: is under way: data only (the workers never load code from where the output's writer can write),
#: and each shard's line checked by a worker against the sha256 the planner sent it
EXTRACT_PLAN = "_extract-plan.jsonl"
#: the plan's name before it was JSON: a folder a run of then left one in still owns it
OLD_EXTRACT_PLAN = "_extract-plan.pickles"
DROP_REASONS = ("crowd", "too_small", "bad_mask", "multi_blob", "coverage_not_reached", "bad_image") + RECORD_REASONS



@dataclass(frozen=True)
class ExtractConfig(Config):
    takes_urls = frozenset({"annotations", "images"})
    annotations: str = setting(help="COCO instances JSON, e.g. instances_train2017.json.", kind="path", metavar="FILE")
    images: str = setting(help="Folder of the photos the file_name fields refer to, e.g. train2017/.", kind="path",
                          metavar="DIR")
    split: str = setting("train", "Split recorded for every object: train (COCO train2017) or val (val2017).",
                         kind="str", choices=("train", "val"))
    min_size: int = setting(50, "Drop instances whose annotation box is narrower or shorter than this (pixels).",
                            kind="int", min=1, max=100_000)
    min_coverage: float = setting(0.7, "Trim each crop until the object covers at least this fraction of it.",
                                  kind="float", min=0, max=1)
    min_kept: float = setting(0.5, "Drop an object when trimming would keep less than this fraction of its pixels.",
                              kind="float", min=0, max=1)
    exclude_categories: tuple[str, ...] = setting(
        (), "Skip instances of this COCO category (repeatable), e.g. --exclude-category person.", kind="names",
        option="--exclude-category", metavar="NAME")
    photos_per_shard: int = setting(256, "Photos per output shard (the unit of parallel work and of resume).",
                                    kind="int", min=1, max=100_000)
    png_level: int = setting(0, "PNG compression of the objects: 0 stores the pixels without deflate and lets the "
                                "shard's zstd compress them (fastest to write and to read, about 18% larger); 1 is "
                                "zlib's fast run-length mode, up to 9 smallest.", kind="int", min=0, max=9)
    annotations_sha256: str = setting("", "The annotation file's sha256 (filled in by the run).", kind="str",
                                      cli=False)
    images_files: str = setting("", "The photos' names, sizes and modification times, hashed (filled in by the "
                                    "run).", kind="str", cli=False)


# ---------------------------------------------------------------------------------------------
# one photo, one shard

def _empty_counters(categories: dict[int, str] | None = None) -> dict:
    c = {"instances": 0, "kept": 0, "excluded_category": 0, "photos_read": 0, "photos_decoded": 0}
    for r in DROP_REASONS:
        c[r] = 0
    c["kept_per_category"] = {}
    c["reasons"] = {}
    c["converted"] = {}  # photos decoded from grayscale, CMYK or 16-bit to 8-bit RGB, by kind
    return c


def _drop(counters: dict, reason: str, detail: str) -> None:
    counters[reason] += 1
    key = f"{reason}: {detail}"
    counters["reasons"][key] = counters["reasons"].get(key, 0) + 1


def extract_photo(photo: dict, categories: dict[int, str], cfg: ExtractConfig,
                  fetched: bytes | BaseException | None = None) -> tuple[list[dict], dict]:
    """The kept objects of one photo, and its counters.  ``fetched``: the photo's bytes already
    read (or the error reading them raised); else the photo is read from the images folder when
    one of its instances needs it."""
    counters = _empty_counters()
    counters["photos_read"] = 1
    h, w = photo["height"], photo["width"]
    excluded = set(cfg.exclude_categories)
    candidates = []
    for ann in photo["anns"]:
        counters["instances"] += 1
        if ann.get("iscrowd", 0):
            _drop(counters, "crowd", "iscrowd annotation")
            continue
        if categories.get(int(ann["category_id"])) in excluded:
            counters["excluded_category"] += 1
            continue
        bbox = ann["bbox"]
        try:
            bw, bh = float(bbox[2]), float(bbox[3])
        except (TypeError, ValueError, IndexError):
            _drop(counters, "bad_mask", "malformed bbox")
            continue
        if bw < cfg.min_size or bh < cfg.min_size:
            _drop(counters, "too_small", f"box under {cfg.min_size}x{cfg.min_size}")
            continue
        try:
            mask, mx, my = decode_mask(ann.get("segmentation"), h, w)
        except BadMask as e:
            _drop(counters, "bad_mask", str(e))
            continue
        if count_blobs(mask) > 1:
            _drop(counters, "multi_blob", "more than one blob")
            continue
        crop = trim_to_coverage(mask, cfg.min_coverage, cfg.min_kept)
        if crop is None:
            _drop(counters, "coverage_not_reached", f"cannot reach {cfg.min_coverage:g} coverage")
            continue
        x0, y0, x1, y1 = crop
        trimmed = crop != (0, 0, mask.shape[1], mask.shape[0])  # the mask is the tight box
        if trimmed and count_blobs(mask[y0:y1, x0:x1]) > 1:
            _drop(counters, "coverage_not_reached", "trimming splits the object")
            continue
        candidates.append((ann, mask, crop, mx, my))
    if not candidates:
        return [], counters

    try:
        images = storage.folder(cfg.images)
        try:
            if isinstance(fetched, BaseException):
                raise fetched
            # the name is checked here only when read here: a shard's task read it by its checked name
            data = images.read(images.inside(photo["file_name"]), "photo") if fetched is None else fetched
        except storage.NotFound:  # any other failure of the store stops the run; resuming redoes the shard
            raise imageio.BadImage("photo file is missing") from None
        except userfiles.UnsafeFile as e:
            where = images.where(images.inside(photo["file_name"]))
            raise imageio.BadImage(str(e).replace(f"{where} is", "photo is", 1)) from None
        except FileNotFoundError:
            raise imageio.BadImage("photo file is missing") from None
        except OSError as e:
            raise imageio.BadImage(f"photo unreadable ({e.strerror})") from None
        imageio.check_name(photo["file_name"], data)
        kind = (imageio.probe(data) or (0, 0, ""))[2]
        rgb = imageio.decode_rgb(data)
        counters["photos_decoded"] = 1
        if kind:  # decoded, converted to 8-bit RGB, and counted
            counters["converted"][kind] = 1
        if rgb.shape[:2] != (h, w):
            raise imageio.BadImage(f"photo is {rgb.shape[1]}x{rgb.shape[0]}, annotation says {w}x{h}")
    except (ValueError, imageio.BadImage) as e:
        for _ in candidates:
            _drop(counters, "bad_image", str(e))
        return [], counters

    rows = []
    for ann, mask, (x0, y0, x1, y1), mx, my in candidates:
        sub = mask[y0:y1, x0:x1]
        png = imageio.encode_cutout_png(rgb[my + y0:my + y1, mx + x0:mx + x1], sub, cfg.png_level)
        object_pixels = int(np.count_nonzero(sub))
        whole = int(np.count_nonzero(mask))
        cat = categories.get(int(ann["category_id"]), str(ann["category_id"]))
        rows.append({
            "object_id": f"{cfg.split}-{int(ann['id'])}",
            "split": cfg.split,
            "image_id": int(photo["image_id"]),
            "ann_id": int(ann["id"]),
            "category_id": int(ann["category_id"]),
            "category": cat,
            "file_name": photo["file_name"],
            "bbox": [float(v) for v in ann["bbox"][:4]],
            "crop_box": [mx + x0, my + y0, x1 - x0, y1 - y0],
            "width": x1 - x0,
            "height": y1 - y0,
            "object_pixels": object_pixels,
            "kept_fraction": object_pixels / whole,
            "coverage": object_pixels / ((x1 - x0) * (y1 - y0)),
            "image": imageio.image_cell(png, f"{cfg.split}-{int(ann['id'])}.png"),
        })
        counters["kept"] += 1
        counters["kept_per_category"][cat] = counters["kept_per_category"].get(cat, 0) + 1
    return rows, counters


@dataclass
class ExtractTask:
    """The pure shard function of ``extract``: shard ``i`` holds photos ``[i*n, (i+1)*n)``.

    Before the workers start, :meth:`write_plan` writes each shard's photos (with their
    annotations) into a plan file in the output folder; a worker then receives the file's name and
    offsets, not the whole plan, and reads only the shards it computes, so its memory does not grow
    with the annotation file.
    """

    cfg: ExtractConfig
    photos: list[dict] | None
    categories: dict[int, str]
    out_dir: str
    skipped: list[tuple[str, str, int]] = field(default_factory=list)
    plan_offsets: list[int] | None = None
    plan_sha256: list[str] | None = None

    def __post_init__(self):  # the photos of each shard, counted while they are all here
        shards = max(1, math.ceil(len(self.photos) / self.cfg.photos_per_shard))
        self.shard_photos = [len(self._photos_of(i)) for i in range(shards)]

    @property
    def num_shards(self) -> int:
        return len(self.shard_photos)

    def photos_in(self, index: int) -> int:
        return self.shard_photos[index]

    def write_plan(self) -> None:
        """Write the plan file into the output folder and let the photos go from this process."""
        folder = storage.folder(self.out_dir)
        offsets, digests = [0], []
        tmp = folder.staging(EXTRACT_PLAN)
        try:
            with open(tmp, "wb") as f:
                for i in range(self.num_shards):
                    line = json.dumps(self._photos_of(i), separators=(",", ":")).encode() + b"\n"
                    f.write(line)
                    offsets.append(f.tell())
                    digests.append(hashlib.sha256(line).hexdigest())
            folder.commit(tmp, EXTRACT_PLAN)
        except OSError as e:
            tmp.unlink(missing_ok=True)
            raise WriteFailed(folder.where(EXTRACT_PLAN), e) from None
        self.plan_offsets, self.plan_sha256, self.photos = offsets, digests, None

    def remove_plan(self) -> None:
        storage.folder(self.out_dir).delete([EXTRACT_PLAN])

    def _photos_of(self, index: int) -> list[dict]:
        """Shard ``index``'s photos: from memory, or from the plan file once it is written (a
        byte range of it: a worker reads only its own shards)."""
        if self.photos is not None:
            n = self.cfg.photos_per_shard
            return self.photos[index * n:(index + 1) * n]
        start, end = self.plan_offsets[index], self.plan_offsets[index + 1]
        folder = storage.folder(self.out_dir)
        line = folder.read_range(EXTRACT_PLAN, start, end)
        if hashlib.sha256(line).hexdigest() != self.plan_sha256[index]:
            raise NotReadable(f"{folder.where(EXTRACT_PLAN)} changed while the run read it (shard {index}'s photos "
                              "differ from those planned): another writer has the output folder; run again")
        return json.loads(line)

    def __call__(self, index: int) -> tuple[dict, dict]:

        rows: list[dict] = []
        counters = _empty_counters()
        photos = self._photos_of(index)
        images = storage.folder(self.cfg.images)  # a bucket's read concurrently, a bounded window at a time
        fetched = (data for _, data in storage.fetch_many(images, (_member(images, p["file_name"]) for p in photos),
                                                           "photo"))
        for photo, data in zip(photos, fetched):
            photo_rows, c = extract_photo(photo, self.categories, self.cfg, data)
            faults.reached("extract_photo")
            rows.extend(photo_rows)
            add_counters(counters, c)
        if index == 0:  # records skipped when planning are counted once, with shard 0
            for reason, detail, _ in self.skipped:
                counters["instances"] += 1
                _drop(counters, reason, detail)
        entry = write_shard(self.out_dir, index, TABLE, rows,
                            raw_images=("image",) if self.cfg.png_level == 0 else ())
        return entry, counters


def _member(images: storage.Folder, file_name: str) -> str | None:
    """The member ``file_name`` names in the images folder; None (not read) when it names none, which
    :func:`extract_photo` then gives as the photo's reason."""
    try:
        return images.inside(file_name)
    except ValueError:
        return None


def photos_fingerprint(images: str, file_names: list[str]) -> str:
    """What identifies the photos without reading them (:meth:`occgen.storage.Folder.fingerprint`)."""
    return storage.folder(images).fingerprint(file_names)


def prepare(cfg: ExtractConfig, out_dir: str) -> ExtractTask:
    """Read the annotation file and plan the shards of an extract run."""
    coco = load_coco(cfg.annotations)
    categories = {int(c["id"]): str(c["name"]) for c in coco["categories"]}
    unknown = sorted(set(cfg.exclude_categories) - set(categories.values()))
    if unknown:
        raise CocoFormatError(f"--exclude-category names no category of this file: {', '.join(unknown)}")
    try:
        storage.folder(cfg.images).check_source("images folder")
    except InputError as e:
        raise CocoFormatError(str(e)) from None
    photos, skipped = plan_photos(coco)
    return ExtractTask(cfg=cfg, photos=photos, categories=categories, out_dir=out_dir, skipped=skipped)


def extract(cfg: ExtractConfig, out_dir: str, **run) -> dict:
    """Run (or resume) ``extract`` into ``out_dir``; return the final manifest.

    ``run`` takes the options of :func:`occgen.runtime.stage.run_stage` (``workers``, ``engine``,
    ``ray_address``, ``overwrite``, ``command``, ``progress``).  ``progress``
    (:mod:`occgen.core.progress`) is planned once the annotation file is read, with the number of
    photos that have instances, and advances by the photos of each shard as it finishes.
    """
    if not cfg.annotations_sha256:
        cfg = cfg.replace(annotations_sha256=storage.member_sha256(cfg.annotations, "annotations"))
    task = prepare(cfg, out_dir)
    if not cfg.images_files:  # a replaced or renamed photo changes the run: resume notices it
        cfg = cfg.replace(images_files=photos_fingerprint(cfg.images, [p["file_name"] for p in task.photos]))
        task.cfg = cfg
    # worker processes read their shards' photos from a plan file, written once the output is locked
    apart = run.get("workers", 1) > 1 or run.get("engine", "local") == "ray"
    work = ShardWork(task, task.num_shards, units=task.photos_in, total=len(task.photos),
                     before=task.write_plan if apart else None, after=task.remove_plan if apart else None)
    return run_stage(STAGE, work, cfg.to_dict(), out_dir, inputs=[cfg.annotations, cfg.images], **run)


STAGE = Stage("extract", ExtractConfig, extract, output="shards", table=TABLE, unit="photo",
              # the plan file, and the object packs that extract once kept in its folder
              sidecars=(re.escape(EXTRACT_PLAN), re.escape(OLD_EXTRACT_PLAN), r"[._]objects-[A-Za-z0-9_-]{1,64}\.pack"),
              inputs={"images_files": "the photos (added, removed or modified)",
                      "annotations_sha256": "the annotation file"})
