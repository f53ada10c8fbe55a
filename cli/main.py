"""The ``occgen`` command line: a thin click layer over the library."""

from __future__ import annotations

import functools
import json
import shlex
import sys
import time
from pathlib import Path

import click
from tqdm import tqdm

from occgen import __version__
from occgen.store import OutputConflict, StoreError


def _command_line() -> str:
    return " ".join(["occgen"] + [shlex.quote(a) for a in sys.argv[1:]])


def friendly_errors(fn):
    """Turn the library's expected failures into one-line click errors."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from occgen.imageio import BadImage
        from occgen.compose import ComposeError
        from occgen.faces import BadFace
        from occgen.objects import CocoFormatError

        from occgen.recognizers import RecognizerError

        try:
            return fn(*args, **kwargs)
        except (OutputConflict, StoreError, CocoFormatError, BadImage, ComposeError, BadFace, RecognizerError) as e:
            raise click.ClickException(str(e)) from None
        except ImportError as e:  # an optional extra that is not installed
            raise click.ClickException(str(e)) from None
        except PermissionError as e:
            raise click.ClickException(f"cannot write {e.filename}: permission denied") from None
        except OSError as e:
            if e.filename:
                raise click.ClickException(f"cannot write {e.filename}: {e.strerror}") from None
            raise

    return wrapper


class Progress:
    """A tqdm bar fed by the library's ``progress(n)`` callbacks; opened once the total is known."""

    def __init__(self, unit: str, desc: str, total: int | None = None):
        self.unit, self.desc = unit, desc
        self.bar = None
        self.total = 0
        self.start = time.perf_counter()
        if total is not None:
            self.set_total(total)

    def set_total(self, total: int) -> None:
        self.total = total
        self.bar = tqdm(total=total, unit=self.unit, desc=self.desc, dynamic_ncols=True, file=sys.stderr)
        self.start = time.perf_counter()

    def __call__(self, n: int) -> None:
        if self.bar is None:
            self.set_total(0)
        self.bar.update(n)

    update = __call__

    def set_postfix(self, **values) -> None:
        if self.bar is not None:
            self.bar.set_postfix(values, refresh=False)

    def close(self) -> float:
        if self.bar is not None:
            self.bar.close()
        return time.perf_counter() - self.start


def engine_options(fn):
    """--workers, --engine and --ray-address, shared by the shard stages."""
    fn = click.option("--ray-address", default=None, metavar="ADDR",
                      help="--engine ray: the cluster to join (default: RAY_ADDRESS, else start a local one).")(fn)
    fn = click.option("--engine", default="local", show_default=True, type=click.Choice(["local", "ray"]),
                      help="local: a process pool on this machine; ray: Ray tasks (pip install 'occgen[ray]'). "
                           "Both write the same bytes.")(fn)
    return click.option("--workers", default=1, show_default=True, type=click.IntRange(1),
                        help="Worker processes (local) or CPUs in flight (ray).")(fn)


def run_with_bar(stage, cfg, out, unit: str, desc: str, *, workers: int, overwrite: bool, engine: str = "local",
                 ray_address: str | None = None) -> tuple[dict, float, int]:
    """Run a library stage with a progress bar; return (manifest, seconds, units)."""
    import os

    if ray_address:
        os.environ["RAY_ADDRESS"] = ray_address
    bar = Progress(unit, desc)
    try:
        manifest = stage(cfg, out, workers=workers, engine=engine, overwrite=overwrite, command=_command_line(),
                         progress=bar, on_plan=bar.set_total)
    except ValueError as e:  # input that makes the run meaningless
        raise click.ClickException(str(e)) from None
    finally:
        seconds = bar.close()
    return manifest, seconds, bar.total


