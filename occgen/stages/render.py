"""``render``: simulated trial moves.  For each occluded scene, K trial moves along the label's
direction give (x_t, x_t+1) pairs with the movement regressor's target
``ratio = min(1, d_trial / d_needed)``, and the target view after the needed move.

Every random choice of a scene's trials is drawn from a generator seeded by
``(seed, RENDER_STAGE, sample_id)``; render shard i is made from scenes shard i.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pyarrow as pa

from .. import formats, storage
from ..core import faults, imageio
from ..core.config import Config, seed_setting, setting
from ..core.errors import ConfigError, InputError
from ..formats import folder_fingerprint, input_shards, open_input
from ..models.checkpoints import checkpoint_file
from ..models.inference import ApdcDirections
from ..runtime.stage import ShardWork, Stage, run_stage
from ..sim import camera, moves, scene
from ..sim.camera import Scene
from ..sim.moves import MoveSet

TABLE = "pairs"
RENDER_STAGE = 2
#: the stream of the wrong trials' draws (--wrong-trials), apart from the trial moves' own
WRONG_TRIALS_STREAM = 1
#: the scene columns that rendering a scene's pairs reads
SCENE_INPUTS = ["sample_id", "label", "face", "image", "occluder", "object_x", "object_y", "parallax_gain",
                "needed_distances", "object_id", "side"]


@dataclass(frozen=True)
class Realism(Config):
    """Differences between the two views that a real robot sees; all off by default."""

    brightness: float = setting(0.0, "Realism: max brightness offset of x_t+1 (0..255 scale).", kind="float",
                                min=0, max=255)
    contrast: float = setting(0.0, "Realism: max contrast change of x_t+1 (fraction).", kind="float", min=0, max=1)
    noise: float = setting(0.0, "Realism: max sigma of Gaussian sensor noise on x_t+1 (0..255 scale).",
                           kind="float", min=0, max=255)
    recrop: float = setting(0.0, "Realism: max re-crop jitter of x_t+1, in pixels (detectors never re-crop "
                                 "exactly).", kind="float", min=0, max=28)
    jpeg_quality: int = setting(95, "JPEG quality of x_t+1 and the target view.", kind="int", min=1, max=100)


@dataclass(frozen=True)
class RenderConfig(Config):
    takes_urls = frozenset({"scenes", "features", "apdc"})
    scenes: str = setting(help="A scenes folder made by occgen compose.", kind="path", metavar="DIR")
    trials: int = setting(3, "Trial moves drawn per occluded scene (one pairs row each).", kind="int", min=1,
                          max=100)
    trial_fraction: tuple[float, float] = setting((0.1, 1.25), "Range a:b of each trial move as a fraction of the "
                                                  "needed move; values >= 1 give ratio 1.", kind="range", min=0,
                                                  max=10, min_open=True)
    seed: int = seed_setting("Seed of the trial draws.")
    rows: str = setting("slim", "slim: each row keeps the scene's ids, label, x_t and occlusion, and a join on "
                                "sample_id with the scenes gives back the rest (face, mask, occluder, placement); "
                                "full: every scene column on every row, as in schema version 2.", kind="str",
                        choices=("slim", "full"))
    apdc: str | None = setting(None, "A trained APDC (occgen train apdc): each scene's trial moves go the way it "
                                     "picks, as the paper trains the MR, wrong picks included. Without it trials "
                                     "go along the label.", kind="path", metavar="FILE")
    wrong_trials: float = setting(0.0, "Share of the occluded scenes whose trials go along another move than the "
                                       "label (or the APDC's pick), drawn at random among the other moves: the same "
                                       "trial moves, the wrong ways a real APDC goes, often enough for train mr "
                                       "--signed to learn what a trial the wrong way looks like. 0 (the default) "
                                       "draws none.", kind="float",
                                  min=0, max=1)
    features: str | None = setting(None, "With --apdc: the features of these scenes (occgen embed of the scenes, or "
                                         "of pairs made from them); without it the APDC's recognizer runs here.",
                                   kind="path", metavar="DIR")
    realism: Realism = setting(help="Differences between the two views (see Realism).", kind="record", cli=False,
                               factory=Realism)
    inputs: dict = setting(help="What identifies the inputs (filled in by the run).", kind="dict", cli=False,
                           factory=dict)

    def check(self) -> None:
        if not isinstance(self.realism, Realism):
            raise ConfigError("realism", self.realism, "must be a Realism")
        if self.features is not None and self.apdc is None:
            raise ConfigError("features", self.features, "is read only with apdc")


def move(move_set: MoveSet, label: int, distance: float) -> tuple[float, float]:
    """The camera offset of a move of ``distance`` along ``label``'s direction."""
    dx, dy = move_set.vectors[int(label)]
    return float(dx) * distance, float(dy) * distance


