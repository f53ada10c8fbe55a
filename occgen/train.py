"""``train apdc`` and ``train mr``: fit the direction classifier and the movement regressor.

Both hold people out: the validation identities are drawn from the sorted identities with the
run's seed, and no person is on both sides.  Every random choice (the split, initial weights,
batch order, dropout) comes from the seed, so a run reproduces on the same kind of machine.  Both
run where ``--device`` says, in ``--precision`` (bf16 mixed precision by default where the device
computes it natively, else float32).

A checkpoint (:mod:`occgen.checkpoints`) records the config, the class names (the move set of the
training data, :mod:`occgen.moves`), the weights and the validation metrics.
"""

from __future__ import annotations

import os
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from . import embed as embedding, imageio, moves, scene, storage, formats
from .config import Config, seed_setting, setting
from .device import cpu_capability, cpu_threads, device_setting, precision_setting, resolve, threads_setting
from .errors import InputError, OccgenError
from .checkpoints import (CheckpointError, apdc_model, data_fingerprint, is_current, load_apdc,  # noqa: F401
                          load_checkpoint, load_mr, save_checkpoint)
from .output import check_apart
from .progress import Progress, plan
from .stage import folder_fingerprint

if TYPE_CHECKING:
    from .models import APDC, MovementRegressor

#: the compose settings that make a scene's occluders: what the evaluation's probes copy
OCCLUDER_SETTINGS = scene.SETTINGS + ("occlusion",)


def scene_distribution(pairs_dir: str) -> dict | None:
    """The occluder settings of the compose run behind a pairs folder (from the pairs manifest's
    scenes folder), or None when that folder is no longer there to say."""
    try:
        scenes = formats.read_manifest(pairs_dir)["config"].get("scenes")
        config = formats.read_manifest(scenes)["config"] if scenes else None
    except (storage.StoreError, TypeError, KeyError):
        return None
    config = dict(config or {})
    for k in scene.LEGACY:  # scenes composed before the choice existed
        config[k] = scene.recorded(config, k)
    if not all(k in config for k in OCCLUDER_SETTINGS):
        return None
    return {k: config[k] for k in OCCLUDER_SETTINGS}


class TrainError(OccgenError, ValueError):
    """The training data cannot give a meaningful run."""


def split_identities(identities, val_fraction: float, seed: int) -> set[str]:
    """The validation identities: a seeded draw of ``val_fraction`` of the distinct people."""
    people = sorted(set(identities))
    if len(people) < 2:
        raise TrainError(f"validation is held out by identity, and the data has only {len(people)} person")
    n_val = min(len(people) - 1, max(1, round(val_fraction * len(people))))
    order = np.random.default_rng([seed, 7]).permutation(len(people))
    return {people[i] for i in order[:n_val]}


def _torch():
    try:
        import torch
    except ImportError:
        raise ImportError("training needs PyTorch: pip install 'occgen[train]'") from None
    return torch


def _batches(n: int, batch_size: int, gen) -> list:
    torch = _torch()
    perm = torch.randperm(n, generator=gen)
    return [perm[i:i + batch_size] for i in range(0, n, batch_size)]


def _fused(placement) -> dict:
    """The optimizer's one-kernel update in mixed precision (a train mr step 12% faster here); fp32
    keeps PyTorch's default update, whose weights earlier versions gave bit for bit."""
    return {"fused": True} if placement.precision != "fp32" else {}


def _fit(model, opt, step, batches, epochs: int, placement, bar, sched=None) -> list[float]:
    """Train for ``epochs``: ``step(batch)`` returns the batch's loss (run under ``placement``'s
    autocast); return the mean loss per epoch.  ``bar`` (a task of :mod:`occgen.progress`)
    advances a step at a time and notes the running loss."""
    losses = []
    for epoch in range(epochs):
        model.train()
        total, count = 0.0, 0
        for b in batches():
            with placement.autocast():
                loss = step(b).float()
            n = len(b[0]) if isinstance(b, (tuple, list)) else len(b)
            opt.zero_grad()
            loss.backward()
            opt.step()
            if sched is not None:
                sched.step()
            total += float(loss.detach()) * n
            count += n
            bar.advance(1)
            bar.note(epoch=epoch + 1, loss=f"{total / count:.4f}")
        losses.append(total / count)
    bar.close()
    model.eval()
    return losses


