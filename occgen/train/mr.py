"""``train mr``: the movement regressor, from the trial pairs' two views to the ratio of the
trial move to the needed one.

With ``--signed`` (a trial that tells, beyond the paper) it learns two things more from the same
pairs: whether the way out is back along the trial's axis (the ratio's sign, :func:`trial_targets`)
and whether the trial's axis clears the face at all.  The needed move back comes from the scenes
the pairs were rendered from, joined on ``sample_id``."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import formats, storage
from ..core import imageio
from ..core.config import Config, seed_setting, setting
from ..core.errors import ConfigError, InputError, OccgenError
from ..core.progress import Progress, plan
from ..formats import folder_fingerprint
from ..models.checkpoints import data_fingerprint, save_checkpoint
from ..models.device import cpu_capability, cpu_threads, device_setting, precision_setting, resolve, threads_setting
from ..models.policy import fit_trial_rule, share_of
from ..runtime.output import check_apart
from ..sim import moves
from .apdc import hold_objects_out
from .arrays import arrays_once, cache_dir
from .loop import (
    TrainError,
    check_learned,
    fit,
    fused_update,
    shuffled_batches,
    split_identities,
    torch_or_error,
    write_metrics,
)


@dataclass(frozen=True)
class MrConfig(Config):
    takes_urls = frozenset({"data", "scenes"})
    data: str = setting(help="The pairs folder.", kind="path", metavar="DIR", option="--pairs", aliases=("--data",))
    size: int = setting(64, "Input side the views are resized to.", kind="int", min=16, max=512)
    width: int = setting(16, "Channels of the first conv block.", kind="int", min=4, max=1024)
    backbone: str = setting("patch_cnn", "The MR's backbone, by name: patch_cnn (the default), lean_cnn and "
                                         "small_cnn (the backbones before it: about three and eight times its "
                                         "arithmetic, the same accuracy), or one that "
                                         "occgen.models.register_backbone or an installed package's "
                                         "'occgen.backbones' entry point adds.", kind="str", nonempty=True)
    epochs: int = setting(30, "Passes over the training set.", kind="int", min=1, max=100_000)
    batch_size: int = setting(64, "Pairs per optimisation step.", kind="int", min=1, max=65536)
    lr: float = setting(2e-3, "Peak learning rate (one-cycle AdamW).", kind="float", min=0, max=10, min_open=True)
    weight_decay: float = setting(1e-4, "AdamW weight decay.", kind="float", min=0, max=10)
    val_fraction: float = setting(0.25, "Share of identities held out for validation.", kind="float", min=0, max=1,
                                  min_open=True, max_open=True)
    val_objects: float = setting(0.0, "Share of the objects held out for validation as well, as train apdc's "
                                      "--val-objects: the validation pairs (and a signed MR's rule, fitted on them) "
                                      "are the held-out people's pairs whose objects are all held out, as eval's "
                                      "probes' objects are unseen; training keeps the other people's pairs whose "
                                      "objects are all kept.", kind="float", min=0, max=1, max_open=True)
    mirror: bool = setting(True, "Mirror random pairs in training.", kind="bool")
    quantile: float | None = setting(None, "Train for the cost that matters: regress this quantile of the ratio "
                                           "(the pinball loss) instead of the paper's symmetric loss (the default). "
                                           "Stopping short costs the recognition, going too far only travel: below "
                                           "0.5 the MR errs towards going further (0.2: it stops short about a "
                                           "fifth as often as it would at the median).", kind="float", min=0, max=1,
                                 min_open=True, max_open=True)
    signed: bool = setting(False, "A trial that tells (beyond the paper): learn the ratio with a sign, negative "
                                  "when the way out is back the other way along the trial's axis, and the "
                                  "probability that the trial's axis does not clear the face at all (eval then moves "
                                  "back, or asks the APDC again off that axis). Train it on pairs rendered with "
                                  "--apdc, whose trials go the wrong way as a real APDC's do.", kind="bool")
    scenes: str | None = setting(None, "With --signed: the scenes folder the pairs were rendered from, for the needed "
                                       "move back along each trial's axis (default: the one the pairs' manifest "
                                       "names; its fingerprint is checked).", kind="path", metavar="DIR")
    seed: int = seed_setting("Seed of the split, the initialisation and the batches.")
    device: str = device_setting("training")
    precision: str = precision_setting("training")
    threads: int = threads_setting("training")
    cache: str | None = setting(None, "Folder for the views decoded and resized once (uint8 arrays, read "
                                      "memory-mapped and reused by later runs on the same pairs); default: "
                                      ".cache in the --out folder.", kind="path", metavar="DIR")
    loader_workers: int = setting(0, "Processes that gather batches from the cached views (0: the training "
                                     "process itself).", kind="int", min=0, max=64)

    def check(self) -> None:
        if self.scenes is not None and not self.signed:
            raise ConfigError("scenes", self.scenes, "is read only with signed")
        if self.signed and self.quantile is not None:
            raise ConfigError("quantile", self.quantile, "does not combine with signed: the signed ratio is "
                              "learnt with the paper's loss")


_PAIR_COLUMNS = ["sample_id", "identity", "image", "next_image", "ratio", "trial_distance", "needed_distance",
                 "label", "trial_direction"]
_VIEW_CACHE_VERSION = 2
#: the weight of the axis output's cross-entropy beside the signed ratio's loss (--signed)
AXIS_LOSS_WEIGHT = 0.25


def _decode_views(data_dir: str, size: int, new) -> dict:
    """Decode every trial pair of ``data_dir`` at ``size``: each scene's x_t once into the array
    ``scenes``, each row's x_t+1 into ``x_next`` (both from ``new(name, shape, dtype)``); return
    the rows' numbers."""
    import cv2

    def small(cell):
        if not isinstance(cell, dict) or cell.get("bytes") is None:
            raise TrainError(f"{data_dir}: sample {row['sample_id']} has a ratio and no view to learn it from")
        rgb = imageio.decode_rgb(cell["bytes"])
        return rgb if rgb.shape[0] == size else cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)

    meta, scene_index, first_rows = [], {}, []
    for row in formats.iter_rows(data_dir, ["sample_id", "ratio"]):
        if row["ratio"] is not None:
            first_rows.append(row["sample_id"])
    if not first_rows:
        raise TrainError(f"{data_dir} holds no trial pairs (only none scenes)")
    scenes = new("scenes", (len(set(first_rows)), size, size, 3), np.uint8)
    nexts = new("x_next", (len(first_rows), size, size, 3), np.uint8)
    # trial_direction came with schema version 2; before it every trial went along the label
    columns = _PAIR_COLUMNS if formats.read_manifest(data_dir).get("schema_version", 1) >= 2 else _PAIR_COLUMNS[:-1]
    k = 0
    for row in formats.iter_rows(data_dir, columns):
        if row["ratio"] is None:
            continue
        sid = row["sample_id"]
        if sid not in scene_index:
            scene_index[sid] = len(scene_index)
            scenes[scene_index[sid]] = small(row["image"])
        nexts[k] = small(row["next_image"])
        k += 1
        meta.append((scene_index[sid], row["identity"], row["ratio"], row["trial_distance"], row["needed_distance"],
                     row["label"], row.get("trial_direction", row["label"]), sid))
    scene_of, ident, ratio, trial, needed, label, direction, sample = zip(*meta)
    return {"scene_of": np.asarray(scene_of, np.int64), "identities": np.asarray(ident),
            "ratio": np.asarray(ratio, np.float32), "trial": np.asarray(trial, np.float32),
            "needed": np.asarray(needed, np.float32), "label": np.asarray(label, np.int64),
            "direction": np.asarray(direction, np.int64), "sample_id": np.asarray(sample, np.int64)}