def _summary(manifest: dict, seconds: float, unit_count: int, unit: str) -> None:
    rate = unit_count / seconds if seconds > 0 else float("inf")
    click.echo(f"wrote {manifest['rows']} rows in {len(manifest['shards'])} shards "
               f"({manifest['bytes'] / 1e6:.1f} MB) in {seconds:.1f}s, {rate:.1f} {unit}/s")


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="occgen")
def cli():
    """occgen builds training and evaluation data for active perception in face recognition.

    \b
    Pipeline:  extract -> compose -> render -> embed -> train -> eval
    Every stage reads and writes folders of Parquet shards with a manifest.json, resumes when
    run again on the same folder, and gives the same bytes whatever the number of workers.
    """


# ------------------------------------------------------------------------------------- extract

@cli.command()
@click.option("--annotations", required=True, type=click.Path(dir_okay=False),
              help="COCO instances JSON, e.g. instances_train2017.json.")
@click.option("--images", required=True, type=click.Path(file_okay=False),
              help="Folder of the photos the file_name fields refer to, e.g. train2017/.")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder for objects shards.")
@click.option("--split", default="train", show_default=True,
              help="Split recorded for every object: train (COCO train2017) or val (val2017).")
@click.option("--min-size", default=50, show_default=True, type=click.IntRange(1),
              help="Drop instances whose annotation box is narrower or shorter than this (pixels).")
@click.option("--min-coverage", default=0.7, show_default=True, type=click.FloatRange(0, 1),
              help="Trim each crop until the object covers at least this fraction of it.")
@click.option("--min-kept", default=0.5, show_default=True, type=click.FloatRange(0, 1),
              help="Drop an object when trimming would keep less than this fraction of its pixels.")
@click.option("--exclude-category", "exclude", multiple=True, metavar="NAME",
              help="Skip instances of this COCO category (repeatable), e.g. --exclude-category person.")
@click.option("--photos-per-shard", default=256, show_default=True, type=click.IntRange(1),
              help="Photos per output shard (the unit of parallel work and of resume).")
@click.option("--png-level", default=0, show_default=True, type=click.IntRange(0, 9),
              help="PNG compression of the objects: 0 stores the pixels without deflate and lets the "
                   "shard's zstd compress them (fastest to write and to read, about 18% larger); 1 is "
                   "zlib's fast run-length mode, up to 9 smallest.")
@engine_options
@click.option("--overwrite", is_flag=True, help="Replace an output folder made by a different run.")
@friendly_errors
def extract(annotations, images, out, split, min_size, min_coverage, min_kept, exclude,
            photos_per_shard, png_level, workers, engine, ray_address, overwrite):
    """Cut COCO instances out as RGBA occluders and keep those that pass the paper's filters.

    \b
    Filters, in order: crowd instances are skipped; boxes under --min-size are dropped; masks
    of more than one blob are dropped; each crop is trimmed until the object covers
    --min-coverage of it, and objects that cannot get there are dropped.  Counters of every
    reason are written to OUT/manifest.json.  Running the same command again resumes.
    """
    from occgen.objects import ExtractConfig, extract as run_extract

    cfg = ExtractConfig(annotations=str(annotations), images=str(images), split=split, min_size=min_size,
                        min_coverage=min_coverage, min_kept=min_kept, exclude_categories=tuple(exclude),
                        photos_per_shard=photos_per_shard, png_level=png_level)
    manifest, seconds, photos = run_with_bar(run_extract, cfg, out, "photo", "extract", workers=workers, engine=engine,
                                             ray_address=ray_address, overwrite=overwrite)
    c = manifest["counters"]
    click.echo(f"instances {c.get('instances', 0)}: kept {c.get('kept', 0)}, crowd {c.get('crowd', 0)}, "
               f"too small {c.get('too_small', 0)}, bad mask {c.get('bad_mask', 0)}, "
               f"multi-blob {c.get('multi_blob', 0)}, coverage not reached {c.get('coverage_not_reached', 0)}, "
               f"bad image {c.get('bad_image', 0)}, excluded {c.get('excluded_category', 0)}")
    _summary(manifest, seconds, photos, "photos")


# ------------------------------------------------------------------------------------- compose

