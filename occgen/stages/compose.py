"""``compose``: the 2D occlusion generator.  Paste objects on aligned faces, labelled by the move
that clears them.

Sample, then apply: every random choice of sample ``i`` is drawn first, from a generator seeded by
``(seed, COMPOSE_STAGE, i)``, into a plain record; rendering is then a pure function of that record
and the pixels (:func:`occgen.sim.camera.view`).  Output therefore never depends on worker count.

Drawing a scene's occluders, its needed moves and its label are :mod:`occgen.sim.scene`'s; placing
one object is :mod:`occgen.sim.placement`'s.
"""

from __future__ import annotations

import math
import warnings
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from .. import formats
from ..core import faults, imageio
from ..core.config import Config, seed_setting, setting
from ..core.errors import ConfigError, OccgenError, OccgenWarning
from ..formats import folder_fingerprint
from ..inputs.faces import FACE_SOURCES, BadFace, FaceSource, open_faces
from ..inputs.objectpack import default_cache_dir
from ..inputs.objects import ObjectBank, load_objects
from ..runtime.output import check_apart, check_cache_apart
from ..runtime.stage import ShardWork, Stage, run_stage
from ..sim import camera, placement, scene, template
from ..sim.camera import Scene
from ..sim.moves import MoveSet
from ..sim.scene import BOUNDS, DEFAULTS, SCALES

TABLE = "scenes"
COMPOSE_STAGE = 1
#: targets drawn for a sample, each with up to max_redraws objects, before compose gives up on it
TARGET_REDRAWS = 20


class ComposeError(OccgenError, ValueError):
    """Input that makes a compose run meaningless (no objects, no faces)."""


#: the counts ``--object-variants`` takes
VARIANT_COUNTS = (1, 2, 4, 8)
#: what each variant is called in a row's object_id (the object's id, then this)
VARIANT_SUFFIX = ("", "#mirrored", "#turned", "#turned-mirrored", "#quarter", "#quarter-mirrored",
                  "#three-quarters", "#three-quarters-mirrored")