def load_pairs(data_dir: str, size: int, cache: str | None = None) -> dict:
    """Every trial pair of a pairs folder with its views decoded and resized to ``size`` (uint8):
    ``scenes`` holds each scene's x_t once and ``scene_of`` gives a row's scene; ``x_next`` holds
    each row's x_t+1.

    With ``cache`` the arrays are written once into ``cache/mr-views-<pairs fingerprint>-<size>``
    and read memory-mapped, by this run and by later runs on the same pairs, so the views are
    decoded once and memory holds only the pages a batch touches.
    """
    manifest = formats.read_manifest(data_dir)
    if manifest.get("table") != "pairs":
        raise TrainError(f"{data_dir} holds table {manifest.get('table')!r}; train mr reads pairs")
    folder = None
    if cache is not None:
        folder = Path(cache) / f"mr-views-{folder_fingerprint(data_dir)[:20]}-{size}-v{_VIEW_CACHE_VERSION}"
    p = arrays_once(folder, lambda new: _decode_views(data_dir, size, new))
    check_pairs(p, data_dir if folder is None else f"{data_dir} (through the cache {folder})")
    return p


def check_pairs(p: dict, where: str) -> None:
    """Refuse, in one line, pairs whose numbers a model cannot learn from: a ratio outside (0, 1], a
    trial or needed distance that is not a positive finite number, a scene index that names no view."""
    rows = len(p["ratio"])
    if any(len(p[k]) != rows for k in ("scene_of", "identities", "trial", "needed", "label", "direction", "x_next")):
        raise TrainError(f"{where}: its arrays disagree on the number of pairs")
    check_learned(where, "ratio", p["ratio"], "a number in (0, 1]", lambda v: np.isfinite(v) & (v > 0) & (v <= 1))
    for name in ("trial", "needed"):
        check_learned(where, f"{name} distance", p[name], "a positive finite number", lambda v: np.isfinite(v) & (v > 0))
    check_learned(where, "scene index", p["scene_of"], f"one of its {len(p['scenes'])} views",
                  lambda v: (v >= 0) & (v < len(p["scenes"])))


