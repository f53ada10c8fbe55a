"""``train mr``: the movement regressor, from the trial pairs' two views to the ratio of the
trial move to the needed one."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import formats, storage
from ..core import imageio
from ..core.config import Config, seed_setting, setting
from ..core.errors import InputError
from ..core.progress import Progress, plan
from ..formats import folder_fingerprint
from ..models.checkpoints import data_fingerprint, save_checkpoint
from ..models.device import cpu_capability, cpu_threads, device_setting, precision_setting, resolve, threads_setting
from ..runtime.output import check_apart
from ..sim import moves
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
    takes_urls = frozenset({"data"})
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
    mirror: bool = setting(True, "Mirror random pairs in training.", kind="bool")
    quantile: float | None = setting(None, "Train for the cost that matters: regress this quantile of the ratio "
                                           "(the pinball loss) instead of the paper's symmetric loss (the default). "
                                           "Stopping short costs the recognition, going too far only travel: below "
                                           "0.5 the MR errs towards going further (0.2: it stops short about a "
                                           "fifth as often as it would at the median).", kind="float", min=0, max=1,
                                 min_open=True, max_open=True)
    seed: int = seed_setting("Seed of the split, the initialisation and the batches.")
    device: str = device_setting("training")
    precision: str = precision_setting("training")
    threads: int = threads_setting("training")
    cache: str | None = setting(None, "Folder for the views decoded and resized once (uint8 arrays, read "
                                      "memory-mapped and reused by later runs on the same pairs); default: "
                                      ".cache in the --out folder.", kind="path", metavar="DIR")
    loader_workers: int = setting(0, "Processes that gather batches from the cached views (0: the training "
                                     "process itself).", kind="int", min=0, max=64)


_PAIR_COLUMNS = ["sample_id", "identity", "image", "next_image", "ratio", "trial_distance", "needed_distance",
                 "label"]
_VIEW_CACHE_VERSION = 1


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
    k = 0
    for row in formats.iter_rows(data_dir, _PAIR_COLUMNS):
        if row["ratio"] is None:
            continue
        sid = row["sample_id"]
        if sid not in scene_index:
            scene_index[sid] = len(scene_index)
            scenes[scene_index[sid]] = small(row["image"])
        nexts[k] = small(row["next_image"])
        k += 1
        meta.append((scene_index[sid], row["identity"], row["ratio"], row["trial_distance"], row["needed_distance"],
                     row["label"]))
    scene_of, ident, ratio, trial, needed, label = zip(*meta)
    return {"scene_of": np.asarray(scene_of, np.int64), "identities": np.asarray(ident),
            "ratio": np.asarray(ratio, np.float32), "trial": np.asarray(trial, np.float32),
            "needed": np.asarray(needed, np.float32), "label": np.asarray(label, np.int64)}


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
    if any(len(p[k]) != rows for k in ("scene_of", "identities", "trial", "needed", "label", "x_next")):
        raise TrainError(f"{where}: its arrays disagree on the number of pairs")
    check_learned(where, "ratio", p["ratio"], "a number in (0, 1]", lambda v: np.isfinite(v) & (v > 0) & (v <= 1))
    for name in ("trial", "needed"):
        check_learned(where, f"{name} distance", p[name], "a positive finite number", lambda v: np.isfinite(v) & (v > 0))
    check_learned(where, "scene index", p["scene_of"], f"one of its {len(p['scenes'])} views",
                  lambda v: (v >= 0) & (v < len(p["scenes"])))


class _PairBatches:
    """The uint8 views and ratios of a batch of rows: a map-style dataset indexed by a whole
    batch's rows, so a DataLoader's workers can gather batches from the memory-mapped views."""

    def __init__(self, p: dict):
        self.p = p

    def __getitem__(self, rows: np.ndarray):
        torch = torch_or_error()
        order = np.argsort(rows, kind="stable")  # memory-mapped reads in file order
        a = np.empty((len(rows),) + self.p["scenes"].shape[1:], np.uint8)
        c = np.empty_like(a)
        a[order] = self.p["scenes"][self.p["scene_of"][rows[order]]]
        c[order] = self.p["x_next"][rows[order]]
        return torch.from_numpy(a), torch.from_numpy(c), torch.from_numpy(self.p["ratio"][rows])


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
    val_ids = split_identities(p["identities"], cfg.val_fraction, cfg.seed)
    val = np.isin(p["identities"], sorted(val_ids))
    tr = np.flatnonzero(~val)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    from ..models.networks import MovementRegressor

    try:
        model = MovementRegressor(size=cfg.size, width=cfg.width, backbone=cfg.backbone)
    except InputError as e:
        raise TrainError(str(e)) from None
    device = placement.torch_device()
    model = model.to(device)
    # oneDNN's and cuDNN's convolutions are fastest on NHWC, in float32 too (a quarter faster here)
    model = model.to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, **fused_update(placement))
    steps = cfg.epochs * math.ceil(len(tr) / cfg.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=max(1, steps))
    loader = torch.utils.data.DataLoader(_PairBatches(p), sampler=_EpochOrder(tr, cfg.batch_size, gen),
                                         batch_size=None, num_workers=cfg.loader_workers,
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
        pred = model(x).float()
        if cfg.quantile is None:  # the paper's: symmetric about the true ratio
            return torch.nn.functional.smooth_l1_loss(pred, ratio, beta=0.05)
        miss = ratio - pred  # the pinball loss of the quantile: over-predicting the ratio (stopping short) costs more below 0.5
        return torch.maximum(cfg.quantile * miss, (cfg.quantile - 1) * miss).mean()

    losses = fit(model, opt, step, lambda: loader, cfg.epochs, placement, bar, sched)
    v = np.flatnonzero(val)
    pred = _predict_mr(model.to(memory_format=torch.contiguous_format), p, v, placement)
    figures = mr_figures(pred, p["ratio"][v], p["trial"][v], p["needed"][v])
    constant = np.full(len(v), p["ratio"][tr].mean(), np.float32)
    metrics = {**figures,
               "constant": mr_figures(constant, p["ratio"][v], p["trial"][v], p["needed"][v]),
               "train_size": int(len(tr)), "val_size": int(len(v)),
               "val_identities": sorted(val_ids), "train_identities": sorted(set(p["identities"][tr])),
               "loss_per_epoch": [round(x, 5) for x in losses], "device": placement.kind,
               "precision": placement.precision, "threads": threads, "cpu": cpu_capability(),
               "load_seconds": round(loaded, 2),
               "seconds": round(time.perf_counter() - started, 2)}
    metrics["samples_per_second"] = round(cfg.epochs * len(tr) / metrics["seconds"], 1)
    save_checkpoint(out_path, "mr", model.cpu(), cfg.to_dict(), metrics,
                    moves.of_config(formats.read_manifest(cfg.data)["config"]).names, inputs=data_fingerprint(cfg.data))
    write_metrics(out_path, "mr", metrics)
    return metrics