def _range(text: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(":"))
    except ValueError:
        raise click.BadParameter(f"{text!r} is not a range a:b") from None
    if a > b:
        raise click.BadParameter(f"{text!r}: the start is after the end")
    return a, b


def _names(path):
    if path is None:
        return None
    with open(path) as f:
        return tuple(line.strip() for line in f if line.strip())


@cli.command()
@click.option("--faces", required=True, type=click.Path(exists=True),
              help="Face source: an image folder Name/Name_0001.jpg, an insightface train.rec (or its "
                   "folder), or an MS-Celeb TSV. Crops of 112x112 pass through as aligned; other photos "
                   "are aligned with dlib.")
@click.option("--faces-format", type=click.Choice(["folder", "recordio", "tsv"]),
              help="Name the face source's format instead of detecting it.")
@click.option("--objects", required=True, type=click.Path(exists=True, file_okay=False),
              help="An objects folder made by occgen extract.")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder for scenes shards.")
@click.option("--num", required=True, type=click.IntRange(1), help="Number of samples to compose.")
@click.option("--seed", default=0, show_default=True, help="Seed of every random draw.")
@click.option("--occlusion", default="0.2:0.6", show_default=True,
              help="Range a:b of target occlusion (fraction of the face region) for occluded samples.")
@click.option("--none-fraction", default=0.2, show_default=True, type=click.FloatRange(0, 1),
              help="Fraction of samples labelled none (no occluder on the face region).")
@click.option("--none-beside", default=0.5, show_default=True, type=click.FloatRange(0, 1),
              help="Fraction of none samples that still show an object close beside the face.")
@click.option("--object-split", default="train", show_default=True,
              help="Use objects of this split (train for training data, val for evaluation).")
@click.option("--gain", default="1.5:4.0", show_default=True,
              help="Range of the parallax gain g (face-crop pixels per unit of camera movement).")
@click.option("--scale", default="0.9:1.5", show_default=True,
              help="Range of the occluder's extent across its approach, relative to the face region's.")
@click.option("--identities", type=click.Path(exists=True, dir_okay=False),
              help="File of identities (one per line) to take faces from; others are not used.")
@click.option("--exclude-identities", type=click.Path(exists=True, dir_okay=False),
              help="File of identities (one per line) never to use, e.g. the evaluation's people.")
@click.option("--samples-per-shard", default=1000, show_default=True, type=click.IntRange(1))
@engine_options
@click.option("--overwrite", is_flag=True, help="Replace an output folder made by a different run.")
@friendly_errors
def compose(faces, faces_format, objects, out, num, seed, occlusion, none_fraction, none_beside, object_split,
            gain, scale, identities, exclude_identities, samples_per_shard, workers, engine, ray_address, overwrite):
    """Paste objects on aligned faces at a chosen occlusion; label each with the move that clears it.

    \b
    Labels are camera moves: 0 none, 1 left, 2 right, 3 up, 4 down.  An occluder that comes
    from the image's left is cleared by moving right (parallax), and so on.  The same command
    gives the same bytes whatever --workers is; running it again resumes.
    """
    from occgen.compose import ComposeConfig, compose as run_compose

    cfg = ComposeConfig(faces=str(faces), faces_format=faces_format, objects=str(objects), num=num, seed=seed,
                        occlusion=_range(occlusion), none_fraction=none_fraction, none_beside=none_beside,
                        object_split=object_split, gain=_range(gain), scale=_range(scale),
                        identities=_names(identities), exclude_identities=_names(exclude_identities) or (),
                        samples_per_shard=samples_per_shard)
    manifest, seconds, _ = run_with_bar(run_compose, cfg, out, "sample", "compose", workers=workers, engine=engine,
                                        ray_address=ray_address, overwrite=overwrite)
    c = manifest["counters"]
    click.echo("labels: " + ", ".join(f"{k} {v}" for k, v in c["labels"].items())
               + f"; rescales {c['rescales']}, redraws {c['redraws']}, faces rejected {c['face_rejections']}")
    _summary(manifest, seconds, num, "samples")