def back_distances(cfg: "MrConfig", p: dict) -> np.ndarray:
    """The needed move back the other way along each pair's trial axis, from the scenes the pairs were
    rendered from (``cfg.scenes``, or the folder the pairs' manifest names, whose fingerprint is checked
    against the one render recorded), joined on ``sample_id``."""
    config = formats.read_manifest(cfg.data)["config"]
    scenes = cfg.scenes or config.get("scenes")
    if not scenes:
        raise TrainError(f"{cfg.data} names no scenes folder; give --scenes, the folder it was rendered from")
    recorded = (config.get("inputs") or {}).get("scenes_sha256")
    try:
        found = folder_fingerprint(scenes)
    except (OSError, OccgenError) as e:
        raise TrainError(f"--signed reads each scene's needed moves from {scenes}, the scenes {cfg.data} was rendered "
                         f"from, and cannot: {e}; give --scenes") from None
    if recorded and found != recorded:
        raise TrainError(f"{scenes} is not the scenes folder {cfg.data} was rendered from (its fingerprint differs "
                         "from the one render recorded); give --scenes, the folder it was rendered from")
    move_set = moves.of_config(config)
    wanted = set(p["sample_id"].tolist())
    distances = {}
    for row in formats.iter_rows(scenes, ["sample_id", "needed_distances"]):
        if row["sample_id"] in wanted:
            distances[row["sample_id"]] = row["needed_distances"]
    missing = wanted - distances.keys()
    if missing:
        raise TrainError(f"{scenes} lacks {len(missing)} of the scenes of {cfg.data} (sample {min(missing)}, say)")
    back = move_set.opposite_labels[p["direction"]]
    out = np.empty(len(back), np.float32)
    for i, (sid, k) in enumerate(zip(p["sample_id"].tolist(), back.tolist())):
        d = distances[sid]
        if d is None:
            raise TrainError(f"{scenes}: scene {sid} has no needed_distances (a folder older than schema version 2); "
                             "compose it again")
        out[i] = d[k - 1] if k > 0 else np.nan
    return out


