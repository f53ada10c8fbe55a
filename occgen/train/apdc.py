"""``train apdc``: the direction classifier, a head on the frozen recognizer's feature maps."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .. import formats, storage
from ..core.config import Config, seed_setting, setting
from ..core.progress import Progress, plan
from ..core.splits import held_out
from ..formats import folder_fingerprint
from ..models.checkpoints import data_fingerprint, save_checkpoint
from ..models.device import cpu_capability, cpu_threads, device_setting, precision_setting, resolve, threads_setting
from ..models.policy import fit_loop_rule, fit_verification_threshold
from ..models.recognizers import feature_info
from ..runtime.output import check_apart
from ..sim import moves, scene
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

if TYPE_CHECKING:
    from ..models.networks import APDC

#: the scene spec's settings (:data:`occgen.sim.scene.SPEC`), what a checkpoint's scene distribution holds
OCCLUDER_SETTINGS = scene.SPEC


def scene_distribution(pairs_dir: str) -> dict | None:
    """The scene spec of the compose run behind a pairs folder (:func:`occgen.sim.scene.spec`: what
    the evaluation's probes copy), as the pairs manifest carries it; for pairs rendered before it
    carried the spec, from the manifest of the scenes folder it names, or None when that folder is
    no longer there to say."""
    try:
        config = formats.read_manifest(pairs_dir)["config"]
        if "scene" not in config:
            scenes = config.get("scenes")
            config = formats.read_manifest(scenes)["config"] if scenes else None
    except (storage.NotReadable, TypeError, KeyError):
        return None
    spec = scene.spec(config)  # in the order of OCCLUDER_SETTINGS
    return spec if len(spec) == len(OCCLUDER_SETTINGS) else None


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
    val_objects: float = setting(0.0, "Share of the objects held out for validation as well (0: none, the paper's "
                                      "split by people alone). Validation is then the held-out people's scenes "
                                      "whose objects are all held out, with their none scenes; training keeps the "
                                      "other people's scenes whose objects are all kept; scenes between are in "
                                      "neither. An object's mirrored and turned variants go with it.",
                                 kind="float", min=0, max=1, max_open=True)
    mirror: bool = setting(True, "Train on the mirrored features too, with left and right swapped.", kind="bool")
    seed: int = seed_setting("Seed of the split, the initialisation and the batches.")
    device: str = device_setting("training")
    precision: str = precision_setting("training")
    threads: int = threads_setting("training")
    cache: str | None = setting(None, "Folder for the feature maps as arrays (read memory-mapped, and reused by "
                                      "later runs on the same features); default: .cache in the --out folder.",
                                kind="path", metavar="DIR")


def load_features(features_dir: str, data_dir: str | None = None, cache: str | None = None) -> dict:
    """The features table as arrays: maps (N, C*H*W) as stored (float16 or float32), embeddings,
    labels, identities, sample ids; the mirrored maps and embeddings, or None.

    With ``cache`` the maps are written once into ``cache/apdc-maps-<features fingerprint>`` and
    read memory-mapped, by this run and by later ones on the same features: memory holds the
    pages a batch touches, not every map.
    """
    info = feature_info(features_dir)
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
    f = {"info": info, "maps": maps["feature_map"], "embeddings": small("embedding"),
         "mirror_maps": maps.get("mirror_feature_map"), "mirror_embeddings": small("mirror_embedding"),
         "labels": np.asarray(table.column("label").to_numpy(), np.int64),
         "identities": np.asarray(table.column("identity").to_pylist()),
         "sample_ids": np.asarray(table.column("sample_id").to_numpy())}
    where = features_dir if cache is None else f"{features_dir} (through the cache in {cache})"
    for name in ("maps", "embeddings", "mirror_maps", "mirror_embeddings"):
        if f[name] is not None:
            if len(f[name]) != table.num_rows:
                raise TrainError(f"{where}: its {name.replace('_', ' ')} are not one a row")
            check_learned(where, name.replace("_", " ")[:-1], f[name], "finite", np.isfinite)
    return f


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
    return arrays_once(folder, build)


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
    torch = torch_or_error()
    gen = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    device = placement.torch_device()
    from ..models.networks import APDC

    model = APDC(x.width, cfg.hidden, classes=classes)
    mean, std = x.moments()
    model.set_normalisation(torch.from_numpy(mean), torch.from_numpy(std))
    model, yt = model.to(device), torch.from_numpy(y).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, **fused_update(placement))
    bar = plan(progress, cfg.epochs * math.ceil(len(x) / cfg.batch_size), "step", desc)

    def step(b):
        rows = b.numpy()
        batch = torch.from_numpy(x.take(rows)).to(device, non_blocking=True)
        return torch.nn.functional.cross_entropy(model(batch).float(), yt[b.to(device)])

    losses = fit(model, opt, step, lambda: shuffled_batches(len(x), cfg.batch_size, gen), cfg.epochs, placement, bar)
    model = model.cpu()
    with torch.no_grad():
        logp = np.concatenate([torch.log_softmax(model(torch.from_numpy(v)).float(), 1).numpy() for v in val_x.chunks()])
    pred = logp.argmax(1)
    confusion = np.zeros((classes, classes), np.int64)
    np.add.at(confusion, (val_y, pred), 1)
    return model, {"val_accuracy": float((pred == val_y).mean()), "confusion": confusion.tolist(),
                   "loss_per_epoch": [round(v, 5) for v in losses], "val_log_none": logp[:, 0]}


def train_apdc(cfg: ApdcConfig, out_path: str, progress: Progress | None = None) -> dict:
    """Train the APDC on the features of ``cfg.features``; write the checkpoint and its metrics."""
    with cpu_threads(cfg.threads) as threads:
        return _train_apdc(cfg, out_path, progress, threads)


@dataclass
class _Data:
    """What the APDC learns from: the features (:func:`load_features`), the move set of the
    pairs, the people held out for validation, and the training rows with their mirrors."""

    features: dict
    move_set: object
    val_ids: set
    val_object_ids: set  # the objects held out (empty: split by people alone)
    train: np.ndarray  # a mask over the rows
    val: np.ndarray
    use_mirror: bool

    @property
    def labels(self) -> np.ndarray:
        return self.features["labels"]


def _data(cfg: ApdcConfig, out_path: str) -> _Data:
    check_apart(cache_dir(cfg.cache, out_path), [cfg.data, cfg.features])  # the cache is written, the inputs never
    f = load_features(cfg.features, cfg.data, cache_dir(cfg.cache, out_path))
    val_ids = split_identities(f["identities"], cfg.val_fraction, cfg.seed)
    val = np.isin(f["identities"], sorted(val_ids))
    train = ~val
    labels = f["labels"]
    move_set = moves.of_config(formats.read_manifest(cfg.data)["config"])
    if len(labels) and (int(labels.max()) >= len(move_set) or int(labels.min()) < 0):
        bad = int(labels.max()) if int(labels.max()) >= len(move_set) else int(labels.min())
        raise TrainError(f"{cfg.features} holds label {bad}, which the {move_set.name} moves of "
                         f"{cfg.data} do not have")
    held: set = set()
    if cfg.val_objects > 0:  # none scenes have no object: they stay in validation
        val, train, held = hold_objects_out(cfg.data, f["sample_ids"], val, train, cfg.val_fraction, cfg.val_objects,
                                            cfg.seed, labels == 0, "scenes")
    return _Data(f, move_set, val_ids, held, train, val, cfg.mirror and f["mirror_maps"] is not None)


def hold_objects_out(data_dir: str, sample_ids: np.ndarray, val: np.ndarray, train: np.ndarray, val_fraction: float,
                     fraction: float, seed: int, kept_in_val=False, unit: str = "scenes") -> tuple:
    """``--val-objects``: the rows of a people split (``val``, ``train``) cut again by object.  A
    seeded ``fraction`` of the objects is held out; validation keeps its rows whose objects are all
    held out (and those of ``kept_in_val``), training its rows that show none of them.  Returns
    (val, train, the held-out objects); a split that leaves either side empty is refused."""
    objects = scene_objects(data_dir, sample_ids)
    every = sorted(set().union(*objects))
    if len(every) < 2:
        raise TrainError(f"--val-objects holds objects out, and {data_dir} has {len(every)} object")
    held = held_out(every, fraction, seed)
    val = val & (np.array([bool(o) and o <= held for o in objects]) | kept_in_val)
    train = train & np.array([not (o & held) for o in objects])
    for name, rows in (("validation", val), ("training", train)):
        if not rows.any():
            raise TrainError(f"--val-fraction {val_fraction} and --val-objects {fraction} leave no {name} {unit} "
                             f"in {data_dir}")
    return val, train, held


def scene_objects(data_dir: str, sample_ids: np.ndarray) -> list[frozenset]:
    """The objects on each scene of ``sample_ids`` (its occluders' object ids without the variant's
    suffix, :data:`occgen.stages.compose.VARIANT_SUFFIX`; empty for a none scene), from the pairs
    folder, or from the scenes folder it was rendered from where its slim rows keep the first
    occluder only and compose placed more than one."""
    config = formats.read_manifest(data_dir)["config"]
    counts = scene.spec(config).get("occluders") or [1, 1]
    several = max(counts if isinstance(counts, (list, tuple)) else [counts]) > 1
    source, column = data_dir, "object_id"
    if several:
        source, column = (data_dir, "occluder_ids") if config.get("rows") == "full" else (config.get("scenes"), "occluder_ids")
        if not source or not storage.folder(source).exists():
            raise TrainError(f"--val-objects needs every occluder of a scene: {data_dir} keeps the first only "
                             f"(slim rows) and the scenes folder it was rendered from ({source}) is not there")
    table = formats.read_table(source, ["sample_id", column])
    ids = table.column(column).to_pylist()
    of = {}
    for sid, value in zip(table.column("sample_id").to_pylist(), ids):
        names = value if isinstance(value, list) else [value] if value else []
        of[sid] = frozenset(n.split("#", 1)[0] for n in names)
    missing = [int(s) for s in sample_ids if int(s) not in of]
    if missing:
        raise TrainError(f"{source} has no row for sample {missing[0]}: the features were made from other scenes")
    return [of[int(s)] for s in sample_ids]


def _fit_heads(cfg: ApdcConfig, d: _Data, placement, progress: Progress | None) -> dict:
    """The head on the feature map (the APDC) and, to compare, one on the embedding alone, each
    on the training rows and their mirrors, scored on the held-out people."""
    f, labels, train, val = d.features, d.labels, d.train, d.val
    mirrored = d.move_set.mirror_labels[labels[train]]
    rows, val_rows = np.flatnonzero(train), np.flatnonzero(val)
    results = {}
    for name, key, desc in (("feature_map", "maps", "apdc on the feature map"),
                            ("embedding", "embeddings", "apdc's embedding-only head (a baseline)")):
        x = _Samples([(f[key], rows)] + ([(f["mirror_" + key], rows)] if d.use_mirror else []))
        y = np.concatenate([labels[train], mirrored]) if d.use_mirror else labels[train]
        results[name] = _fit_classifier(x, y, _Samples([(f[key], val_rows)]), labels[val], cfg, desc,
                                        progress, placement, len(d.move_set))
    return results


def _metrics(cfg: ApdcConfig, d: _Data, results: dict, loop_rule: dict, threshold: dict, placement, threads: int,
             started: float) -> dict:
    m, train, val, labels, info = results["feature_map"][1], d.train, d.val, d.labels, d.features["info"]
    counts = np.bincount(labels[train], minlength=len(d.move_set))
    metrics = {
        "val_accuracy": m["val_accuracy"], "confusion": m["confusion"], "class_names": list(d.move_set.names),
        "moves": d.move_set.name,
        "constant_accuracy": float((labels[val] == counts.argmax()).mean()),
        "embedding_head": {"val_accuracy": results["embedding"][1]["val_accuracy"],
                           "confusion": results["embedding"][1]["confusion"]},
        "train_size": int(train.sum()) * (2 if d.use_mirror else 1), "val_size": int(val.sum()),
        "train_scenes": int(train.sum()), "mirror": d.use_mirror,
        "val_identities": sorted(d.val_ids), "train_identities": sorted(set(d.features["identities"][train])),
        "val_objects": sorted(d.val_object_ids), "val_objects_fraction": cfg.val_objects,
        "feature_map": info["feature_map"], "map_shape": list(info["map_shape"]),
        "recognizer_id": info["recognizer_id"], "loss_per_epoch": m["loss_per_epoch"], "loop_rule": loop_rule,
        "verification_threshold": threshold, "device": placement.kind, "precision": placement.precision,
        "threads": threads, "cpu": cpu_capability(), "features_precision": info["precision"],
        "seconds": round(time.perf_counter() - started, 2),
    }
    metrics["samples_per_second"] = round(2 * cfg.epochs * metrics["train_size"] / metrics["seconds"], 1)
    return metrics


def _train_apdc(cfg: ApdcConfig, out_path: str, progress: Progress | None, threads: int) -> dict:
    """Load what the APDC learns from, fit both heads, fit the policy the evaluation and a robot
    use (the closed loop's stopping rule, the verification threshold), then write the checkpoint
    and its metrics."""
    storage.local_only(out_path, "a checkpoint is written to a local disk only")
    started = time.perf_counter()
    placement = resolve(cfg.device, cfg.precision)
    d = _data(cfg, out_path)
    results = _fit_heads(cfg, d, placement, progress)
    model, m = results["feature_map"]
    loop_rule = fit_loop_rule(m.pop("val_log_none"), d.labels[d.val])
    f, train = d.features, d.train
    threshold = fit_verification_threshold(f["embeddings"][train], f["identities"][train], d.labels[train], cfg.seed)
    results["embedding"][1].pop("val_log_none")
    metrics = _metrics(cfg, d, results, loop_rule, threshold, placement, threads, started)
    info = f["info"]
    save_checkpoint(out_path, "apdc", model, cfg.to_dict(), metrics, d.move_set.names,
                    inputs=data_fingerprint(cfg.data, cfg.features),
                    recognizer=info["recognizer"], recognizer_precision=info["precision"],
                    recognizer_options=info["recognizer_options"],
                    scene_distribution=scene_distribution(cfg.data),
                    recognizer_id=info["recognizer_id"], feature_map=info["feature_map"],
                    input_shape=list(info["map_shape"]), loop_rule=loop_rule, verification_threshold=threshold)
    write_metrics(out_path, "apdc", metrics)
    return metrics
