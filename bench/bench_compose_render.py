"""compose + render throughput beside the codec floor and a plain per-sample PIL implementation.

    python bench/bench_compose_render.py [--num 300] [--repeat 5]

All three run here, in one process on one core, over the same faces and objects (``--repeat`` interleaved rounds, the best of each kept):

* floor: the codec work the stages cannot avoid, per sample: decode the face JPEG and the object
  PNG; encode x_t and the K trial views and the target view as JPEG, the mask and the occluder as
  PNG; decode the stored face and occluder again in render (the sample's faces are aligned JPEGs,
  which compose stores as they come);
* occgen: the compose and render shard functions (placement, rendering, needed distance, Parquet),
  with no reuse of decoded faces and objects between samples, as at scale;
* plain: a straightforward per-sample PIL implementation of the same job, which places the object
  by trying every pixel offset and finds the needed move by stepping a pixel at a time, encodes
  the same images (PNG at zlib level 1) and writes the same rows to one Parquet file; and its
  scene part alone (the plain composer), beside occgen's compose;
* compose with diagonal moves and with several occluders, against the default (axis moves, one
  occluder), on the same faces and objects.
"""

from __future__ import annotations

import argparse
import atexit
import dataclasses
import io
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
cv2.setNumThreads(1)

from occgen import formats  # noqa: E402
from occgen.core import imageio  # noqa: E402
from occgen.runtime import output  # noqa: E402
from occgen.runtime.engine import one_thread_per_library  # noqa: E402
from occgen.runtime.stage import stage_of_table  # noqa: E402
from occgen.sim import template  # noqa: E402
from occgen.stages.compose import ComposeConfig  # noqa: E402
from occgen.stages.compose import prepare as prepare_compose  # noqa: E402
from occgen.stages.extract import ExtractConfig, extract  # noqa: E402
from occgen.stages.render import RenderConfig  # noqa: E402
from occgen.stages.render import prepare as prepare_render  # noqa: E402

SAMPLE = ROOT / "occgen" / "sample"


def _encoded(image, fmt):
    buf = io.BytesIO()
    image.save(buf, fmt, quality=95) if fmt == "JPEG" else image.save(buf, fmt, compress_level=1)
    return buf.getvalue()