# --------------------------------------------------------------------------------------- APDC

@dataclass(frozen=True)
class ApdcConfig(Config):
    takes_urls = frozenset({"data", "features"})
    data: str = setting(help="The pairs folder.", kind="path", metavar="DIR", option="--pairs", aliases=("--data",))
    features: str = setting(help="Its features folder, made by occgen embed.", kind="path", metavar="DIR")
    hidden: int = setting(256, "Width of the hidden layer.", kind="int", min=1, max=65536)
    epochs: int = setting(30, "Passes over the training set.", kind="int", min=1, max=100_000)
    batch_size: int = setting(64, "Samples per optimisation step.", kind="int", min=1, max=65536)
    lr: float = setting(1e-3, "Adam learning rate.", kind="float", min=0, max=10, min_open=True)
    weight_decay: float = setting(0.0, "Adam weight decay.", kind="float", min=0, max=10)
    val_fraction: float = setting(0.25, "Share of identities held out for validation.", kind="float", min=0, max=1,
                                  min_open=True, max_open=True)
    mirror: bool = setting(True, "Train on the mirrored features too, with left and right swapped.", kind="bool")
    seed: int = seed_setting("Seed of the split, the initialisation and the batches.")
    device: str = device_setting("training")
    precision: str = precision_setting("training")
    threads: int = threads_setting("training")
    cache: str | None = setting(None, "Folder for the feature maps as arrays (read memory-mapped, and reused by "
                                      "later runs on the same features); default: .cache in the --out folder.",
                                kind="path", metavar="DIR")