# -------------------------------------------------------------------------------------- render

@cli.command()
@click.option("--scenes", required=True, type=click.Path(exists=True, file_okay=False),
              help="A scenes folder made by occgen compose.")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder for pairs shards.")
@click.option("--trials", default=3, show_default=True, type=click.IntRange(1),
              help="Trial moves drawn per occluded scene (one pairs row each).")
@click.option("--trial-fraction", default="0.1:1.25", show_default=True,
              help="Range a:b of each trial move as a fraction of the needed move; values >= 1 give ratio 1.")
@click.option("--seed", default=0, show_default=True, help="Seed of the trial draws.")
@click.option("--brightness", default=0.0, show_default=True, type=click.FloatRange(0),
              help="Realism: max brightness offset of x_t+1 (0..255 scale).")
@click.option("--contrast", default=0.0, show_default=True, type=click.FloatRange(0),
              help="Realism: max contrast change of x_t+1 (fraction).")
@click.option("--noise", default=0.0, show_default=True, type=click.FloatRange(0),
              help="Realism: max sigma of Gaussian sensor noise on x_t+1 (0..255 scale).")
@click.option("--recrop", default=0.0, show_default=True, type=click.FloatRange(0),
              help="Realism: max re-crop jitter of x_t+1, in pixels (detectors never re-crop exactly).")
@click.option("--jpeg-quality", default=95, show_default=True, type=click.IntRange(1, 100),
              help="JPEG quality of x_t+1 and the target view.")
@engine_options
@click.option("--overwrite", is_flag=True, help="Replace an output folder made by a different run.")
@friendly_errors
def render(scenes, out, trials, trial_fraction, seed, brightness, contrast, noise, recrop, jpeg_quality,
           workers, engine, ray_address, overwrite):
    """Simulate the camera's trial moves: write (x_t, x_t+1, ratio) pairs and the target view.

    \b
    For each occluded scene: the needed move d_needed (the smallest move along the label's
    direction that clears the face region), the target view after it, and --trials trial moves
    d_trial with ratio = min(1, d_trial / d_needed).  A robot moves d_trial / ratio in total.
    none scenes are carried over once, with empty trial columns.
    """
    from occgen.render import Realism, RenderConfig, render as run_render

    cfg = RenderConfig(scenes=str(scenes), trials=trials, trial_fraction=_range(trial_fraction), seed=seed,
                       realism=Realism(brightness=brightness, contrast=contrast, noise=noise, recrop=recrop,
                                       jpeg_quality=jpeg_quality))
    manifest, seconds, scenes_read = run_with_bar(run_render, cfg, out, "scene", "render", workers=workers, engine=engine,
                                                  ray_address=ray_address, overwrite=overwrite)
    c = manifest["counters"]
    click.echo(f"scenes {c['scenes']}: occluded {c['occluded_scenes']}, none {c['none_scenes']}; "
               f"pairs {c['pairs']}, ratio 1 in {c['ratio_one']}")
    _summary(manifest, seconds, scenes_read, "scenes")


# --------------------------------------------------------------------------------------- embed

def recognizer_options(fn):
    """The options that pick a recognizer and, for ONNX models, say how to feed them."""
    options = [
        click.option("--recognizer", default="dlib", show_default=True,
                     help="dlib (dlib's ResNet, offline) or onnx:PATH (an ArcFace-style ONNX model)."),
        click.option("--feature-output", default=None, metavar="NAME",
                     help="ONNX: the tensor used as the spatial feature map, e.g. the 512x7x7 output of an R50's last stage."),
        click.option("--input-size", default=112, show_default=True, type=click.IntRange(16), help="ONNX: input side in pixels."),
        click.option("--channels", default="rgb", show_default=True, type=click.Choice(["rgb", "bgr"]), help="ONNX: channel order."),
        click.option("--input-mean", default=127.5, show_default=True, help="ONNX: subtracted from every pixel."),
        click.option("--input-std", default=127.5, show_default=True, help="ONNX: then divided by this."),
    ]
    for option in reversed(options):
        fn = option(fn)
    return fn


