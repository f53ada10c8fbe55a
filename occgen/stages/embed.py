"""``embed``: the frozen recognizer's embedding and feature map of every scene's x_t, computed
once and kept in ``features`` shards keyed by ``sample_id`` for training.

Features shard i is made from data shard i (a pairs or scenes folder); a scene's several trial
rows share one x_t, so each scene gives one row.  With ``mirror`` the x_t mirrored left to right
is embedded as well: its label is the original's mirror image (left and right swapped, and
up-left and up-right, ...: :mod:`occgen.sim.moves`), which doubles the direction classifier's training
data for free.

The recognizer runs where ``device`` says, in ``precision`` (bf16 by default on a CPU or GPU that
computes it natively: 3-4x the speed of float32 on such a CPU, see docs/PERFORMANCE.md), and the
maps are stored as float16 unless ``map_dtype`` asks for float32.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .. import formats
from ..core import faults, imageio
from ..core.config import Config, setting
from ..core.errors import ConfigError
from ..formats import folder_fingerprint, input_shards, open_input
from ..models import recognizers
from ..models.device import device_setting, precision_setting, resolve
from ..models.recognizers import (
    feature_info,  # noqa: F401 - its old place, for one release
    run_checked,
)
from ..runtime.stage import ShardWork, Stage, run_stage
from ..sim import moves, scene

TABLE = "features"
_READ = ["sample_id", "identity", "label", "image"]
MAP_DTYPES = ("float16", "float32")


@dataclass(frozen=True)
class EmbedConfig(Config):
    takes_urls = frozenset({"data"})
    data: str = setting(help="A pairs (or scenes) folder; each scene's x_t is embedded once.", kind="path",
                        metavar="DIR", option="--pairs", aliases=("--data",))
    recognizer: str = setting("dlib", "dlib (dlib's ResNet), sface (SFace, an ArcFace-family network; the sface "
                                       "extra) or onnx:PATH (an ArcFace-style ONNX model). All run offline.",
                              kind="str", nonempty=True)
    feature_map: str | None = setting(None, "Which spatial map to keep (dlib: level1..level5, default level3, "
                                            "128x8x8; sface: conv_12_relu 512x14x14, the default, or conv_14_relu "
                                            "1024x7x7). For ONNX the --feature-output tensor.", kind="str",
                                      metavar="NAME")
    mirror: bool = setting(True, "Also embed x_t mirrored left to right (its label swaps left and right).",
                           kind="bool")
    batch_size: int = setting(64, "Faces per forward pass of the recognizer.", kind="int", min=1, max=4096)
    device: str = device_setting("the recognizer")
    precision: str = precision_setting("the recognizer (dlib)")
    compile: bool = setting(False, "Run dlib's network through torch.compile: about 1.35x faster in bf16 on a CPU, "
                                   "after about 30 s of compiling in each worker (needs a C++ compiler).",
                            kind="bool")
    map_dtype: str = setting("float16", "How the feature maps are stored: float16 (half the bytes) or float32.",
                             kind="str", choices=MAP_DTYPES)
    recognizer_options: dict = setting(help="ONNX: how to feed the model (see occgen.recognizers).", kind="dict",
                                       cli=False, factory=dict)
    inputs: dict = setting(help="What identifies the inputs (filled in by the run).", kind="dict", cli=False,
                           factory=dict)

    def check(self) -> None:
        if self.compile and self.recognizer != "dlib":
            raise ConfigError("compile", self.compile, "applies to the dlib recognizer only")


@lru_cache(maxsize=2)
def _recognizer(spec: str, options: tuple, placement):
    return recognizers.load(spec, placement=placement, **dict(options))


def placement_of(cfg: EmbedConfig):
    return resolve(cfg.device, cfg.precision)


def recognizer_of(cfg: EmbedConfig, threads: int | None = None):
    """The recognizer ``cfg`` names; ``threads`` bounds an ONNX model's CPU threads (a worker's share)."""
    options = dict(cfg.recognizer_options, **({"compiled": True} if cfg.compile else {}))
    if threads and cfg.recognizer != "dlib":
        options["threads"] = threads
    return _recognizer(cfg.recognizer, tuple(sorted(options.items())), placement_of(cfg))


def map_types(cfg: EmbedConfig) -> dict[str, str]:
    """The column types the maps are written as."""
    return {name: f"list<{cfg.map_dtype}>" for name in ("feature_map", "mirror_feature_map")}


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
    hashes: list[str] | None = None  # each input shard's recorded sha256, checked as it is read
    labels: tuple[str, ...] = moves.AXIS.names  # the input's move set's label names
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
        rec = recognizer_of(self.cfg, self.threads)
        seen, meta, images = set(), [], []
        shard = formats.open_shard(self.shards[index], self.hashes[index] if self.hashes else None)
        for batch in shard.iter_batches(batch_size=512, columns=_READ):
            for row in batch.to_pylist():
                counters["rows_read"] += 1
                if row["sample_id"] in seen:
                    continue
                seen.add(row["sample_id"])
                meta.append(row)
                images.append(imageio.decode_rgb(row["image"]["bytes"]))
        rows = []
        names = (self.feature_map,)
        dtype = np.dtype(self.cfg.map_dtype)
        for start in range(0, len(images), self.cfg.batch_size):
            chunk = np.stack(images[start:start + self.cfg.batch_size])
            ids = [r["sample_id"] for r in meta[start:start + len(chunk)]]
            emb, maps = run_checked(rec, chunk, names, ids)
            faults.reached("embed_batch")
            if self.cfg.mirror:
                memb, mmaps = run_checked(rec, np.ascontiguousarray(chunk[:, :, ::-1]), names,
                                          [f"{i} (mirrored)" for i in ids])
            for k, row in enumerate(meta[start:start + len(chunk)]):
                label = int(row["label"])
                counters["scenes"] += 1
                counters["labels"][str(label)] = counters["labels"].get(str(label), 0) + 1
                rows.append({"sample_id": row["sample_id"], "identity": row["identity"], "label": label,
                             "embedding": emb[k], "feature_map": maps[self.feature_map][k].ravel().astype(dtype),
                             "mirror_embedding": memb[k] if self.cfg.mirror else None,
                             "mirror_feature_map": mmaps[self.feature_map][k].ravel().astype(dtype)
                             if self.cfg.mirror else None})
        return formats.write_shard(self.out_dir, index, TABLE, rows, types=map_types(self.cfg), labels=self.labels), counters


def prepare(cfg: EmbedConfig, out_dir: str, workers: int = 1) -> EmbedTask:
    open_input(cfg.data, ["pairs", "scenes"])
    rec = recognizer_of(cfg)
    name = rec.check_map(cfg.feature_map) if cfg.feature_map else rec.default_map()
    shards, rows, hashes = input_shards(cfg.data)
    return EmbedTask(cfg=cfg, feature_map=name, shards=shards, out_dir=out_dir, rows_per_shard=rows,
                     threads=1 if workers > 1 else None, hashes=hashes,
                     labels=moves.of_config(formats.read_manifest(cfg.data)["config"]).names)


def embed(cfg: EmbedConfig, out_dir: str, **run) -> dict:
    """Run (or resume) ``embed`` into ``out_dir``; return the final manifest (``run``: the options
    of :func:`occgen.runtime.stage.run_stage`).

    The manifest's config records the recognizer id, the feature map's name and shape, and the
    kind of device and the precision the recognizer ran in (``precision``: fp32, bf16, or ``model``
    for an ONNX graph's own types).
    """
    task = prepare(cfg, out_dir, run.get("workers", 1))
    rec = recognizer_of(cfg)
    spec = scene.spec(formats.read_manifest(cfg.data)["config"])  # carried on unchanged
    config = dict(cfg.to_dict(), device=placement_of(cfg).kind, precision=rec.precision, feature_map=task.feature_map,
                  recognizer_id=rec.id, map_shape=list(rec.map_shape(task.feature_map)),
                  embedding_size=rec.embedding_size, recognizer_notes=list(rec.notes),
                  occlusion_of=spec["occlusion_of"], moves=moves.of_names(task.labels).name, scene=spec,
                  inputs={"data_sha256": folder_fingerprint(cfg.data)})
    work = ShardWork(task, task.num_shards, units=task.rows_in, total=sum(task.rows_per_shard))
    return run_stage(STAGE, work, config, out_dir, inputs=[cfg.data], **run)


STAGE = Stage("embed", EmbedConfig, embed, output="shards", table=TABLE, unit="row",
              inputs={"data_sha256": "the pairs folder's shards"})