def _remove_arrays(folder: Path, quiet: bool = False) -> None:
    """Remove a cache folder of arrays that :func:`_arrays_once` made: its ``.npy`` files and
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


def _arrays_once(folder: Path | None, build: Callable) -> dict:
    """The arrays ``build(new)`` makes: ``new(name, shape, dtype)`` gives it a writable array to
    fill, and it returns smaller arrays to keep beside them.  With ``folder`` they are made once,
    as ``.npy`` files (under a temporary name, renamed when whole), and read back memory-mapped by
    this run and later ones; without, they are made in memory."""
    import os

    made: dict = {}
    if folder is None:
        def in_memory(name, shape, dtype):
            made[name] = np.zeros(shape, dtype)
            return made[name]
        kept = build(in_memory)
        return {**made, **kept}
    if not (folder / "meta.npz").is_file():
        tmp = Path(f"{folder}.tmp-{os.getpid()}")
        _remove_arrays(tmp)
        tmp.mkdir(parents=True)

        def on_disk(name, shape, dtype):
            made[name] = np.lib.format.open_memmap(tmp / f"{name}.npy", mode="w+", dtype=dtype, shape=shape)
            return made[name]

        try:
            kept = build(on_disk)
            for a in made.values():
                a.flush()
            np.savez(tmp / "meta.npz", **kept)
            _remove_arrays(folder)  # an incomplete cache of an earlier run
            os.replace(tmp, folder)
        except BaseException:
            _remove_arrays(tmp, quiet=True)
            raise
    with np.load(folder / "meta.npz") as meta:
        out = {k: meta[k] for k in meta.files}
    for path in sorted(folder.glob("*.npy")):
        out[path.stem] = np.load(path, mmap_mode="r")
    return out


def _cache_dir(cache: str | None, out_path: str) -> str:
    """Where a training keeps its arrays: ``cache``, by default ``.cache`` beside the checkpoint."""
    return cache or str(Path(out_path).parent / ".cache")


def load_features(features_dir: str, data_dir: str | None = None, cache: str | None = None) -> dict:
    """The features table as arrays: maps (N, C*H*W) as stored (float16 or float32), embeddings,
    labels, identities, sample ids; the mirrored maps and embeddings, or None.

    With ``cache`` the maps are written once into ``cache/apdc-maps-<features fingerprint>`` and
    read memory-mapped, by this run and by later ones on the same features: memory holds the
    pages a batch touches, not every map.
    """
    info = embedding.feature_info(features_dir)
    table = formats.read_table(features_dir, ["sample_id", "identity", "label", "embedding", "mirror_embedding"])
    if table.num_rows == 0:
        raise TrainError(f"{features_dir} holds no rows")
    if data_dir is not None:
        made_from = info.get("data_sha256")
        if isinstance(made_from, str) and made_from != folder_fingerprint(data_dir):
            raise TrainError(f"{features_dir} was embedded from another pairs folder than {data_dir} "
                             "(its manifest records the pairs it came from); embed this pairs folder, "
                             "or pass the pairs folder it was made from")
        data_ids = set(formats.read_table(data_dir, ["sample_id"]).column("sample_id").to_pylist())
        missing = set(table.column("sample_id").to_pylist()) - data_ids
        if missing:
            raise TrainError(f"{features_dir} has {len(missing)} sample ids that {data_dir} does not "
                             f"(e.g. {sorted(missing)[:3]}): the features were made from other data")

    def small(name):
        col = table.column(name)
        if col.null_count:
            return None
        return np.asarray(col.combine_chunks().flatten().to_numpy(zero_copy_only=False), np.float32).reshape(table.num_rows, -1)

    maps = _map_arrays(features_dir, table.num_rows, cache)
    return {"info": info, "maps": maps["feature_map"], "embeddings": small("embedding"),
            "mirror_maps": maps.get("mirror_feature_map"), "mirror_embeddings": small("mirror_embedding"),
            "labels": np.asarray(table.column("label").to_numpy(), np.int64),
            "identities": np.asarray(table.column("identity").to_pylist()),
            "sample_ids": np.asarray(table.column("sample_id").to_numpy())}


_MAPS = ("feature_map", "mirror_feature_map")


def _map_arrays(features_dir: str, rows: int, cache: str | None) -> dict:
    """The map columns as (rows, C*H*W) arrays in their stored dtype, read shard by shard (a
    column of nulls is left out); in memory, or memory-mapped from ``cache``."""

    def build(new) -> dict:
        arrays, start = {}, 0
        for e in formats.shard_entries(features_dir):
            for batch in formats.open_shard(e["path"], e["sha256"]).iter_batches(batch_size=1024, columns=list(_MAPS)):
                for name in _MAPS:
                    col = batch.column(name)
                    if col.null_count:  # no mirrored maps (embed --no-mirror)
                        continue
                    values = col.flatten().to_numpy(zero_copy_only=False).reshape(len(batch), -1)
                    if name not in arrays:
                        arrays[name] = new(name, (rows, values.shape[1]), values.dtype)
                    arrays[name][start:start + len(batch)] = values
                start += len(batch)
        return {}

    folder = Path(cache) / f"apdc-maps-{folder_fingerprint(features_dir)[:20]}" if cache is not None else None
    return _arrays_once(folder, build)


class _Samples:
    """Training samples that are rows of one or more (memory-mapped) arrays: ``parts`` is a list
    of (array, row indices); read a batch at a time, as float32."""

    def __init__(self, parts: list[tuple[np.ndarray, np.ndarray]]):
        self.parts = [(a, np.asarray(r, np.int64)) for a, r in parts]
        self.starts = np.cumsum([0] + [len(r) for _, r in self.parts])

    def __len__(self) -> int:
        return int(self.starts[-1])

    @property
    def width(self) -> int:
        return int(self.parts[0][0].shape[1])

    def take(self, idx: np.ndarray) -> np.ndarray:
        idx = np.asarray(idx, np.int64)
        out = np.empty((len(idx), self.width), np.float32)
        part = np.searchsorted(self.starts, idx, side="right") - 1
        for k, (array, rows) in enumerate(self.parts):
            mine = np.flatnonzero(part == k)
            if len(mine):
                src = rows[idx[mine] - self.starts[k]]
                order = np.argsort(src, kind="stable")  # memory-mapped reads in file order
                out[mine[order]] = array[src[order]]
        return out

    def chunks(self, size: int = 4096):
        for start in range(0, len(self), size):
            yield self.take(np.arange(start, min(len(self), start + size)))

    def moments(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean and (unbiased) standard deviation of every column, in one pass over the samples,
        accumulated in float64 (whose 53 bits keep the sum of squares exact enough for inputs of
        this size)."""
        total = np.zeros(self.width, np.float64)
        squares = np.zeros(self.width, np.float64)
        for x in self.chunks():
            x = x.astype(np.float64)
            total += x.sum(0)
            squares += (x * x).sum(0)
        n = len(self)
        mean = total / n
        var = np.maximum(squares - n * mean * mean, 0.0) / max(1, n - 1)
        return mean.astype(np.float32), np.sqrt(var).astype(np.float32)