def _recognizer_kwargs(recognizer, feature_output, input_size, channels, input_mean, input_std) -> dict:
    if not recognizer.startswith("onnx:"):
        return {}
    return {"feature_output": feature_output, "input_size": input_size, "channels": channels,
            "mean": input_mean, "std": input_std}


@cli.command()
@click.option("--data", required=True, type=click.Path(exists=True, file_okay=False),
              help="A pairs (or scenes) folder; each scene's x_t is embedded once.")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder for features shards.")
@recognizer_options
@click.option("--feature-map", default=None, metavar="NAME",
              help="Which spatial map to keep (dlib: level1..level5; default level3, 128x8x8). "
                   "For ONNX the --feature-output tensor.")
@click.option("--mirror/--no-mirror", default=True, show_default=True,
              help="Also embed x_t mirrored left to right (its label swaps left and right).")
@click.option("--batch-size", default=64, show_default=True, type=click.IntRange(1))
@engine_options
@click.option("--overwrite", is_flag=True, help="Replace an output folder made by a different run.")
@friendly_errors
def embed(data, out, recognizer, feature_output, input_size, channels, input_mean, input_std, feature_map,
          mirror, batch_size, workers, engine, ray_address, overwrite):
    """Compute the frozen recognizer's embedding and feature map of every scene's x_t, once.

    The features shards are keyed by sample_id and are what `occgen train apdc` reads; the
    manifest records the recognizer id and the map's name and shape.
    """
    from occgen.embed import EmbedConfig, embed as run_embed

    options = _recognizer_kwargs(recognizer, feature_output, input_size, channels, input_mean, input_std)
    cfg = EmbedConfig(data=str(data), recognizer=recognizer, feature_map=feature_map or feature_output,
                      mirror=mirror, batch_size=batch_size, recognizer_options=options)
    manifest, seconds, rows = run_with_bar(run_embed, cfg, out, "row", "embed", workers=workers, engine=engine,
                                           ray_address=ray_address, overwrite=overwrite)
    c = manifest["config"]
    click.echo(f"{c['recognizer_id']}: map {c['feature_map']} {tuple(c['map_shape'])}, "
               f"embedding {c['embedding_size']}; {manifest['counters']['scenes']} scenes"
               + (" (and their mirrors)" if mirror else ""))
    _summary(manifest, seconds, rows, "rows")


# --------------------------------------------------------------------------------------- train

@cli.group()
def train():
    """Fit the direction classifier (apdc) or the movement regressor (mr)."""


def _bar(total: int, desc: str) -> Progress:
    return Progress("step", desc, total)


@train.command("apdc")
@click.option("--data", required=True, type=click.Path(exists=True, file_okay=False), help="The pairs folder.")
@click.option("--features", required=True, type=click.Path(exists=True, file_okay=False),
              help="Its features folder, made by occgen embed.")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Checkpoint to write, e.g. apdc.pt.")
@click.option("--hidden", default=256, show_default=True, type=click.IntRange(1), help="Width of the hidden layer.")
@click.option("--epochs", default=30, show_default=True, type=click.IntRange(1))
@click.option("--batch-size", default=64, show_default=True, type=click.IntRange(1))
@click.option("--lr", default=1e-3, show_default=True, type=click.FloatRange(0, min_open=True), help="Adam learning rate.")
@click.option("--weight-decay", default=0.0, show_default=True, type=click.FloatRange(0))
@click.option("--val-fraction", default=0.25, show_default=True, type=click.FloatRange(0, 1, min_open=True, max_open=True),
              help="Share of identities held out for validation.")
@click.option("--mirror/--no-mirror", default=True, show_default=True,
              help="Train on the mirrored features too, with left and right swapped.")
