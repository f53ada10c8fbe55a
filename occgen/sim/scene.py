"""A scene, in one place: draw its occluders (objects, sides, scales, placement, redraws), composite
them, find its needed moves and its label, render it, and turn it into a row and back.

Sampling is kept apart from applying: every random choice is drawn from the generator a caller
passes (compose seeds it per sample, eval per pair), and what is drawn is a plain record
(:class:`Occlusion`); rendering a view is then a pure function of the record and the pixels
(:func:`occgen.sim.camera.view`).

With several occluders (``occluders`` above 1) each comes from its own side, and the union of
them brings the face to the target occlusion: the first ``n - 1`` are placed to reach their share
of it, the last to reach the whole.  They move with one parallax gain, so the scene holds them as
one layer, composited once (the later over the earlier): its label and needed moves are those of
the union, and a move clears the face when no occluder still covers it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..core import imageio
from . import camera, placement, template
from . import moves as move_table
from .camera import Scene
from .moves import MoveSet

#: a scene's image columns written as uncompressed PNG and compressed by the shard's zstd instead
#: (PNG's own deflate is several times slower to encode and to decode): by compose, and by render,
#: which carries them on its rows
RAW_IMAGES = ("mask", "occluder")


#: the occluders' default extent across their approach (relative to the face region's), by measure
SCALES = {"region": (0.9, 1.5), "image": (1.5, 2.5)}
#: the defaults of the other occluder settings, compose's and the evaluation's probes' alike
DEFAULTS = {"gain": (1.5, 4.0), "across": 0.25, "soften": 0.8, "tolerance": 0.02, "max_rescales": 3,
            "max_redraws": 10}


#: the values each scene setting admits (:func:`occgen.core.config.setting`'s kind and bounds): what
#: compose's options take, and what a checkpoint's recorded scene distribution is checked against
BOUNDS = {"occlusion": dict(kind="range", min=0, max=1, min_open=True, max_open=True),
          "occlusion_of": dict(kind="str", choices=template.MEASURES),
          "gain": dict(kind="range", min=0, max=1000, min_open=True),
          "scale": dict(kind="range", min=0, max=10, min_open=True),
          "across": dict(kind="float", min=0, max=1), "soften": dict(kind="float", min=0, max=10),
          "tolerance": dict(kind="float", min=0.001, max=0.2), "max_rescales": dict(kind="int", min=0, max=20),
          "max_redraws": dict(kind="int", min=1, max=1000), "moves": dict(kind="str", choices=tuple(move_table.MOVE_SETS)),
          "occluders": dict(kind="counts", min=1, max=3)}


#: the value of a scene setting that a folder made before the setting existed does not record:
#: what its scenes were drawn with (read through :func:`spec`, the one place that knows them)
LEGACY = {"occlusion_of": "region", "moves": "axis", "occluders": [1, 1]}


def spec(config: dict | None) -> dict:
    """The scene spec that ``config`` records: a scenes manifest's config holds it at its top (the
    compose settings of :data:`SPEC`), a pairs or features manifest's config in its ``scene``
    block (render and embed carry it on unchanged), a checkpoint's scene distribution as it is.
    A setting that a folder made before it existed lacks is its :data:`LEGACY` value; one that
    ``config`` does not hold at all (a pairs folder rendered before the block) is left out."""
    config = config or {}
    source = config["scene"] if isinstance(config.get("scene"), dict) else config
    return {k: source.get(k, LEGACY.get(k)) for k in SPEC if k in source or k in LEGACY}  # in SPEC's order


def recorded(config: dict | None, name: str):
    """The scene setting ``name`` (one of :data:`LEGACY`'s) as ``config`` records it (see :func:`spec`)."""
    return spec(config)[name]


@dataclass(frozen=True)
class SceneSettings:
    """How a scene's occluders are drawn: compose's settings, and those of the evaluation's probes."""

    gain: tuple[float, float]
    scale: tuple[float, float]
    across: float
    soften: float
    tolerance: float
    max_rescales: int
    max_redraws: int
    occlusion_of: str = LEGACY["occlusion_of"]
    moves: str = LEGACY["moves"]
    occluders: tuple[int, int] = tuple(LEGACY["occluders"])

    @classmethod
    def of(cls, source) -> "SceneSettings":
        """The settings of ``source``: a config with these fields (compose's) or a dict of them."""
        get = source.get if isinstance(source, dict) else (lambda k, d=None: getattr(source, k, d))
        values = {}
        for f in dataclasses.fields(cls):
            v = get(f.name, f.default)
            values[f.name] = tuple(v) if isinstance(v, list) else v
        return cls(**values)

    @property
    def move_set(self) -> MoveSet:
        return move_table.move_set(self.moves)


#: the settings of a scene's occluders that a compose run records, in its config
SETTINGS = tuple(f.name for f in dataclasses.fields(SceneSettings))
#: the scene spec: those settings and the occlusion targets' range, what the evaluation's probes copy
SPEC = SETTINGS + ("occlusion",)


@dataclass
class Placed:
    """One object placed on the face."""

    object_index: int
    side: str
    occluder: np.ndarray  # RGBA uint8 at face-crop scale
    x: int
    y: int
    scale: float


@dataclass
class Occlusion:
    """The objects placed to reach a target occlusion (``placed`` empty when none could)."""

    placed: list[Placed]
    rescales: int = 0
    redraws: int = 0

    def layer(self) -> tuple[np.ndarray | None, int, int]:
        """The occluders as one RGBA layer and its top-left: see :func:`union`."""
        return union(self.placed)


def canvas_mask(occluder: np.ndarray, x: int, y: int) -> np.ndarray:
    """Where ``occluder`` at whole-pixel (x, y) covers the crop (alpha >= 0.5), as an (H, W) bool."""
    H, W = template.face_region().shape
    out = np.zeros((H, W), bool)
    h, w = occluder.shape[:2]
    x0, y0, x1, y1 = max(0, x), max(0, y), min(W, x + w), min(H, y + h)
    if x1 > x0 and y1 > y0:
        out[y0:y1, x0:x1] = occluder[y0 - y:y1 - y, x0 - x:x1 - x, 3] >= 128
    return out


def union(placed: list[Placed]) -> tuple[np.ndarray | None, int, int]:
    """The placed occluders composited into one straight-alpha RGBA uint8 layer (each later one
    over the earlier, in premultiplied colour), and the layer's top-left; one occluder is its
    own layer.  (None, 0, 0) when nothing is placed."""
    if not placed:
        return None, 0, 0
    if len(placed) == 1:
        return placed[0].occluder, placed[0].x, placed[0].y
    x0, y0 = min(p.x for p in placed), min(p.y for p in placed)
    x1 = max(p.x + p.occluder.shape[1] for p in placed)
    y1 = max(p.y + p.occluder.shape[0] for p in placed)
    colour = np.zeros((y1 - y0, x1 - x0, 3), np.float64)  # premultiplied, 0..1
    alpha = np.zeros((y1 - y0, x1 - x0, 1), np.float64)
    for p in placed:
        h, w = p.occluder.shape[:2]
        a = p.occluder[..., 3:].astype(np.float64) / 255
        window = np.s_[p.y - y0:p.y - y0 + h, p.x - x0:p.x - x0 + w]
        colour[window] = p.occluder[..., :3] / 255 * a + colour[window] * (1 - a)
        alpha[window] = a + alpha[window] * (1 - a)
    straight = np.where(alpha > 0, colour / np.maximum(alpha, 1e-12), 0.0)
    out = np.concatenate([straight, alpha], axis=2)
    return np.floor(out * 255 + 0.5).clip(0, 255).astype(np.uint8), x0, y0


def draw_object(rng: np.random.Generator, settings: SceneSettings, side: str, target: float, n_objects: int,
                get_object, covered: np.ndarray | None = None) -> tuple[Placed | None, int, int]:
    """Draw an object (``get_object(j)`` gives object j's RGBA), its scale and its offset across the
    approach, and slide it in from ``side`` until the face region (or, with ``occlusion_of``
    ``image``, the whole crop) is ``target`` occluded, what ``covered`` holds counting as occluded.

    An object that cannot reach the target is enlarged (up to ``max_rescales`` times by 1.25),
    then another is drawn (up to ``max_redraws`` times).  Returns (placed or None, rescales,
    redraws).
    """
    rescales = redraws = 0
    for _ in range(settings.max_redraws + 1):
        j = int(rng.integers(n_objects))
        obj = get_object(j)
        factor = float(rng.uniform(*settings.scale))
        offset = float(rng.uniform(-settings.across, settings.across)) * placement.across_extent(side)
        for _ in range(settings.max_rescales + 1):
            occluder = placement.sized_occluder(obj, side, factor, settings.soften)
            spot = placement.place(occluder, side, offset, target, settings.tolerance, settings.occlusion_of,
                                   covered)
            if spot is not None:
                return Placed(j, side, occluder, spot[0], spot[1], factor), rescales, redraws
            factor *= 1.25
            rescales += 1
        redraws += 1
    return None, rescales, redraws


def draw_sides(rng: np.random.Generator, settings: SceneSettings, first: str, sides: tuple[str, ...]) -> list[str]:
    """The sides of a scene's occluders: ``first``, then (with ``occluders`` above 1) a drawn count
    of further sides, each drawn from ``sides`` without repeating one."""
    lo, hi = settings.occluders
    count = lo if lo == hi else int(rng.integers(lo, hi + 1))
    chosen = [first]
    rest = [s for s in sides if s != first]
    for _ in range(count - 1):
        chosen.append(rest.pop(int(rng.integers(len(rest)))))
    return chosen


def occlude(rng: np.random.Generator, settings: SceneSettings, sides: list[str], target: float, n_objects: int,
            get_object) -> Occlusion:
    """One object from each of ``sides`` whose union brings the face to ``target``: object ``i`` of
    ``n`` is placed to reach ``target * (i + 1) / n``, counting what the earlier ones cover.
    ``placed`` is empty when one of them cannot be placed (:func:`draw_object`)."""
    out = Occlusion([])
    covered = None
    for i, side in enumerate(sides):
        share = target * (i + 1) / len(sides)
        placed, rescales, redraws = draw_object(rng, settings, side, share, n_objects, get_object, covered)
        out.rescales, out.redraws = out.rescales + rescales, out.redraws + redraws
        if placed is None:
            return Occlusion([], out.rescales, out.redraws)
        out.placed.append(placed)
        if i + 1 < len(sides):
            mask = canvas_mask(placed.occluder, placed.x, placed.y)
            covered = mask if covered is None else covered | mask
    return out


@dataclass
class DrawnScene:
    """A scene drawn by :func:`draw_scene`: the view to render, what was placed, and its label."""

    view: Scene  # the face, the occluders' union at its top-left, the parallax gain
    placed: list[Placed]
    label: int  # the shortest way out (a tie goes to ``drawn``)
    distances: list[float]  # the needed move along each occluding move, in label order
    target: float  # the occlusion the occluders were placed to reach
    drawn: int  # the move away from the side the first occluder came from
    rescales: int = 0
    redraws: int = 0
    target_redraws: int = 0  # targets (and sides) drawn again because no object reached one


def draw_scene(rng: np.random.Generator, settings: SceneSettings, face: np.ndarray, gain: float, *,
               draw_target, draw_move, sides_of: MoveSet, move_set: MoveSet, n_objects: int, get_object,
               tries: int, as_stored: bool) -> DrawnScene | None:
    """Sample, place and label one occluded scene of ``face`` at parallax ``gain``: compose's samples
    and the evaluation's probes alike.

    Each of up to ``tries`` attempts draws a target (``draw_target(rng)``), the move away from the
    first occluder's side (``draw_move(rng)``, a label of ``sides_of``), the other occluders' sides
    (:func:`draw_sides`) and the objects (:func:`occlude`); a target no object reaches is drawn again
    from the same stream.  None when every attempt fails.

    The label is the shortest way out over ``move_set`` (:func:`way_out`).  ``as_stored``: from the
    needed moves as a row stores them (:func:`stored_distances`, compose's, so a row gives back its
    label), else from the exact ones (the probes', which nothing stores)."""
    rescales = redraws = 0
    for attempt in range(tries):  # noqa: B007 - the last attempt is returned with the scene
        target = float(draw_target(rng))
        drawn = int(draw_move(rng))
        sides = draw_sides(rng, settings, sides_of.side_of(drawn), sides_of.sides)
        occlusion = occlude(rng, settings, sides, target, n_objects, get_object)
        rescales, redraws = rescales + occlusion.rescales, redraws + occlusion.redraws
        if occlusion.placed:
            break
    else:
        return None
    occluder, x, y = occlusion.layer()
    view = Scene(face, occluder, float(x), float(y), gain)
    distances = stored_distances(view, move_set) if as_stored else camera.needed_distances(view, move_set.occluding)
    return DrawnScene(view, occlusion.placed, way_out(distances, drawn, move_set), distances, target, drawn,
                      rescales, redraws, attempt)


def stored_distances(scene: Scene, move_set: MoveSet) -> list[float]:
    """The needed move along each occluding move of ``move_set`` (label order), as the float32
    values a row stores, rounded up (never short of clearing the face), for the scene as its row
    stores it (the gain as float32), so that a row gives them back exactly."""
    stored = Scene(scene.face, scene.occluder, scene.x, scene.y, float(np.float32(scene.gain)))
    out = []
    for d in camera.needed_distances(stored, move_set.occluding):
        f = np.float32(d)
        out.append(float(f) if float(f) >= d else float(np.nextafter(f, np.float32(np.inf))))
    return out


def way_out(distances: list[float], drawn: int, move_set: MoveSet) -> int:
    """The label of the shortest way out; a tie goes to ``drawn``, the move away from the side
    the (first) object came from."""
    return move_set.shortest(distances, drawn)


def from_row(row: dict) -> Scene:
    """The scene of a scenes (or pairs) row, ready for :func:`occgen.sim.camera.view`."""
    face = imageio.decode_rgb(row["face"]["bytes"])
    occ = row.get("occluder")
    occluder = imageio.decode_any(occ["bytes"]) if occ and occ.get("bytes") else None
    return Scene(face=face, occluder=occluder, x=float(row["object_x"]), y=float(row["object_y"]),
                 gain=float(row["parallax_gain"]))