def _fit_classifier(x: _Samples, y, val_x: _Samples, val_y, cfg: ApdcConfig, desc: str, progress: Progress | None,
                    placement, classes: int) -> tuple[APDC, dict]:
    torch = _torch()
    gen = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    device = placement.torch_device()
    from .models import APDC

    model = APDC(x.width, cfg.hidden, classes=classes)
    mean, std = x.moments()
    model.set_normalisation(torch.from_numpy(mean), torch.from_numpy(std))
    model, yt = model.to(device), torch.from_numpy(y).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, **_fused(placement))
    bar = plan(progress, cfg.epochs * math.ceil(len(x) / cfg.batch_size), "step", desc)

    def step(b):
        rows = b.numpy()
        batch = torch.from_numpy(x.take(rows)).to(device, non_blocking=True)
        return torch.nn.functional.cross_entropy(model(batch).float(), yt[b.to(device)])

    losses = _fit(model, opt, step, lambda: _batches(len(x), cfg.batch_size, gen), cfg.epochs, placement, bar)
    model = model.cpu()
    with torch.no_grad():
        logp = np.concatenate([torch.log_softmax(model(torch.from_numpy(v)).float(), 1).numpy() for v in val_x.chunks()])
    pred = logp.argmax(1)
    confusion = np.zeros((classes, classes), np.int64)
    np.add.at(confusion, (val_y, pred), 1)
    return model, {"val_accuracy": float((pred == val_y).mean()), "confusion": confusion.tolist(),
                   "loss_per_epoch": [round(v, 5) for v in losses], "val_log_none": logp[:, 0]}


#: the share of the APDC's occluded validation scenes on which the closed loop would still move again
LOOP_KEEP_RATE = 0.95


def fit_loop_rule(log_none: np.ndarray, labels: np.ndarray, rate: float = LOOP_KEEP_RATE) -> dict:
    """The closed loop's stopping rule, fitted on the APDC's validation scenes only (``log_none``:
    the APDC's log-probability of none on each, natural log; in logs, since a confident softmax
    saturates to 0 and 1 in float32).

    After the full method's moves, the camera moves again only when the APDC picks a direction
    *and* its log-probability of none is below ``log_threshold``: the ``rate`` quantile of it over
    the occluded validation scenes (so the APDC must be as sure of an occlusion as it is on
    ``rate`` of the occluded scenes it was validated on; at most log 0.5).  And such a further move
    is kept only when the APDC's probability of none rises after it; otherwise the camera goes back
    to where it was and stops.  ``false_move_rate`` is the share of the clear validation scenes
    from which the rule would move, ``miss_rate`` that of the occluded ones at which it would stop."""
    log_none, labels = np.asarray(log_none, np.float64), np.asarray(labels)
    clear, occluded = log_none[labels == 0], log_none[labels != 0]
    half = float(np.log(0.5))
    threshold = min(half, float(np.quantile(occluded, rate))) if len(occluded) else half
    return {"rule": "after the full method's moves, move again only when the APDC picks a direction and its "
                    "log-probability of none is below log_threshold; keep such a move only when that probability "
                    "rises after it, else go back and stop",
            "log_threshold": threshold, "keep_rate": rate, "accept_only_if_none_rises": True,
            "false_move_rate": float((clear < threshold).mean()) if len(clear) else None,
            "miss_rate": float((occluded >= threshold).mean()) if len(occluded) else None,
            "val_clear_scenes": int(len(clear)), "val_occluded_scenes": int(len(occluded)),
            "fitted_on": "the APDC's validation scenes (people held out of its training)"}


#: scenes the verification threshold is chosen on, at most (a seeded draw beyond it)
THRESHOLD_SCENES = 2000