#: the realism columns of a row when every option is off
NO_REALISM = {"brightness": 0.0, "contrast": 0.0, "noise_sigma": 0.0, "recrop_dx": 0.0, "recrop_dy": 0.0}


def apply_realism(image: np.ndarray, rng: np.random.Generator, realism: Realism) -> tuple[np.ndarray, dict]:
    """x_t+1 with the realism options applied; the values drawn are returned for the row."""
    drawn = dict(NO_REALISM)
    if not (realism.brightness or realism.contrast or realism.noise or realism.recrop):
        return image, drawn
    out = image.astype(np.float32)
    if realism.recrop:
        drawn["recrop_dx"] = float(rng.uniform(-realism.recrop, realism.recrop))
        drawn["recrop_dy"] = float(rng.uniform(-realism.recrop, realism.recrop))
        m = np.float32([[1, 0, drawn["recrop_dx"]], [0, 1, drawn["recrop_dy"]]])
        out = cv2.warpAffine(out, m, (out.shape[1], out.shape[0]), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_REPLICATE)
    if realism.brightness or realism.contrast:
        drawn["brightness"] = float(rng.uniform(-realism.brightness, realism.brightness))
        drawn["contrast"] = float(rng.uniform(-realism.contrast, realism.contrast))
        out = (out - 128.0) * (1.0 + drawn["contrast"]) + 128.0 + drawn["brightness"]
    if realism.noise:
        drawn["noise_sigma"] = float(rng.uniform(0, realism.noise))
        out = out + rng.normal(0.0, drawn["noise_sigma"], out.shape).astype(np.float32)
    return np.clip(np.floor(out + 0.5), 0, 255).astype(np.uint8), drawn


def _stored_needed(view_of: Scene, move_set: MoveSet, label: int) -> float:
    """The needed distance as the float32 the row stores, never short of clearing the face."""
    needed = np.float32(camera.needed_distance(view_of, move_set.moves[label]))
    while camera.overlap_after(view_of, move(move_set, label, float(needed))):
        needed = np.nextafter(needed, np.float32(np.inf))
    return float(needed)


def _counters() -> dict:
    return {"scenes": 0, "occluded_scenes": 0, "none_scenes": 0, "pairs": 0, "ratio_one": 0, "apdc_none": 0,
            "apdc_wrong": 0, "wrong_trials": 0,
            "ratio_histogram": {}}