def trial_targets(trial, forward, back, label, direction, opposite) -> tuple[np.ndarray, np.ndarray]:
    """What a signed MR learns from each trial pair: the signed ratio and whether the trial's axis
    does not clear.

    ``trial`` is the trial move, ``forward`` the needed move along it and ``back`` the needed move
    the other way along its axis (both from the scene's pose), ``label`` the scene's way out and
    ``direction`` the trial's; ``opposite`` gives each label's opposite (``MoveSet.opposite_labels``).
    From where the trial left the camera, going on costs ``forward - trial`` more and going back
    ``trial + back``: the signed ratio is ``min(1, trial / forward)`` when going on is no longer,
    else ``-min(1, trial / back)`` (a robot then moves ``trial / ratio`` from where it started:
    back past it).  The axis does not clear when the way out is on neither side of it."""
    trial, forward, back = (np.asarray(v, np.float64) for v in (trial, forward, back))
    label, direction = np.asarray(label, np.int64), np.asarray(direction, np.int64)
    goes_back = trial + back < np.maximum(forward - trial, 0.0)
    signed = np.where(goes_back, -np.minimum(1.0, trial / back), np.minimum(1.0, trial / forward))
    off_axis = (label != direction) & (label != np.asarray(opposite)[direction])
    return signed.astype(np.float32), off_axis.astype(np.float32)


class _PairBatches:
    """The uint8 views and ratios of a batch of rows: a map-style dataset indexed by a whole
    batch's rows, so a DataLoader's workers can gather batches from the memory-mapped views."""

    def __init__(self, p: dict, target: str = "ratio"):
        self.p, self.target = p, target

    def __getitem__(self, rows: np.ndarray):
        torch = torch_or_error()
        order = np.argsort(rows, kind="stable")  # memory-mapped reads in file order
        a = np.empty((len(rows),) + self.p["scenes"].shape[1:], np.uint8)
        c = np.empty_like(a)
        a[order] = self.p["scenes"][self.p["scene_of"][rows[order]]]
        c[order] = self.p["x_next"][rows[order]]
        return torch.from_numpy(a), torch.from_numpy(c), torch.from_numpy(self.p[self.target][rows])


class _EpochOrder:
    """The batches of one epoch: ``rows`` in an order drawn from ``gen`` at the epoch's start."""

    def __init__(self, rows: np.ndarray, batch_size: int, gen):
        self.rows, self.batch_size, self.gen = rows, batch_size, gen

    def __len__(self) -> int:
        return math.ceil(len(self.rows) / self.batch_size)

    def __iter__(self):
        for b in shuffled_batches(len(self.rows), self.batch_size, self.gen):
            yield self.rows[b.numpy()]


def _predict_mr(model, p: dict, rows: np.ndarray, placement=None, batch_size: int = 256) -> np.ndarray:
    """The model's ratio for ``rows`` of pairs ``p``, in float32 on ``placement``'s device."""
    torch = torch_or_error()
    device = placement.device if placement else "cpu"
    out = []
    with torch.no_grad():
        for i in range(0, len(rows), batch_size):
            r = rows[i:i + batch_size]
            a = torch.from_numpy(np.asarray(p["scenes"][p["scene_of"][r]])).to(device)
            c = torch.from_numpy(np.asarray(p["x_next"][r])).to(device)
            out.append(model.predict(a, c).float().cpu().numpy())
    return np.concatenate(out) if out else np.zeros(0, np.float32)


def mr_figures(pred: np.ndarray, ratio: np.ndarray, trial: np.ndarray, needed: np.ndarray) -> dict:
    """Validation MAE of the ratio, the median relative error of the implied total move, and the
    share of the pairs on which that move would stop short of the needed distance."""
    total = trial / np.maximum(pred, 1e-3)
    rel = np.abs(total - needed) / needed
    return {"val_mae": float(np.abs(pred - ratio).mean()), "median_move_error": float(np.median(rel)),
            "val_stops_short": float((total < needed).mean()) if len(total) else None}