def fit_verification_threshold(embeddings: np.ndarray, identities: np.ndarray, labels: np.ndarray,
                               seed: int = 0) -> dict:
    """One verification threshold, chosen once on the APDC's training scenes, as a deployed robot
    uses one (``occgen eval --threshold train``).

    Every two of the scenes whose view is clear (label none; all the scenes when fewer than 20 are,
    or they show fewer than two people) make a pair, matched when they show the same person.  The
    threshold on the squared distance of the unit embeddings is the one with the highest balanced
    accuracy over those pairs (matched and mismatched pairs weigh the same, since mismatched ones
    far outnumber them)."""
    from .evaluation.verification import best_threshold

    emb = np.asarray(embeddings, np.float64)
    emb = emb / np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
    identities, labels = np.asarray(identities), np.asarray(labels)
    clear = labels == 0
    on = "the clear views (label none) of the APDC's training scenes"
    if clear.sum() < 20 or len(set(identities[clear])) < 2:
        clear, on = np.ones(len(labels), bool), "the APDC's training scenes (too few clear views to choose on)"
    rows = np.flatnonzero(clear)
    if len(rows) > THRESHOLD_SCENES:
        rows = np.sort(np.random.default_rng([seed, 11]).choice(rows, THRESHOLD_SCENES, replace=False))
    if len(set(identities[rows])) < 2:
        return {"value": None, "on": on, "why": "the training scenes show one person: no mismatched pair"}
    i, j = np.triu_indices(len(rows), 1)
    chosen = emb[rows]  # unit vectors: |a - b|^2 = 2 - 2 a.b, from one Gram matrix, not a row per pair
    dist = np.maximum(2.0 - 2.0 * (chosen @ chosen.T)[i, j], 0.0)
    same = identities[rows[i]] == identities[rows[j]]
    value = best_threshold(dist, same)
    accept = dist < value
    return {"value": value, "on": on, "scenes": int(len(rows)), "matched_pairs": int(same.sum()),
            "mismatched_pairs": int((~same).sum()), "true_accept_rate": float(accept[same].mean()),
            "true_reject_rate": float((~accept[~same]).mean()),
            "chosen_by": "the highest balanced accuracy over every two of those scenes"}


def train_apdc(cfg: ApdcConfig, out_path: str, progress: Progress | None = None) -> dict:
    """Train the APDC on the features of ``cfg.features``; write the checkpoint and its metrics."""
    with cpu_threads(cfg.threads) as threads:
        return _train_apdc(cfg, out_path, progress, threads)


def _train_apdc(cfg: ApdcConfig, out_path: str, progress: Progress | None, threads: int) -> dict:
    storage.local_only(out_path, "the checkpoint")
    started = time.perf_counter()
    placement = resolve(cfg.device, cfg.precision)

    check_apart(_cache_dir(cfg.cache, out_path), [cfg.data, cfg.features])  # the cache is written, the inputs never
    f = load_features(cfg.features, cfg.data, _cache_dir(cfg.cache, out_path))
    val_ids = split_identities(f["identities"], cfg.val_fraction, cfg.seed)
    val = np.isin(f["identities"], sorted(val_ids))
    train = ~val
    labels = f["labels"]
    move_set = moves.of_config(formats.read_manifest(cfg.data)["config"])
    if len(labels) and int(labels.max()) >= len(move_set):
        raise TrainError(f"{cfg.features} holds label {int(labels.max())}, which the {move_set.name} moves of "
                         f"{cfg.data} do not have")
    mirrored = move_set.mirror_labels[labels[train]]
    use_mirror = cfg.mirror and f["mirror_maps"] is not None
    results = {}
    rows, val_rows = np.flatnonzero(train), np.flatnonzero(val)
    for name, key in (("feature_map", "maps"), ("embedding", "embeddings")):
        x = _Samples([(f[key], rows)] + ([(f["mirror_" + key], rows)] if use_mirror else []))
        y = np.concatenate([labels[train], mirrored]) if use_mirror else labels[train]
        results[name] = _fit_classifier(x, y, _Samples([(f[key], val_rows)]), labels[val], cfg, f"apdc on {name}",
                                        progress, placement, len(move_set))
    model, m = results["feature_map"]
    loop_rule = fit_loop_rule(m.pop("val_log_none"), labels[val])
    threshold = fit_verification_threshold(f["embeddings"][train], f["identities"][train], labels[train], cfg.seed)
    results["embedding"][1].pop("val_log_none")
    counts = np.bincount(labels[train], minlength=len(move_set))
    majority = float((labels[val] == counts.argmax()).mean())
    info = f["info"]
    metrics = {
        "val_accuracy": m["val_accuracy"], "confusion": m["confusion"], "class_names": list(move_set.names),
        "moves": move_set.name,
        "constant_accuracy": majority,
        "embedding_head": {"val_accuracy": results["embedding"][1]["val_accuracy"],
                           "confusion": results["embedding"][1]["confusion"]},
        "train_size": int(train.sum()) * (2 if use_mirror else 1), "val_size": int(val.sum()),
        "train_scenes": int(train.sum()), "mirror": use_mirror,
        "val_identities": sorted(val_ids), "train_identities": sorted(set(f["identities"][train])),
        "feature_map": info["feature_map"], "map_shape": list(info["map_shape"]),
        "recognizer_id": info["recognizer_id"], "loss_per_epoch": m["loss_per_epoch"], "loop_rule": loop_rule,
        "verification_threshold": threshold, "device": placement.kind, "precision": placement.precision,
        "threads": threads, "cpu": cpu_capability(), "features_precision": info["precision"],
        "seconds": round(time.perf_counter() - started, 2),
    }
    metrics["samples_per_second"] = round(2 * cfg.epochs * metrics["train_size"] / metrics["seconds"], 1)
    save_checkpoint(out_path, "apdc", model, cfg.to_dict(), metrics, move_set.names,
                    inputs=data_fingerprint(cfg.data, cfg.features),
                    recognizer=info["recognizer"], recognizer_precision=info["precision"],
                    recognizer_options=info["recognizer_options"],
                    scene_distribution=scene_distribution(cfg.data),
                    recognizer_id=info["recognizer_id"], feature_map=info["feature_map"],
                    input_shape=list(info["map_shape"]), loop_rule=loop_rule, verification_threshold=threshold)
    _write_metrics(out_path, "apdc", metrics)
    return metrics


