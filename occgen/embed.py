"""``embed``: the frozen recognizer's embedding and feature map of every scene's x_t, computed
once and kept in ``features`` shards keyed by ``sample_id`` for training.

Features shard i is made from data shard i (a pairs or scenes folder); a scene's several trial
rows share one x_t, so each scene gives one row.  With ``mirror`` the x_t mirrored left to right
is embedded as well: its label is the original's with left and right swapped, which doubles the
direction classifier's training data for free.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from functools import lru_cache

import numpy as np
import pyarrow.parquet as pq

from . import faults, imageio, store

TABLE = "features"
#: label of the mirrored image, by label: none, left<->right, up, down
MIRROR_LABEL = np.array([0, 2, 1, 3, 4])
_READ = ["sample_id", "identity", "label", "image"]


@dataclass(frozen=True)
class EmbedConfig:
    data: str
    recognizer: str = "dlib"
    feature_map: str | None = None  # the recognizer's default map when None
    mirror: bool = True
    batch_size: int = 64
    recognizer_options: dict = field(default_factory=dict)
    inputs: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


@lru_cache(maxsize=2)
def _recognizer(spec: str, options: tuple):
    from . import recognizers

    return recognizers.load(spec, **dict(options))


def recognizer_of(cfg: EmbedConfig):
    return _recognizer(cfg.recognizer, tuple(sorted(cfg.recognizer_options.items())))


def _counters() -> dict:
    return {"rows_read": 0, "scenes": 0, "labels": {}}


@dataclass
class EmbedTask:
    cfg: EmbedConfig
    feature_map: str
    shards: list[str]
    out_dir: str
    rows_per_shard: list[int]
    threads: int | None = None
    start_method = "spawn"  # workers must not inherit a parent's PyTorch thread pool

    @property
    def num_shards(self) -> int:
        return len(self.shards)

    def rows_in(self, index: int) -> int:
        return self.rows_per_shard[index]

    def __call__(self, index: int) -> tuple[dict, dict]:
        if self.threads:
            import torch

            torch.set_num_threads(self.threads)
        counters = _counters()
        rec = recognizer_of(self.cfg)
        seen, meta, images = set(), [], []
        for batch in pq.ParquetFile(self.shards[index]).iter_batches(batch_size=512, columns=_READ):
            for row in batch.to_pylist():
                counters["rows_read"] += 1
                if row["sample_id"] in seen:
                    continue
                seen.add(row["sample_id"])
                meta.append(row)
                images.append(imageio.decode_rgb(row["image"]["bytes"]))
        rows = []
        names = (self.feature_map,)
        for start in range(0, len(images), self.cfg.batch_size):
            chunk = np.stack(images[start:start + self.cfg.batch_size])
            emb, maps = rec(chunk, names)
            faults.reached("embed_batch")
            if self.cfg.mirror:
                memb, mmaps = rec(np.ascontiguousarray(chunk[:, :, ::-1]), names)
            for k, row in enumerate(meta[start:start + len(chunk)]):
                label = int(row["label"])
                counters["scenes"] += 1
                counters["labels"][str(label)] = counters["labels"].get(str(label), 0) + 1
                rows.append({"sample_id": row["sample_id"], "identity": row["identity"], "label": label,
                             "embedding": emb[k], "feature_map": maps[self.feature_map][k].ravel(),
                             "mirror_embedding": memb[k] if self.cfg.mirror else None,
                             "mirror_feature_map": mmaps[self.feature_map][k].ravel() if self.cfg.mirror else None})
        return store.write_shard(self.out_dir, index, TABLE, rows), counters


def prepare(cfg: EmbedConfig, out_dir: str, workers: int = 1) -> EmbedTask:
    manifest = store.read_manifest(cfg.data)
    if manifest.get("table") not in ("pairs", "scenes"):
        raise ValueError(f"{cfg.data} holds table {manifest.get('table')!r}; embed reads pairs or scenes")
    if not manifest.get("complete"):
        raise ValueError(f"{cfg.data} is an incomplete run; finish it first")
    rec = recognizer_of(cfg)
    name = rec.check_map(cfg.feature_map) if cfg.feature_map else rec.default_map()
    entries = sorted(manifest["shards"], key=lambda e: e["index"])
    return EmbedTask(cfg=cfg, feature_map=name, shards=[str(p) for p in store.shard_paths(cfg.data)],
                     out_dir=out_dir, rows_per_shard=[e["rows"] for e in entries],
                     threads=1 if workers > 1 else None)


def embed(cfg: EmbedConfig, out_dir: str, *, workers: int = 1, engine: str = "local", overwrite: bool = False,
          command: str | None = None, progress=None, on_plan=None) -> dict:
    """Run (or resume) ``embed`` into ``out_dir``; return the final manifest.

    The manifest's config records the recognizer id and the feature map's name and shape.
    """
    from .runner import run_stage

    task = prepare(cfg, out_dir, workers)
    rec = recognizer_of(cfg)
    manifest = store.read_manifest(cfg.data)
    config = dict(cfg.to_dict(), feature_map=task.feature_map, recognizer_id=rec.id,
                  map_shape=list(rec.map_shape(task.feature_map)), embedding_size=rec.embedding_size,
                  inputs={"data_sha256": [e["sha256"] for e in manifest["shards"]]})
    if on_plan is not None:
        on_plan(sum(task.rows_per_shard))
    return run_stage(task, TABLE, config, out_dir, task.num_shards, units=task.rows_in, workers=workers,
                     engine=engine, overwrite=overwrite, command=command, progress=progress)


def feature_info(features_dir: str) -> dict:
    """The recognizer id, feature map name and shape recorded by an embed run."""
    manifest = store.read_manifest(features_dir)
    if manifest.get("table") != TABLE:
        raise ValueError(f"{features_dir} holds table {manifest.get('table')!r}, not features")
    c = manifest["config"]
    return {"recognizer": c["recognizer"], "recognizer_id": c["recognizer_id"], "feature_map": c["feature_map"],
            "map_shape": tuple(c["map_shape"]), "embedding_size": c["embedding_size"]}