def signed_figures(pred: np.ndarray, p: dict, rows: np.ndarray) -> dict:
    """A signed MR's validation figures on ``rows``: the signed ratio's MAE, how often its sign is
    right (and, of the pairs whose way out is back, how often it says so), the axis output's
    accuracy and recall (at probability 0.5), and :func:`mr_figures` on the pairs whose sign it gets
    right, each along its own side."""
    pred = np.asarray(pred, np.float64).reshape(len(rows), 2)
    signed, off = p["signed"][rows], p["off_axis"][rows] > 0.5
    right = np.sign(pred[:, 0]) == np.sign(signed)
    back = signed < 0
    said_off = pred[:, 1] > 0.5
    needed = np.where(back, p["back"][rows], p["needed"][rows])
    along = mr_figures(np.abs(pred[right, 0]), np.abs(signed[right]), p["trial"][rows][right], needed[right])

    return {"val_mae": float(np.abs(pred[:, 0] - signed).mean()) if len(rows) else None,
            "sign_right": share_of(right), "back_pairs": int(back.sum()), "back_found": share_of(pred[back, 0] < 0),
            "back_false": share_of(pred[~back, 0] < 0), "off_axis_pairs": int(off.sum()),
            "axis_right": share_of(said_off == off), "off_axis_found": share_of(said_off[off]),
            "off_axis_false": share_of(said_off[~off]),
            "median_move_error": along["median_move_error"], "val_stops_short": along["val_stops_short"]}


def train_mr(cfg: MrConfig, out_path: str, progress: Progress | None = None) -> dict:
    """Train the movement regressor on the trial pairs of ``cfg.data``; write checkpoint and metrics."""
    with cpu_threads(cfg.threads) as threads:
        return _train_mr(cfg, out_path, progress, threads)