def _write_metrics(out_path: str, kind: str, metrics: dict) -> Path:
    path = Path(out_path).with_suffix(".metrics.json")  # apdc.pt -> apdc.metrics.json
    storage.write_whole(path, (json.dumps(metrics, indent=2) + "\n").encode())
    return path


# ----------------------------------------------------------------------------------------- MR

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
    return _arrays_once(folder, lambda new: _decode_views(data_dir, size, new))


class _PairBatches:
    """The uint8 views and ratios of a batch of rows: a map-style dataset indexed by a whole
    batch's rows, so a DataLoader's workers can gather batches from the memory-mapped views."""

    def __init__(self, p: dict):
        self.p = p

    def __getitem__(self, rows: np.ndarray):
        torch = _torch()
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
        for b in _batches(len(self.rows), self.batch_size, self.gen):
            yield self.rows[b.numpy()]


def _predict_mr(model, p: dict, rows: np.ndarray, placement=None, batch_size: int = 256) -> np.ndarray:
    """The model's ratio for ``rows`` of pairs ``p``, in float32 on ``placement``'s device."""
    torch = _torch()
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
    storage.local_only(out_path, "the checkpoint")
    torch = _torch()
    started = time.perf_counter()
    placement = resolve(cfg.device, cfg.precision)

    check_apart(_cache_dir(cfg.cache, out_path), [cfg.data])  # the cache is written, the input never
    p = load_pairs(cfg.data, cfg.size, _cache_dir(cfg.cache, out_path))
    loaded = time.perf_counter() - started
    val_ids = split_identities(p["identities"], cfg.val_fraction, cfg.seed)
    val = np.isin(p["identities"], sorted(val_ids))
    tr = np.flatnonzero(~val)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    from .models import MovementRegressor

    try:
        model = MovementRegressor(size=cfg.size, width=cfg.width, backbone=cfg.backbone)
    except InputError as e:
        raise TrainError(str(e)) from None
    device = placement.torch_device()
    model = model.to(device)
    # oneDNN's and cuDNN's convolutions are fastest on NHWC, in float32 too (a quarter faster here)
    model = model.to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, **_fused(placement))
    steps = cfg.epochs * math.ceil(len(tr) / cfg.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=max(1, steps))
    loader = torch.utils.data.DataLoader(_PairBatches(p), sampler=_EpochOrder(tr, cfg.batch_size, gen),
                                         batch_size=None, num_workers=cfg.loader_workers,
                                         pin_memory=placement.kind == "cuda",
                                         persistent_workers=cfg.loader_workers > 0,
                                         # its own seed source: drawing from the global one would move dropout's
                                         generator=torch.Generator().manual_seed(cfg.seed))
    bar = plan(progress, steps, "step", "mr")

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

    losses = _fit(model, opt, step, lambda: loader, cfg.epochs, placement, bar, sched)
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
    _write_metrics(out_path, "mr", metrics)
    return metrics