@click.option("--seed", default=0, show_default=True)
@friendly_errors
def train_apdc(data, features, out, hidden, epochs, batch_size, lr, weight_decay, val_fraction, mirror, seed):
    """Train the Active Perception Direction Classifier on frozen feature maps.

    Two linear layers on the flattened map, five logits (none, left, right, up, down), cross
    entropy and Adam.  People are held out for validation.  Writes the checkpoint and
    apdc.metrics.json beside it, with the same figures for a head on the embedding alone.
    """
    from occgen.train import ApdcConfig, TrainError, train_apdc as run

    cfg = ApdcConfig(data=str(data), features=str(features), hidden=hidden, epochs=epochs, batch_size=batch_size,
                     lr=lr, weight_decay=weight_decay, val_fraction=val_fraction, mirror=mirror, seed=seed)
    try:
        m = run(cfg, out, progress_factory=_bar)
    except (TrainError, ValueError) as e:
        raise click.ClickException(str(e)) from None
    click.echo(f"apdc on {m['feature_map']}: val accuracy {m['val_accuracy']:.3f} "
               f"(embedding head {m['embedding_head']['val_accuracy']:.3f}, constant {m['constant_accuracy']:.3f}); "
               f"train {m['train_size']}, val {m['val_size']} ({', '.join(m['val_identities'])})")
    click.echo(f"wrote {out} in {m['seconds']:.1f}s")


@train.command("mr")
@click.option("--data", required=True, type=click.Path(exists=True, file_okay=False), help="The pairs folder.")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Checkpoint to write, e.g. mr.pt.")
@click.option("--size", default=64, show_default=True, type=click.IntRange(16), help="Input side the views are resized to.")
@click.option("--width", default=16, show_default=True, type=click.IntRange(4), help="Channels of the first conv block.")
@click.option("--epochs", default=15, show_default=True, type=click.IntRange(1))
@click.option("--batch-size", default=32, show_default=True, type=click.IntRange(1))
@click.option("--lr", default=1e-3, show_default=True, type=click.FloatRange(0, min_open=True), help="Peak learning rate (one-cycle AdamW).")
@click.option("--weight-decay", default=1e-4, show_default=True, type=click.FloatRange(0))
@click.option("--val-fraction", default=0.25, show_default=True, type=click.FloatRange(0, 1, min_open=True, max_open=True),
              help="Share of identities held out for validation.")
@click.option("--mirror/--no-mirror", default=True, show_default=True, help="Mirror random pairs in training.")
@click.option("--seed", default=0, show_default=True)
@friendly_errors
def train_mr(data, out, size, width, epochs, batch_size, lr, weight_decay, val_fraction, mirror, seed):
    """Train the Movement Regressor: (x_t, x_t+1) in, ratio = d_trial / d_needed out.

    A small CNN on both views, their difference and pixel coordinates.  People are held out for
    validation.  Writes the checkpoint and mr.metrics.json beside it: validation MAE of the
    ratio and the median relative error of the total move d_trial / ratio it implies.
    """
    from occgen.train import MrConfig, TrainError, train_mr as run

    cfg = MrConfig(data=str(data), size=size, width=width, epochs=epochs, batch_size=batch_size, lr=lr,
                   weight_decay=weight_decay, val_fraction=val_fraction, mirror=mirror, seed=seed)
    try:
        m = run(cfg, out, progress_factory=_bar)
    except (TrainError, ValueError) as e:
        raise click.ClickException(str(e)) from None
    click.echo(f"mr: val MAE {m['val_mae']:.3f} (constant {m['constant']['val_mae']:.3f}), median move error "
               f"{m['median_move_error']:.3f}; train {m['train_size']}, val {m['val_size']}")
    click.echo(f"wrote {out} in {m['seconds']:.1f}s")


# ---------------------------------------------------------------------------------------- eval