def plain_sample(face_path, obj_png, rng, region, trials=3, compose_only=False):
    """One sample the straightforward way, with PIL: the same outputs as compose + render: the
    scene's row (face, x_t, mask and occluder) and one pairs row per trial (x_t, the trial view,
    the target view and the numbers, as occgen's slim pairs rows); ``compose_only``: the scene's
    row alone (the plain composer, beside occgen's compose)."""
    face = Image.open(face_path).convert("RGB")
    obj = Image.open(io.BytesIO(obj_png)).convert("RGBA")
    target = rng.uniform(0.2, 0.6)
    h = int(84 * rng.uniform(0.9, 1.5))
    w = max(2, int(obj.width * h / obj.height))
    obj = obj.resize((w, h), Image.BILINEAR)
    alpha = np.asarray(obj)[..., 3] >= 128
    y = 68 - h // 2
    best, best_x = 1e9, 0
    for x in range(-w, 112):  # try every offset
        canvas = np.zeros((112, 112), bool)
        xs, xe = max(0, x), min(112, x + w)
        ys, ye = max(0, y), min(112, y + h)
        if xe > xs and ye > ys:
            canvas[ys:ye, xs:xe] = alpha[ys - y:ye - y, xs - x:xe - x]
        occ = (canvas & region).sum() / region.sum()
        if abs(occ - target) < best:
            best, best_x = abs(occ - target), x

    def view(x):
        img = face.copy()
        img.paste(obj, (int(round(x)), y), obj)
        return img

    def mask_at(x):
        canvas = Image.new("L", (112, 112), 0)
        canvas.paste(obj.getchannel("A"), (int(round(x)), y))
        return canvas

    scene = {"face": _encoded(face, "JPEG"), "image": _encoded(view(best_x), "JPEG"),
             "mask": _encoded(mask_at(best_x), "PNG"), "occluder": _encoded(obj, "PNG")}
    if compose_only:
        return scene, []
    shift = 0
    while True:  # step a pixel at a time until the face region is clear
        canvas = np.zeros((112, 112), bool)
        x = best_x - shift
        xs, xe = max(0, x), min(112, x + w)
        ys, ye = max(0, y), min(112, y + h)
        if xe > xs and ye > ys:
            canvas[ys:ye, xs:xe] = alpha[ys - y:ye - y, xs - x:xe - x]
        if not (canvas & region).any():
            break
        shift += 1
    target_view = _encoded(view(best_x - shift), "JPEG")
    rows = []
    for _k in range(trials):
        trial = shift * rng.uniform(0.1, 1.25)
        rows.append(dict(image=scene["image"], next_image=_encoded(view(best_x - trial), "JPEG"),
                         target_image=target_view, trial_distance=trial, needed_distance=float(shift),
                         ratio=min(1.0, trial / max(shift, 1))))
    return scene, rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--num", type=int, default=300)
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=5, help="rounds of every measure; the best of each is kept")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    atexit.register(shutil.rmtree, tmp, True)  # the shards of every round
    extract(ExtractConfig(annotations=str(SAMPLE / "coco" / "instances_train2017.json"),
                          images=str(SAMPLE / "coco" / "images")), str(tmp / "objects"))
    cfg = ComposeConfig(faces=str(SAMPLE / "faces"), objects=str(tmp / "objects"), num=args.num,
                        samples_per_shard=args.num, none_fraction=0.0)
    # no reuse of decoded faces and objects, as at scale (each of millions of faces drawn about
    # once, objects from a bank far larger than the cache): every sample decodes its inputs
    task = dataclasses.replace(prepare_compose(cfg, str(tmp / "scenes")), face_cache=0, object_cache=0)
    out = output.open_output(tmp / "scenes", stage_of_table("scenes"), cfg.to_dict(), 1)
    task.objects.open_pack(tmp)

    (tmp / "pairs").mkdir()

    def run_compose():  # occgen: whole shards, Parquet included
        t0 = time.perf_counter()
        entry, _ = task(0)
        elapsed = time.perf_counter() - t0
        out.record(entry, {})
        return elapsed

    def run_render():
        rtask = prepare_render(RenderConfig(scenes=str(tmp / "scenes"), trials=args.trials), str(tmp / "pairs"))
        t0 = time.perf_counter()
        rtask(0)
        return time.perf_counter() - t0

    run_compose()
    rows = formats.read_table(tmp / "scenes").to_pylist()
    face_files = sorted((SAMPLE / "faces").glob("*/*.jpg"))

    object_index = {oid: j for j, oid in enumerate(task.objects.ids)}

    #: the floor's codec work by the column it serves (compose's face, object, image, mask and
    #: occluder; render's decodes of the stored face and occluder, and its views)
    floor_parts = {}

    def run_floor():  # the codec work of the same samples
        parts = dict.fromkeys(("face decode", "object decode", "image encode", "mask encode", "occluder encode",
                               "render: face and occluder decode", "render: views encode"), 0.0)
        pixels = [(imageio.decode_rgb(r["image"]["bytes"]), imageio.decode_any(r["mask"]["bytes"]),
                   imageio.decode_any(r["occluder"]["bytes"])) for r in rows]  # what the encodes start from

        def timed(name, fn, *a, **k):
            t0 = time.perf_counter()
            fn(*a, **k)
            parts[name] += time.perf_counter() - t0

        for r, (x_t, mask, occluder) in zip(rows, pixels):
            # compose: the sample faces are aligned JPEGs, stored as they come (decoded, not encoded)
            timed("face decode", imageio.decode_rgb, face_files[r["face_index"]].read_bytes())
            timed("object decode", imageio.decode_any, task.objects.png(object_index[r["object_id"]]))
            timed("image encode", imageio.encode_jpeg, x_t)
            timed("mask encode", imageio.encode_png, mask, level=0)  # as compose stores them
            timed("occluder encode", imageio.encode_png, occluder, level=0)
            # render: decode the stored face and occluder, encode K trial views and the target
            timed("render: face and occluder decode", imageio.decode_rgb, r["face"]["bytes"])
            timed("render: face and occluder decode", imageio.decode_any, r["occluder"]["bytes"])
            for _ in range(args.trials + 1):
                timed("render: views encode", imageio.encode_jpeg, x_t)
        total = sum(parts.values())
        if not floor_parts or total < sum(floor_parts.values()):
            floor_parts.clear()
            floor_parts.update(parts)
        return total

    scenes_table = formats.read_table(tmp / "scenes")

    def run_scenes_write(compressed: bool = True):  # the scenes shard's Parquet write alone, by part
        compression = formats.parquet.column_compression("scenes", frozenset(("mask", "occluder")))
        compression = {k: v for k, v in compression.items() if k.split(".")[0] in scenes_table.schema.names}
        if not compressed:  # the raw PNG columns stored as they are
            compression = {k: "none" if k in ("mask.bytes", "occluder.bytes") else v for k, v in compression.items()}
        t0 = time.perf_counter()
        with pq.ParquetWriter(tmp / "scenes-write.parquet", scenes_table.schema, compression=compression,
                              write_statistics=[c for c in compression if not c.endswith(".bytes")],
                              use_dictionary=list(compression)) as writer:
            for start in range(0, scenes_table.num_rows, formats.PART_ROWS):
                writer.write_table(scenes_table.slice(start, formats.PART_ROWS))
        return time.perf_counter() - t0

    region = template.face_region().astype(bool)
    n_plain = min(args.num, 100)

    def run_plain(compose_only=False):
        rng = np.random.default_rng(0)
        t0 = time.perf_counter()
        scene_rows, pair_rows = [], []
        for i in range(n_plain):
            scene, pairs = plain_sample(face_files[i % len(face_files)], task.objects.png(i % len(task.objects)),
                                        rng, region, args.trials, compose_only)
            scene_rows.append(scene)
            pair_rows += pairs
        pq.write_table(pa.Table.from_pylist(scene_rows), tmp / "plain-scenes.parquet")
        if pair_rows:
            pq.write_table(pa.Table.from_pylist(pair_rows), tmp / "plain-pairs.parquet")
        return (time.perf_counter() - t0) * args.num / n_plain

    # compose's cost with diagonal moves and with several occluders, against the default
    variants = {}
    for moves_name, occluders in (("diagonal", (1, 1)), ("axis", (2, 2)), ("diagonal", (2, 2)), ("axis", (1, 3))):
        vcfg = cfg.replace(moves=moves_name, occluders=occluders)
        name = f"{moves_name}, {occluders[0]}" + (f"-{occluders[1]}" if occluders[1] != occluders[0] else "")
        vtask = dataclasses.replace(prepare_compose(vcfg, str(tmp / f"scenes-{len(variants)}")), face_cache=0,
                                    object_cache=0)
        vtask.objects.open_pack(tmp)
        (tmp / f"scenes-{len(variants)}").mkdir()
        variants[name] = vtask

    def run_variant(vtask):
        def run():
            t0 = time.perf_counter()
            vtask(0)
            return time.perf_counter() - t0
        return run

    # interleaved rounds, best of each: a slow spell of this shared machine then hits every
    # measure alike instead of one of them
    measures = [("compose", run_compose), ("render", run_render), ("floor", run_floor), ("plain", run_plain),
                ("plain_compose", lambda: run_plain(compose_only=True)), ("scenes_write", run_scenes_write),
                ("scenes_write_raw", lambda: run_scenes_write(False))]
    measures += [(f"compose ({name})", run_variant(v)) for name, v in variants.items()]
    times = {name: [] for name, _ in measures}
    for _ in range(args.repeat):
        for name, fn in measures:
            times[name].append(fn())
    t_compose, t_render, t_floor, t_plain = (min(times[k]) for k in ("compose", "render", "floor", "plain"))
    t_plain_compose = min(times["plain_compose"])
    t_occgen = t_compose + t_render

    n = args.num
    result = {
        "samples": n, "trials_per_sample": args.trials,
        "floor_samples_per_s": n / t_floor,
        "occgen_samples_per_s": n / t_occgen,
        "occgen_compose_samples_per_s": n / t_compose,
        "occgen_render_samples_per_s": n / t_render,
        "plain_samples_per_s": n / t_plain,
        "occgen_vs_floor": t_floor / t_occgen,
        "occgen_vs_plain": t_plain / t_occgen,
        "plain_compose_samples_per_s": n / t_plain_compose,
        "compose_vs_plain_compose": t_plain_compose / t_compose,
        "scenes_write_ms_per_sample": min(times["scenes_write"]) / n * 1e3,
        "scenes_write_ms_per_sample_raw_png_uncompressed": min(times["scenes_write_raw"]) / n * 1e3,
        "floor_ms_per_sample_by_column": {k: v / n * 1e3 for k, v in floor_parts.items()},
        "compose_cost_against_axis_one_occluder": {name: min(times[f"compose ({name})"]) / t_compose
                                                   for name in variants},
    }
    rounded = {k: round(v, 3) if isinstance(v, float) else {a: round(b, 3) for a, b in v.items()}
               if isinstance(v, dict) else v for k, v in result.items()}
    print(json.dumps(rounded, indent=2))


if __name__ == "__main__":
    with one_thread_per_library():  # as the stages run: see occgen.runtime.engine
        main()