@dataclass
class RenderTask:
    cfg: RenderConfig
    shards: list[str]
    out_dir: str
    rows_per_shard: list[int]
    directions: ApdcDirections | None = None
    hashes: list[str] | None = None  # each input shard's recorded sha256, checked as it is read
    move_set: MoveSet = moves.AXIS  # the scenes' (read from their folder)

    @property
    def num_shards(self) -> int:
        return len(self.shards)

    def scenes_in(self, index: int) -> int:
        return self.rows_per_shard[index]

    def pairs_of(self, row: dict, counters: dict, direction: int | None = None) -> list[dict]:
        """The pairs columns of a scene's rows (its scene columns are carried over as they are).

        ``row`` needs the columns of :data:`SCENE_INPUTS`.  Trials go along ``direction`` (the
        APDC's pick), or along the label when it is None.  A wrong direction is physics too: the
        needed move along it is the scene's (the occluder crosses the face and leaves it on the
        other side), and so are the target view and the ratio.  An occluded scene the APDC calls
        none gets one row with no trial: ``trial_direction`` 0, null trial columns and ratio, the
        label's needed move and target view.
        """
        cfg, move_set = self.cfg, self.move_set
        q = cfg.realism.jpeg_quality
        label = int(row["label"])
        no_distances = [0.0] * len(move_set.occluding)
        counters["scenes"] += 1
        faults.reached("render_scene")
        if label == 0 or row.get("occluder") is None:
            counters["none_scenes"] += 1
            return [dict(trial_direction=0, trial_index=None, trial_distance=None, next_image=None,
                         needed_distance=0.0, target_image=row["image"], ratio=None, jpeg_quality=q,
                         needed_distances=no_distances, **NO_REALISM)]
        counters["occluded_scenes"] += 1
        rng = np.random.default_rng([cfg.seed, RENDER_STAGE, int(row["sample_id"])])
        view_of = scene.from_row(row)
        # scenes written before schema version 2 lack the distances: they are made here
        distances = row["needed_distances"] if row.get("needed_distances") is not None else \
            scene.stored_distances(view_of, move_set)
        way = label if direction is None else int(direction)
        if way == 0:  # the APDC sees no occluder: no trial move
            counters["apdc_none"] += 1
            way = label
        apdc_none = direction is not None and int(direction) == 0
        counters["apdc_wrong"] += not apdc_none and way != label
        needed = scale = _stored_needed(view_of, move_set, way)  # the trials are fractions of ``scale``
        if cfg.wrong_trials > 0 and not apdc_none:  # its own stream: the trial moves are drawn as without it
            wrong = np.random.default_rng([cfg.seed, RENDER_STAGE, int(row["sample_id"]), WRONG_TRIALS_STREAM])
            if wrong.uniform() < cfg.wrong_trials:  # the same trial moves, another way
                way = int(wrong.choice([m.label for m in move_set.occluding if m.label != way]))
                needed = _stored_needed(view_of, move_set, way)
                counters["wrong_trials"] += 1
        target, _ = camera.view(view_of, move(move_set, way, needed), with_mask=False)
        target_cell = imageio.image_cell(imageio.encode_jpeg(target, q), f"{row['sample_id']}_target.jpg")
        if apdc_none:
            return [dict(trial_direction=0, trial_index=None, trial_distance=None, next_image=None,
                         needed_distance=needed, target_image=target_cell, ratio=None, jpeg_quality=q,
                         needed_distances=distances, **NO_REALISM)]
        label = way
        out = []
        for k in range(cfg.trials):
            trial = float(np.float32(float(rng.uniform(*cfg.trial_fraction)) * scale))  # as stored
            nxt, _ = camera.view(view_of, move(move_set, label, trial), with_mask=False)
            nxt, drawn = apply_realism(nxt, rng, cfg.realism)
            ratio = min(1.0, trial / needed) if needed > 0 else 1.0
            out.append(dict(trial_direction=label, needed_distances=distances, trial_index=k, trial_distance=trial,
                            next_image=imageio.image_cell(imageio.encode_jpeg(nxt, q), f"{row['sample_id']}_{k}.jpg"),
                            needed_distance=needed, target_image=target_cell, ratio=ratio, jpeg_quality=q, **drawn))
            counters["pairs"] += 1
            counters["ratio_one"] += ratio >= 1.0
            bucket = f"{min(0.9, np.floor(ratio * 10) / 10):.1f}"
            counters["ratio_histogram"][bucket] = counters["ratio_histogram"].get(bucket, 0) + 1
        return out

    def __call__(self, index: int) -> tuple[dict, dict]:
        counters = _counters()
        pf = formats.open_shard(self.shards[index], self.hashes[index] if self.hashes else None)
        with formats.ShardWriter(self.out_dir, index, TABLE, scene.RAW_IMAGES, slim=self.cfg.rows == "slim",
                               labels=self.move_set.names) as writer:
            schema = writer.arrow_schema
            for batch in pf.iter_batches(batch_size=formats.PART_ROWS):
                rows_of, added = [], []
                inputs = [c for c in SCENE_INPUTS if c in batch.schema.names]
                rows = batch.select(inputs).to_pylist()
                picks: dict[int, int] = {}
                if self.directions is not None:
                    occluded = [i for i, r in enumerate(rows) if r["label"] and r.get("occluder") is not None]
                    picks = dict(zip(occluded, self.directions(index, [rows[i] for i in occluded])))
                for i, row in enumerate(rows):
                    for pair in self.pairs_of(row, counters, picks.get(i)):
                        rows_of.append(i)
                        added.append(pair)
                # the scene columns go over in Arrow, never through Python objects
                carried = batch.select([n for n in batch.schema.names if n in schema.names])
                carried = carried.take(pa.array(rows_of, pa.int64()))
                columns = {name: carried.column(name) for name in carried.schema.names}
                if "occluder_ids" in schema.names and "occluder_ids" not in columns:
                    # scenes written before schema version 4: one occluder, or none
                    columns["occluder_ids"] = pa.array([[rows[i]["object_id"]] if rows[i]["object_id"] else []
                                                        for i in rows_of], pa.list_(pa.string()))
                    columns["occluder_sides"] = pa.array([[rows[i]["side"]] if rows[i]["object_id"] else []
                                                          for i in rows_of], pa.list_(pa.string()))
                for name in schema.names:
                    if name not in columns:
                        columns[name] = pa.array([pair[name] for pair in added], schema.field(name).type)
                writer.write(pa.Table.from_arrays([columns[name] for name in schema.names], schema=schema))
        return writer.entry, counters