def _levels(text: str) -> tuple[float, ...]:
    try:
        levels = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise click.BadParameter(f"expected comma-separated fractions such as 0,0.3,0.6, got {text!r}") from None
    if not levels or any(not 0 <= v < 1 for v in levels):
        raise click.BadParameter(f"occlusion levels must be fractions in [0, 1), got {text!r}")
    return levels


@cli.command("eval")
@click.option("--protocol", required=True, type=click.Choice(["lfw", "cplfw", "bin"]),
              help="lfw: pairs.txt; cplfw: 'Name_N.jpg label' list; bin: an insightface .bin.")
@click.option("--pairs", required=True, type=click.Path(exists=True, dir_okay=False),
              help="The pair list (pairs.txt, pairs_CPLFW.txt or the .bin file).")
@click.option("--images", type=click.Path(exists=True, file_okay=False),
              help="Folder of the protocol's photos (lfw, cplfw); unaligned photos are aligned with dlib.")
@click.option("--objects", required=True, type=click.Path(exists=True, file_okay=False),
              help="An objects folder with val-split objects, the probes' occluders.")
@recognizer_options
@click.option("--apdc", type=click.Path(exists=True, dir_okay=False), help="APDC checkpoint (occgen train apdc).")
@click.option("--mr", type=click.Path(exists=True, dir_okay=False), help="MR checkpoint (occgen train mr).")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Folder for the report files.")
@click.option("--seed", default=0, show_default=True, help="Seed of the probes' occlusions (the same for every method).")
@click.option("--step", default=8.0, show_default=True, type=click.FloatRange(0, min_open=True),
              help="Fixed move of the APDC-only policies and trial move of APDC + MR, in camera units.")
@click.option("--levels", default="0,0.3,0.4,0.5,0.6", show_default=True, help="Table I occlusion levels.")
@click.option("--spread", default="0.2:0.6", show_default=True, help="Table II occlusion range a:b.")
@click.option("--flip", is_flag=True, help="Add the mirrored image's embedding to each embedding.")
@click.option("--object-split", default="val", show_default=True, help="Split of the occluding objects.")
@click.option("--max-pairs", type=click.IntRange(10), help="Use only the first N pairs (at least 10, for 10 folds).")
@click.option("--workers", default=None, type=click.IntRange(1), help="CPU threads for the networks (default: all).")
@friendly_errors
def evaluate(protocol, pairs, images, objects, recognizer, feature_output, input_size, channels, input_mean,
             input_std, apdc, mr, out, seed, step, levels, spread, flip, object_split, max_pairs, workers):
    """Face verification under occlusion, with and without active perception.

    \b
    Table I:  accuracy with the second image of every pair occluded at each --levels value.
    Table II: occlusion spread over --spread, then no movement, APDC alone for 1, 2 and 3
              steps of --step (stopping on none), APDC + trial move + MR (two moves), the
              oracle (true direction and needed distance) and the clean probe.
    Each move re-renders the probe with the camera simulator.  Writes report.json, report.md,
    accuracy.png and preview.png into --out.  Pairs whose face is not found count as errors.
    """
    from occgen.evaluation.evaluate import EvalConfig, evaluate as run
    from occgen.evaluation.protocols import ProtocolError
    from occgen.train import CheckpointError

    if workers:
        import torch

        torch.set_num_threads(workers)
    options = _recognizer_kwargs(recognizer, feature_output, input_size, channels, input_mean, input_std)
    cfg = EvalConfig(protocol=protocol, pairs=str(pairs), images=images, objects=str(objects), recognizer=recognizer,
                     apdc=apdc, mr=mr, seed=seed, step=step, levels=_levels(levels), spread=_range(spread), flip=flip,
                     object_split=object_split, max_pairs=max_pairs, recognizer_options=options)
    try:
        report = run(cfg, out, log=click.echo, progress=lambda desc, total: Progress("pair", desc, total))
    except (ProtocolError, CheckpointError, ValueError) as e:
        raise click.ClickException(str(e)) from None
    click.echo(Path(report["files"]["markdown"]).read_text())
    click.echo("wrote " + ", ".join(report["files"].values()))