def variant(rgba: np.ndarray, k: int) -> np.ndarray:
    """Variant ``k`` of an object (:data:`VARIANT_SUFFIX`): 0 as it is; odd ones mirrored left to
    right; 2-3 turned a half, 4-5 a quarter anticlockwise, 6-7 three quarters."""
    if k == 0:
        return rgba
    out = np.rot90(rgba, (0, 2, 1, 3)[k // 2])
    if k % 2:
        out = out[:, ::-1]
    return np.ascontiguousarray(out)


@dataclass(frozen=True)
class ComposeConfig(Config):
    takes_urls = frozenset({"faces", "objects"})
    faces: str = setting(help="Face source: an image folder Name/Name_0001.jpg, an insightface train.rec (or its "
                              "folder), or an MS-Celeb TSV. Crops of 112x112 pass through as aligned; other photos "
                              "are aligned with dlib.", kind="path", metavar="PATH")
    objects: str = setting(help="An objects folder made by occgen extract.", kind="path", metavar="DIR")
    num: int = setting(help="Number of samples to compose.", kind="int", min=1, max=10**10)
    seed: int = seed_setting("Seed of every random draw.")
    faces_format: str | None = setting(None, "Name the face source's format instead of detecting it.", kind="str",
                                       choices=tuple(FACE_SOURCES.names()))
    occlusion: tuple[float, float] = setting((0.2, 0.6), "Range a:b of target occlusion (fraction of what "
                                             "--occlusion-of names) for occluded samples.", **BOUNDS["occlusion"])
    occlusion_of: str = setting("image", "What an occlusion is a fraction of: image, the whole 112x112 crop (the "
                                         "default of every stage: the measure under which eval's Table I takes the "
                                         "paper's shape), or region, the face region (about x 22-90, y 26-110 of "
                                         "the crop). The label and the needed moves are the same under both: a move "
                                         "clears the face region.", **BOUNDS["occlusion_of"])
    none_fraction: float = setting(0.2, "Fraction of samples labelled none (no occluder on the face region).",
                                   kind="float", min=0, max=1)
    none_beside: float = setting(0.5, "Fraction of none samples that still show an object close beside the face.",
                                 kind="float", min=0, max=1)
    object_split: str = setting("train", "Use objects of this split (train for training data, val for evaluation).",
                                kind="str", choices=("train", "val"), option="--split", aliases=("--object-split",))
    gain: tuple[float, float] = setting(DEFAULTS["gain"], "Range a:b of the parallax gain g (face-crop pixels "
                                        "per unit of camera movement).", **BOUNDS["gain"])
    scale: tuple[float, float] | None = setting(None, "Range a:b of the occluder's extent across its approach, "
                                                "relative to the face region's (default 0.9:1.5 for "
                                                "--occlusion-of region, 1.5:2.5 for image, whose targets need "
                                                "objects about as large as the crop).", **BOUNDS["scale"])
    across: float = setting(DEFAULTS["across"], "Largest offset of the occluder across its approach, as a "
                                                "fraction of the face region's extent.", **BOUNDS["across"])
    soften: float = setting(DEFAULTS["soften"], "Sigma (pixels) of the blur that softens the occluder's edge.",
                            **BOUNDS["soften"])
    tolerance: float = setting(DEFAULTS["tolerance"], "Accepted distance of a sample's occlusion from its target "
                                                      "(fraction).", **BOUNDS["tolerance"])
    max_rescales: int = setting(DEFAULTS["max_rescales"], "Enlargements of an object that cannot reach its target, "
                                                          "before it is replaced.", **BOUNDS["max_rescales"])
    max_redraws: int = setting(DEFAULTS["max_redraws"], "Objects tried for a sample before compose gives up on it.",
                               **BOUNDS["max_redraws"])
    moves: str = setting("axis", "The camera moves: axis, the paper's four (left, right, up, down), or diagonal, "
                                 "the four and up-left, up-right, down-left, down-right as unit camera vectors. "
                                 "The label is the shortest way out over them, and every later stage, model and "
                                 "evaluation follows the set the folder records.", **BOUNDS["moves"])
    occluders: tuple[int, int] = setting((1, 1), "Objects per occluded sample, N or a range A-B: each comes from its "
                                                 "own side, and their union brings the face to the target occlusion "
                                                 "(they move together, with one parallax gain).", **BOUNDS["occluders"])
    object_variants: int = setting(1, "Ways each object is drawn: 1, as extracted; 2, also mirrored left to right; "
                                      "4, also turned upside down, and that mirrored; 8, also turned a quarter each "
                                      "way, and those mirrored. More variants show the models more occluders than "
                                      "the objects folder holds.", kind="int", min=1, max=8)
    jpeg_quality: int = setting(95, "JPEG quality of the occluded view.", kind="int", min=1, max=100)
    samples_per_shard: int = setting(1000, "Samples per output shard (the unit of parallel work and of resume).",
                                     kind="int", min=1, max=100_000)
    identities: tuple[str, ...] | None = setting(None, "File of identities (one per line) to take faces from; "
                                                 "others are not used.", kind="names", nonempty=True, metavar="FILE")
    exclude_identities: tuple[str, ...] = setting((), "File of identities (one per line) never to use, e.g. the "
                                                  "evaluation's people.", kind="names", metavar="FILE")
    strict: bool = setting(False, "Refuse identities or exclude_identities that name people the face source does "
                                  "not have (without it, a warning).", kind="bool")
    inputs: dict = setting(help="What identifies the inputs (filled in by the run).", kind="dict", cli=False,
                           factory=dict)

    def check(self) -> None:
        if self.object_variants not in VARIANT_COUNTS:
            raise ConfigError("object_variants", self.object_variants, "must be 1, 2, 4 or 8")
        if self.scale is None:  # the measure's own range, recorded as such
            object.__setattr__(self, "scale", SCALES[self.occlusion_of])
        shards = math.ceil(self.num / self.samples_per_shard)
        if shards > formats.MAX_SHARDS:  # fails now, not after planning a run that cannot be written
            raise ConfigError("samples_per_shard", self.samples_per_shard,
                              f"num {self.num:,} in shards of {self.samples_per_shard:,} makes {shards:,} shards, over "
                              f"the {formats.MAX_SHARDS:,} a folder holds; use at least "
                              f"{math.ceil(self.num / formats.MAX_SHARDS):,}")


# ---------------------------------------------------------------------------------------------
# inputs

def fingerprint(cfg: ComposeConfig, faces: FaceSource) -> dict:
    """What identifies the inputs, so a resumed run can tell they did not change."""
    return {"objects_sha256": folder_fingerprint(cfg.objects), "faces_format": faces.format,
            "faces_count": len(faces), "faces_files": faces.fingerprint()}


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


def useful_cache(size: int, population: int) -> int:
    """``size``, or 0 where uniform draws from ``population`` items would hit a cache of ``size``
    less than one time in ten."""
    return size if size * 10 >= population else 0


def _counters(move_set: MoveSet) -> dict:
    return {"samples": 0, "labels": {n: 0 for n in move_set.names}, "occluders": {}, "occlusion_histogram": {},
            "face_rejections": 0, "face_rejection_reasons": {}, "rescales": 0, "redraws": 0,
            "none_with_object": 0, "target_redraws": 0, "relabelled": 0}


@dataclass
class Drawn:
    """A sample's random choices, drawn before anything is rendered: ``label``, the move drawn
    (the scene's own label may be another, shorter way out); the parallax ``gain``; the face (its
    index in the source, and its record, JPEG and decoded pixels) and the ``rejected`` faces' reasons
    before it; an occluded sample's ``scene`` (:class:`occgen.sim.scene.DrawnScene`); the occluders
    ``placed`` (the scene's, or a none sample's object beside the face)."""

    sample_id: int
    label: int
    gain: float
    face_index: int
    face: tuple
    rejected: list
    scene: object
    placed: list


@dataclass
class ComposeTask:
    cfg: ComposeConfig
    objects: ObjectBank
    faces: object
    face_indices: np.ndarray | None  # the faces drawn from; None: all of them
    out_dir: str
    #: decoded faces and objects kept for reuse within a worker (0: decode every draw); a cache
    #: that could not reach a tenth of hits (fewer entries than a tenth of what is drawn from,
    #: drawn uniformly) is left off
    face_cache: int = 4096
    object_cache: int = 2048

    def __post_init__(self):
        self.settings = scene.SceneSettings.of(self.cfg)
        self.move_set = self.settings.move_set
        self._faces = _LRU(useful_cache(self.face_cache, self._population))
        self._objects = _LRU(useful_cache(self.object_cache, self._drawable))

    @property
    def _population(self) -> int:
        return len(self.faces) if self.face_indices is None else len(self.face_indices)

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

    @property
    def _drawable(self) -> int:
        """Objects a draw picks from: every variant of every object (:func:`variant`)."""
        return len(self.objects) * self.cfg.object_variants

    def _object(self, j: int) -> np.ndarray:
        """Drawable object ``j``: variant ``j // len(objects)`` of object ``j % len(objects)``,
        decoded and turned once while it stays in the cache."""
        n = len(self.objects)
        return self._objects.get_or(j, lambda: variant(imageio.decode_any(self.objects.png(j % n)), j // n))

    def _object_id(self, j: int) -> str:
        n = len(self.objects)
        return self.objects.ids[j % n] + (VARIANT_SUFFIX[j // n] if j >= n else "")

    def draw(self, sample_id: int) -> "Drawn":
        """Every random choice of sample ``sample_id``, from its own stream, in the stream's order:
        its move, its parallax gain, its face (past unusable ones), and its occluders (placed and
        labelled by :func:`occgen.sim.scene.draw_scene`), or for a ``none`` sample, maybe an
        object beside the face."""
        cfg, settings, move_set = self.cfg, self.settings, self.move_set
        rng = np.random.default_rng([cfg.seed, COMPOSE_STAGE, sample_id])
        label = 0 if rng.random() < cfg.none_fraction else int(rng.integers(1, len(move_set)))
        gain = float(rng.uniform(*cfg.gain))
        rejected = []
        for _ in range(64):
            k = int(rng.integers(self._population))
            fi = k if self.face_indices is None else int(self.face_indices[k])
            try:
                face = self._face(fi)
                break
            except BadFace as e:
                rejected.append(e.reason)
        else:
            raise ComposeError("64 face draws in a row were unusable; check the face source")
        drawn, placed = None, []
        if label:
            drawn = scene.draw_scene(rng, settings, face[2], gain, draw_target=lambda r: r.uniform(*cfg.occlusion),
                                     draw_move=lambda r: label, sides_of=move_set, move_set=move_set,
                                     n_objects=self._drawable, get_object=self._object, tries=TARGET_REDRAWS,
                                     as_stored=True)
            if drawn is None:
                raise ComposeError(f"sample {sample_id}: no object reached any of {TARGET_REDRAWS} occlusion targets "
                                   f"in {cfg.occlusion[0]}:{cfg.occlusion[1]} within tolerance {cfg.tolerance}; "
                                   "widen occlusion or scale, or raise tolerance")
            placed = drawn.placed
        elif rng.random() < cfg.none_beside:
            sides = move_set.sides
            side = sides[int(rng.integers(len(sides)))]
            j = int(rng.integers(self._drawable))
            factor = float(rng.uniform(*cfg.scale))
            offset = float(rng.uniform(-cfg.across, cfg.across)) * placement.across_extent(side)
            margin = int(rng.integers(1, 12))
            occluder = placement.sized_occluder(self._object(j), side, factor, cfg.soften)
            spot = placement.place_beside(occluder, side, offset, margin)
            if spot is not None:
                placed = [scene.Placed(j, side, occluder, spot[0], spot[1], factor)]
        return Drawn(sample_id, label, gain, fi, face, rejected, drawn, placed)

    def row(self, d: "Drawn") -> dict:
        """The row of a drawn sample: its ids, its placement, its needed moves, and its views
        rendered and encoded (the clean face, x_t, the occluder's mask and its pixels)."""
        cfg, move_set = self.cfg, self.move_set
        rec, face_jpeg, face = d.face
        row = {"sample_id": d.sample_id, "face_id": rec.face_id, "identity": rec.identity, "face_index": d.face_index,
               "object_id": "", "category": "", "label": d.label, "side": "", "occlusion_target": 0.0,
               "parallax_gain": d.gain, "object_x": 0.0, "object_y": 0.0, "object_width": 0,
               "object_height": 0, "object_scale": 0.0, "soften": cfg.soften, "rescales": 0, "redraws": 0}
        if d.scene is not None:  # its occluders composited once, by draw_scene
            view_of = d.scene.view
            row.update(occlusion_target=d.scene.target, rescales=d.scene.rescales, redraws=d.scene.redraws,
                       label=d.scene.label)  # a thin occluder on the face's axis can clear sooner the other way
        else:
            occluder, x, y = scene.union(d.placed)
            view_of = Scene(face, occluder, float(x), float(y), d.gain)
        occluder, x, y = view_of.occluder, view_of.x, view_of.y
        if d.placed:
            first = d.placed[0]
            row.update(object_id=self._object_id(first.object_index),
                       category=self.objects.categories[first.object_index % len(self.objects)], side=first.side,
                       object_x=float(x),
                       object_y=float(y), object_width=int(occluder.shape[1]), object_height=int(occluder.shape[0]),
                       object_scale=first.scale)
        row["occluder_ids"] = [self._object_id(p.object_index) for p in d.placed]
        row["occluder_sides"] = [p.side for p in d.placed]
        row["needed_distances"] = d.scene.distances if d.scene is not None else [0.0] * len(move_set.occluding)
        image, mask = camera.view(view_of)
        sid = d.sample_id
        row.update(
            face=imageio.image_cell(face_jpeg, f"{sid}_face.jpg"),
            image=imageio.image_cell(imageio.encode_jpeg(image, cfg.jpeg_quality), f"{sid}.jpg"),
            mask=imageio.image_cell(imageio.encode_png(mask, level=0), f"{sid}_mask.png"),
            occluder=imageio.image_cell(imageio.encode_png(occluder, level=0), f"{sid}_occluder.png")
            if occluder is not None else None,
            occlusion=template.occlusion(mask, cfg.occlusion_of),
        )
        return row

    def count(self, d: "Drawn", row: dict, counters: dict) -> None:
        """Add a sample to its shard's counters: the faces rejected on the way, the redraws and
        rescales, a relabel, a none sample with an object beside it, its label, its occluders and
        its occlusion."""
        for reason in d.rejected:
            counters["face_rejections"] += 1
            counters["face_rejection_reasons"][reason] = counters["face_rejection_reasons"].get(reason, 0) + 1
        if d.scene is not None:
            counters["target_redraws"] += d.scene.target_redraws
            counters["relabelled"] += d.scene.label != d.label
        elif d.placed:
            counters["none_with_object"] += 1
        counters["samples"] += 1
        counters["labels"][self.move_set.names[row["label"]]] += 1
        counters["occluders"][str(len(d.placed))] = counters["occluders"].get(str(len(d.placed)), 0) + 1
        counters["rescales"] += row["rescales"]
        counters["redraws"] += row["redraws"]
        bucket = f"{math.floor(row['occlusion'] * 10) / 10:.1f}"
        counters["occlusion_histogram"][bucket] = counters["occlusion_histogram"].get(bucket, 0) + 1

    def sample(self, sample_id: int, counters: dict) -> dict:
        """Draw sample ``sample_id``, make its row and count it."""
        drawn = self.draw(sample_id)
        row = self.row(drawn)
        self.count(drawn, row, counters)
        faults.reached("compose_sample")
        return row

    def __call__(self, index: int) -> tuple[dict, dict]:
        n = self.cfg.samples_per_shard
        counters = _counters(self.move_set)
        first, end = index * n, min(self.cfg.num, (index + 1) * n)
        with formats.ShardWriter(self.out_dir, index, TABLE, scene.RAW_IMAGES, labels=self.move_set.names) as writer:
            for start in range(first, end, formats.PART_ROWS):
                writer.write([self.sample(i, counters) for i in range(start, min(end, start + formats.PART_ROWS))])
        return writer.entry, counters


def _check_named_people(cfg: ComposeConfig, present: set[str]) -> None:
    """Warn (or, with ``strict``, refuse) when the identity lists name people the source
    (whose identities are ``present``) lacks."""
    for field_name in ("identities", "exclude_identities"):
        unknown = sorted(set(getattr(cfg, field_name) or ()) - present)
        if not unknown:
            continue
        message = (f"{field_name}: {len(unknown)} of the people named are not in {cfg.faces} "
                   f"({', '.join(unknown[:5])}{', ...' if len(unknown) > 5 else ''})")
        if cfg.strict:
            raise ComposeError(message + "; strict refuses the run")
        warnings.warn(OccgenWarning(message), stacklevel=3)


def prepare(cfg: ComposeConfig, out_dir: str, faces: FaceSource | None = None) -> ComposeTask:
    objects = load_objects(cfg.objects, cfg.object_split)
    faces = faces if faces is not None else open_faces(cfg.faces, cfg.faces_format)
    indices = None
    if cfg.identities is not None or cfg.exclude_identities:
        keep = set(cfg.identities) if cfg.identities is not None else None
        drop = set(cfg.exclude_identities)
        chosen, present = [], set()
        for i in range(len(faces)):
            try:
                ident = faces.identity(i)
            except BadFace:
                continue
            present.add(ident)
            if (keep is None or ident in keep) and ident not in drop:
                chosen.append(i)
        indices = np.asarray(chosen, dtype=np.int64)
        _check_named_people(cfg, present)
    if not (len(faces) if indices is None else len(indices)):
        raise ComposeError(f"{cfg.faces} holds no faces to use")
    return ComposeTask(cfg=cfg, objects=objects, faces=faces, face_indices=indices, out_dir=out_dir)


def compose(cfg: ComposeConfig, out_dir: str, cache_dir: str | None = None, **run) -> dict:
    """Run (or resume) ``compose`` into ``out_dir``; return the final manifest (``cache_dir``: where
    the object pack is kept, by default :func:`occgen.inputs.objectpack.default_cache_dir`; ``run``: the
    options of :func:`occgen.runtime.stage.run_stage`)."""
    faces = open_faces(cfg.faces, cfg.faces_format)  # once: opening a TSV reads the whole file
    if not cfg.inputs:
        cfg = cfg.replace(inputs=fingerprint(cfg, faces))
    task = prepare(cfg, out_dir, faces)
    cache = cache_dir or default_cache_dir()

    check_apart(cache, [cfg.faces, cfg.objects])  # the cache is written: never into an input
    check_cache_apart(cache, out_dir)  # nor into the output, nor around it
    work = ShardWork(task, task.num_shards, units=task.samples_in, total=cfg.num,
                     before=lambda: task.objects.open_pack(cache_dir))
    return run_stage(STAGE, work, cfg.to_dict(), out_dir, inputs=[cfg.faces, cfg.objects], seed=cfg.seed, **run)


STAGE = Stage("compose", ComposeConfig, compose, output="shards", table=TABLE, unit="sample",
              inputs={"objects_sha256": "the objects folder's shards",
                      "faces_files": "the face files (added, removed or modified)",
                      "faces_count": "the number of faces", "faces_format": "the face source's format"})