def _train_mr(cfg: MrConfig, out_path: str, progress: Progress | None, threads: int) -> dict:
    storage.local_only(out_path, "a checkpoint is written to a local disk only")
    torch = torch_or_error()
    started = time.perf_counter()
    placement = resolve(cfg.device, cfg.precision)

    check_apart(cache_dir(cfg.cache, out_path), [cfg.data])  # the cache is written, the input never
    p = load_pairs(cfg.data, cfg.size, cache_dir(cfg.cache, out_path))
    loaded = time.perf_counter() - started
    move_set = moves.of_config(formats.read_manifest(cfg.data)["config"])
    if cfg.signed:
        back = back_distances(cfg, p)
        check_learned(cfg.data, "needed move back along the trial's axis", back, "a positive finite number",
                      lambda v: np.isfinite(v) & (v > 0))
        signed, off_axis = trial_targets(p["trial"], p["needed"], back, p["label"], p["direction"],
                                         move_set.opposite_labels)
        p = {**p, "back": back, "signed": signed, "off_axis": off_axis, "target": np.stack([signed, off_axis], 1)}
    val_ids = split_identities(p["identities"], cfg.val_fraction, cfg.seed)
    val = np.isin(p["identities"], sorted(val_ids))
    train = ~val
    held: set = set()
    if cfg.val_objects > 0:  # as train apdc's: validation on objects it has not seen, as eval's probes
        val, train, held = hold_objects_out(cfg.data, p["sample_id"], val, train, cfg.val_fraction, cfg.val_objects,
                                            cfg.seed, unit="pairs")
    tr = np.flatnonzero(train)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    from ..models.networks import MovementRegressor

    try:
        model = MovementRegressor(size=cfg.size, width=cfg.width, backbone=cfg.backbone, signed=cfg.signed)
    except InputError as e:
        raise TrainError(str(e)) from None
    device = placement.torch_device()
    model = model.to(device)
    # oneDNN's and cuDNN's convolutions are fastest on NHWC, in float32 too (a quarter faster here)
    model = model.to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, **fused_update(placement))
    steps = cfg.epochs * math.ceil(len(tr) / cfg.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=max(1, steps))
    loader = torch.utils.data.DataLoader(_PairBatches(p, "target" if cfg.signed else "ratio"),
                                         sampler=_EpochOrder(tr, cfg.batch_size, gen), batch_size=None, num_workers=cfg.loader_workers,
                                         pin_memory=placement.kind == "cuda",
                                         persistent_workers=cfg.loader_workers > 0,
                                         # its own seed source: drawing from the global one would move dropout's
                                         generator=torch.Generator().manual_seed(cfg.seed))
    bar = plan(progress, steps, "step", f"mr on {Path(str(cfg.data).rstrip('/')).name or cfg.data}")

    def step(batch):
        a, c, ratio = (t.to(device, non_blocking=True) for t in batch)
        if cfg.mirror:  # a mirrored pair needs the same ratio
            flip = (torch.rand(len(a), generator=gen) < 0.5).to(device)
            a = torch.where(flip[:, None, None, None], a.flip(2), a)
            c = torch.where(flip[:, None, None, None], c.flip(2), c)
        x = model.inputs(a, c).contiguous(memory_format=torch.channels_last)
        if cfg.signed:  # the signed ratio with the paper's loss, and whether the trial's axis clears
            out = model.logits(x).float()
            return (torch.nn.functional.smooth_l1_loss(torch.tanh(out[:, 0]), ratio[:, 0], beta=0.05)
                    + AXIS_LOSS_WEIGHT * torch.nn.functional.binary_cross_entropy_with_logits(out[:, 1], ratio[:, 1]))
        pred = model(x).float()
        if cfg.quantile is None:  # the paper's: symmetric about the true ratio
            return torch.nn.functional.smooth_l1_loss(pred, ratio, beta=0.05)
        miss = ratio - pred  # the pinball loss of the quantile: over-predicting the ratio (stopping short) costs more below 0.5
        return torch.maximum(cfg.quantile * miss, (cfg.quantile - 1) * miss).mean()

    losses = fit(model, opt, step, lambda: loader, cfg.epochs, placement, bar, sched)
    v = np.flatnonzero(val)
    pred = _predict_mr(model.to(memory_format=torch.contiguous_format), p, v, placement)
    extra = {}
    if cfg.signed:
        figures = signed_figures(pred, p, v)
        extra["trial_rule"] = figures["trial_rule"] = fit_trial_rule(
            pred, p["signed"][v], p["off_axis"][v], held_out="people and objects" if held else "people")
        constant = signed_figures(np.tile([p["signed"][tr].mean(), p["off_axis"][tr].mean()], (len(v), 1)), p, v)
    else:
        figures = mr_figures(pred, p["ratio"][v], p["trial"][v], p["needed"][v])
        constant = mr_figures(np.full(len(v), p["ratio"][tr].mean(), np.float32), p["ratio"][v], p["trial"][v],
                              p["needed"][v])
    metrics = {**figures,
               "constant": constant,
               "train_size": int(len(tr)), "val_size": int(len(v)),
               "val_identities": sorted(val_ids), "train_identities": sorted(set(p["identities"][tr])),
               "val_objects": sorted(held), "val_objects_fraction": cfg.val_objects,
               "loss_per_epoch": [round(x, 5) for x in losses], "device": placement.kind,
               "precision": placement.precision, "threads": threads, "cpu": cpu_capability(),
               "load_seconds": round(loaded, 2),
               "seconds": round(time.perf_counter() - started, 2)}
    metrics["samples_per_second"] = round(cfg.epochs * len(tr) / metrics["seconds"], 1)
    save_checkpoint(out_path, "mr", model.cpu(), cfg.to_dict(), metrics, move_set.names,
                    inputs=data_fingerprint(cfg.data), **extra)
    write_metrics(out_path, "mr", metrics)
    return metrics