# ------------------------------------------------------------------------------------- preview

@cli.command()
@click.argument("folder", type=click.Path(exists=True, file_okay=False))
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="PNG file to write.")
@click.option("--n", default=64, show_default=True, type=click.IntRange(1), help="Samples to show.")
@friendly_errors
def preview(folder, out, n):
    """Draw a contact sheet of a scenes or pairs folder: each sample with its label and occlusion.

    Pairs show x_t, x_t+1 after the trial move and the target view, with the move and the ratio.
    """
    from occgen.preview import write_sheet

    try:
        click.echo(write_sheet(folder, out, n=n))
    except ValueError as e:
        raise click.ClickException(str(e)) from None


# ------------------------------------------------------------------------------------- inspect

@cli.command()
@click.argument("folder", type=click.Path(exists=True, file_okay=False))
@click.option("--rows", "n_rows", default=3, show_default=True, help="Sample rows to show.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of text.")
@click.option("--verify", is_flag=True, help="Check every shard against the manifest (rows, sha256, schema); "
              "exit 1 naming any that do not match.")
@friendly_errors
def inspect(folder, n_rows, as_json, verify):
    """Show an output folder: rows, shards, schema, counters and a few sample rows."""
    from occgen.inspect import describe

    info = describe(folder, n_rows=n_rows, verify=verify)
    if as_json:
        click.echo(json.dumps(info, indent=2))
    else:
        click.echo(_format_description(info))
    if verify and info["problems"]:
        sys.exit(1)


def _format_description(info: dict) -> str:
    lines = [f"{info['path']}: table {info['table']} (schema v{info['schema_version']}), "
             f"{info['rows']} rows in {info['shards']} of {info['num_shards']} shards, "
             f"{info['bytes'] / 1e6:.2f} MB, {'complete' if info['complete'] else 'INCOMPLETE'}",
             f"made by: {info['command']}", "", "columns:"]
    for col in info["columns"]:
        lines.append(f"  {col['name']:<20} {col['type']:<16} {col['description']}")
    lines += ["", "counters:"]
    lines += ["  " + line for line in json.dumps(info["counters"], indent=2).splitlines()]
    lines += ["", "sample rows:"]
    for row in info["sample_rows"]:
        lines.append("  " + ", ".join(f"{k}={v}" for k, v in row.items()))
    if info.get("problems") is not None:
        lines.append("")
        if info["problems"]:
            lines.append(f"verify: {len(info['problems'])} problem(s)")
            lines += ["  " + p for p in info["problems"]]
        else:
            lines.append("verify: every shard matches the manifest")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------- demo

@cli.command()
@click.option("--out", default="demo-out", show_default=True, type=click.Path(file_okay=False),
              help="Folder for every stage's output.")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(1), help="Worker processes.")
@click.option("--overwrite", is_flag=True, help="Replace outputs of an earlier demo made differently.")
@friendly_errors
def demo(out, workers, overwrite):
    """Run the pipeline on the small sample that occgen ships, into OUT.

    \b
    extract (train and val objects) -> compose 600 scenes -> render pairs -> embed x_t with
    dlib -> train the direction classifier and the movement regressor, with two people held
    out for evaluation.  Runs again on the same folder resume (and keep trained checkpoints);
    every output folder can be opened with `occgen inspect`.
    """
    from occgen.demo import run_demo

    start = time.perf_counter()
    result = run_demo(out, workers=workers, overwrite=overwrite,
                      progress_factory=lambda unit, desc, total=None: Progress(unit, desc, total), log=click.echo)
    click.echo(f"demo finished in {time.perf_counter() - start:.1f}s; outputs under {result.out}/")
    for name in result.manifests:
        click.echo(f"  {result.out / name}")
    for sheet in result.sheets:
        click.echo(f"  preview: {sheet}")


if __name__ == "__main__":  # pragma: no cover
    cli()