def prepare(cfg: RenderConfig, out_dir: str) -> RenderTask:
    open_input(cfg.scenes, ["scenes"])
    shards, rows, hashes = input_shards(cfg.scenes)
    directions = None
    if cfg.apdc is not None:
        directions = ApdcDirections(cfg.apdc, cfg.features)
        directions.check()  # a wrong checkpoint or features folder stops the run here, not in a worker
        if cfg.features is not None:
            open_input(cfg.features, ["features"])
            feature_shards = input_shards(cfg.features)[0]
            if len(feature_shards) != len(shards):
                raise InputError(f"{cfg.features} has {len(feature_shards)} shards, {cfg.scenes} {len(shards)}: "
                                 "embed these scenes, or pairs rendered from them")
    move_set = moves.of_config(formats.read_manifest(cfg.scenes)["config"])
    if directions is not None and tuple(directions.classes) != move_set.names:
        raise InputError(f"{cfg.apdc} picks among {', '.join(directions.classes)}; {cfg.scenes} was composed with the "
                         f"{move_set.name} moves ({', '.join(move_set.names)})")
    return RenderTask(cfg=cfg, shards=shards, out_dir=out_dir, rows_per_shard=rows, directions=directions,
                      hashes=hashes, move_set=move_set)


def render(cfg: RenderConfig, out_dir: str, **run) -> dict:
    """Run (or resume) ``render`` into ``out_dir``; return the final manifest (``run``: the options
    of :func:`occgen.runtime.stage.run_stage`)."""
    if cfg.apdc:  # the checkpoint, or the folder train wrote it into
        cfg = cfg.replace(apdc=checkpoint_file(cfg.apdc, "apdc"))
    if not cfg.inputs:
        inputs = {"scenes_sha256": folder_fingerprint(cfg.scenes)}
        if cfg.apdc is not None:
            inputs["apdc_sha256"] = storage.member_sha256(cfg.apdc, "checkpoint")
        if cfg.features is not None:
            inputs["features_sha256"] = folder_fingerprint(cfg.features)
        cfg = cfg.replace(inputs=inputs)
    task = prepare(cfg, out_dir)
    # the scenes' spec, carried unchanged for the stages after this one, and its measure and move
    # set at the top as before (older scenes: region, axis)
    spec = scene.spec(formats.read_manifest(cfg.scenes)["config"])
    config = dict(cfg.to_dict(), occlusion_of=spec["occlusion_of"], moves=task.move_set.name, scene=spec)
    work = ShardWork(task, task.num_shards, units=task.scenes_in, total=sum(task.rows_per_shard))
    return run_stage(STAGE, work, config, out_dir, inputs=[cfg.scenes, cfg.apdc, cfg.features], seed=cfg.seed, **run)


STAGE = Stage("render", RenderConfig, render, output="shards", table=TABLE, unit="scene",
              inputs={"scenes_sha256": "the scenes folder's shards", "apdc_sha256": "the APDC checkpoint",
                      "features_sha256": "the features folder's shards"})
