"""The ``occgen`` command line: a thin click layer over the library."""

from __future__ import annotations

import json
import os
import sys
import time

import click

from occgen import __version__, api, formats, storage
from occgen.core.config import SEED_MAX, SHARD_SAMPLES_MAX, THREADS_MAX, WORKERS_MAX
from occgen.demo import run_demo
from occgen.evaluation.evaluate import EvalConfig
from occgen.formats.exports import FORMATS as EXPORT_FORMATS
from occgen.formats.exports import summaries as export_summaries
from occgen.formats.summary import as_text, describe, describe_records
from occgen.models.checkpoints import checkpoint_file
from occgen.robot import ActivePolicy
from occgen.robot.onnx import ExportModelsConfig, OnnxPolicy
from occgen.robot.simulate import SimulateConfig
from occgen.runtime.stage import STAGES
from occgen.sim.template import MEASURES
from occgen.stages.compose import ComposeConfig
from occgen.stages.embed import EmbedConfig
from occgen.stages.export import ExportConfig
from occgen.stages.extract import ExtractConfig
from occgen.stages.hub import HubConfig
from occgen.stages.preview import PreviewConfig
from occgen.stages.render import Realism, RenderConfig
from occgen.train import ApdcConfig, MrConfig

from . import shell
from .options import LocalPath, Location, build, config_options, counts_text
from .shell import Bars, cache_option, engine_options, friendly_errors, output_options, run_with_bar, summary


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="occgen")
@click.option("--progress", type=click.Choice(shell.PROGRESS_MODES), default="auto", show_default=True,
              envvar="OCCGEN_PROGRESS", show_envvar=True,
              help="How long work shows its progress: bar (a bar on stderr), log (a plain line every 5% or 30 s, "
                   "for a scheduler's, CI's or nohup's log), none, or auto (a bar on a terminal, else log lines). "
                   "Give it before the command: occgen --progress log compose ...")
def cli(progress):
    """occgen builds training and evaluation data for active perception in face recognition.

    \b
    Pipeline:  extract -> compose -> render -> embed -> train -> eval

    Every stage reads and writes folders of Parquet shards with a _manifest.json, resumes when
    run again on the same folder, and gives the same bytes whatever the number of workers.
    """
    shell.progress_mode = progress


# ------------------------------------------------------------------------------------- extract

@cli.command()
@config_options(ExtractConfig)
@output_options("objects shards")
@engine_options
@friendly_errors
def extract(out, workers, engine, ray_address, overwrite, **values):
    """Cut COCO instances out as RGBA occluders and keep those that pass the paper's filters.

    Filters, in order: crowd instances are skipped; boxes under --min-size are dropped; masks
    of more than one blob are dropped; each crop is trimmed until the object covers
    --min-coverage of it, and objects that cannot get there are dropped.  Counters of every
    reason are written to OUT/_manifest.json.  Running the same command again resumes.
    """
    cfg = build(ExtractConfig, values)
    if os.path.isfile(cfg.annotations) and os.path.getsize(cfg.annotations) > 50e6:  # seconds to read: say so
        click.echo(f"reading {cfg.annotations} ({os.path.getsize(cfg.annotations) / 1e6:.0f} MB)", err=True)
    manifest, seconds, photos = run_with_bar(cfg, out, workers=workers, engine=engine,
                                             ray_address=ray_address, overwrite=overwrite)
    c = manifest["counters"]
    click.echo(f"instances {c.get('instances', 0)}: kept {c.get('kept', 0)}, crowd {c.get('crowd', 0)}, "
               f"too small {c.get('too_small', 0)}, bad mask {c.get('bad_mask', 0)}, "
               f"multi-blob {c.get('multi_blob', 0)}, coverage not reached {c.get('coverage_not_reached', 0)}, "
               f"bad image {c.get('bad_image', 0)}, excluded {c.get('excluded_category', 0)}")
    summary(manifest, seconds, photos, "photos")


# ------------------------------------------------------------------------------------- compose

@cli.command()
@config_options(ComposeConfig)
@output_options("scenes shards")
@engine_options
@cache_option
@friendly_errors
def compose(out, workers, engine, ray_address, overwrite, cache_dir, **values):
    """Paste objects on aligned faces at a chosen occlusion; label each with the move that clears it.

    Labels are camera moves: 0 none, 1 left, 2 right, 3 up, 4 down, and with --moves diagonal
    5 up-left, 6 up-right, 7 down-left, 8 down-right.  An occluder that comes from the image's
    left is cleared by moving right (parallax), and so on.  The same command
    gives the same bytes whatever --workers is; running it again resumes.
    """
    cfg = build(ComposeConfig, values)
    manifest, seconds, _ = run_with_bar(cfg, out, workers=workers, engine=engine, ray_address=ray_address,
                                        overwrite=overwrite, cache_dir=cache_dir)
    c = manifest["counters"]
    click.echo("labels: " + ", ".join(f"{k} {v}" for k, v in c["labels"].items())
               + f"; rescales {c['rescales']}, redraws {c['redraws']}, faces rejected {c['face_rejections']}")
    summary(manifest, seconds, cfg.num, "samples")


# -------------------------------------------------------------------------------------- render

@cli.command()
@config_options(RenderConfig, Realism)
@output_options("pairs shards")
@engine_options
@friendly_errors
def render(out, workers, engine, ray_address, overwrite, **values):
    """Simulate the camera's trial moves: write (x_t, x_t+1, ratio) pairs and the target view.

    For each occluded scene: the needed move d_needed (the smallest move along the label's
    direction that clears the face region), the target view after it, and --trials trial moves
    d_trial with ratio = min(1, d_trial / d_needed).  A robot moves d_trial / ratio in total.
    none scenes are carried over once, with empty trial columns.
    """
    cfg = build(RenderConfig, values, realism=build(Realism, values))
    manifest, seconds, scenes_read = run_with_bar(cfg, out, workers=workers,
                                                  engine=engine, ray_address=ray_address, overwrite=overwrite)
    c = manifest["counters"]
    click.echo(f"scenes {c['scenes']}: occluded {c['occluded_scenes']}, none {c['none_scenes']}; "
               f"pairs {c['pairs']}, ratio 1 in {c['ratio_one']}")
    summary(manifest, seconds, scenes_read, "scenes")


# --------------------------------------------------------------------------------------- embed

def recognizer_options(fn):
    """How to feed an ONNX recognizer (--recognizer onnx:PATH)."""
    options = [
        click.option("--feature-output", default=None, metavar="NAME",
                     help="ONNX: the tensor used as the spatial feature map, e.g. the 512x7x7 output of an R50's last stage."),
        click.option("--input-size", default=None, type=click.IntRange(16, 4096),
                     help="ONNX: input side in pixels (default: the model's own, else 112)."),
        click.option("--channels", default="rgb", show_default=True, type=click.Choice(["rgb", "bgr"]), help="ONNX: channel order."),
        click.option("--input-mean", default=127.5, show_default=True, help="ONNX: subtracted from every pixel."),
        click.option("--input-std", default=127.5, show_default=True, help="ONNX: then divided by this."),
    ]
    for option in reversed(options):
        fn = option(fn)
    return fn


def _recognizer_kwargs(values: dict) -> dict:
    """Pop the ONNX options from ``values``; the recognizer's options when it is an ONNX model."""
    names = ("feature_output", "input_size", "channels", "input_mean", "input_std")
    feature_output, input_size, channels, mean, std = (values.pop(k) for k in names)
    if not (values["recognizer"] or "").startswith("onnx:"):
        return {}
    return {"feature_output": feature_output, "input_size": input_size, "channels": channels, "mean": mean,
            "std": std}


@cli.command()
@config_options(EmbedConfig)
@recognizer_options
@output_options("features shards")
@engine_options
@friendly_errors
def embed(out, workers, engine, ray_address, overwrite, **values):
    """Compute the frozen recognizer's embedding and feature map of every scene's x_t, once.

    The features shards are keyed by sample_id and are what `occgen train apdc` reads; the
    manifest records the recognizer id and the map's name and shape.
    """
    feature_output = values["feature_output"]
    options = _recognizer_kwargs(values)
    cfg = build(EmbedConfig, values, feature_map=values["feature_map"] or feature_output, recognizer_options=options)
    manifest, seconds, rows = run_with_bar(cfg, out, workers=workers, engine=engine,
                                           ray_address=ray_address, overwrite=overwrite)
    c = manifest["config"]
    for note in c.get("recognizer_notes", []):
        click.echo(f"{c['recognizer_id']}: {note}")
    click.echo(f"{c['recognizer_id']}: map {c['feature_map']} {tuple(c['map_shape'])}, "
               f"embedding {c['embedding_size']}; {manifest['counters']['scenes']} scenes"
               + (" (and their mirrors)" if cfg.mirror else ""))
    summary(manifest, seconds, rows, "rows")


# --------------------------------------------------------------------------------------- train

@cli.group()
def train():
    """Fit the direction classifier (apdc) or the movement regressor (mr)."""


def _trained(cfg, out, overwrite: bool) -> dict:
    """Train as ``occgen.run`` does, with a bar; return the metrics."""
    bars = Bars()
    try:
        return api.run(cfg, out, overwrite=overwrite, progress=bars)
    finally:
        bars.close()


@train.command("apdc")
@config_options(ApdcConfig)
@output_options("apdc.pt and apdc.metrics.json")
@friendly_errors
def train_apdc(out, overwrite, **values):
    """Train the Active Perception Direction Classifier on frozen feature maps.

    Two linear layers on the flattened map, one logit per move of the data's move set (five for
    the axis moves: none, left, right, up, down; nine for the diagonal), cross
    entropy and Adam.  People are held out for validation, and with --val-objects objects too
    (eval's probes carry objects it never trained on).  Writes OUT/apdc.pt and
    OUT/apdc.metrics.json, with the same figures for a head on the embedding alone.
    """
    m = _trained(build(ApdcConfig, values), out, overwrite)
    path = storage.join(out, "apdc.pt")
    click.echo(f"apdc on {m['feature_map']}: val accuracy {m['val_accuracy']:.3f} "
               f"(embedding head {m['embedding_head']['val_accuracy']:.3f}, constant {m['constant_accuracy']:.3f}); "
               f"train {m['train_size']}, val {m['val_size']} ({', '.join(m['val_identities'])})")
    if m["val_objects"]:
        click.echo(f"objects held out: {len(m['val_objects'])} ({', '.join(m['val_objects'])})")
    click.echo(f"wrote {path} in {m['seconds']:.1f}s")


@train.command("mr")
@config_options(MrConfig)
@output_options("mr.pt and mr.metrics.json")
@friendly_errors
def train_mr(out, overwrite, **values):
    """Train the Movement Regressor: (x_t, x_t+1) in, ratio = d_trial / d_needed out.

    A small CNN on both views, their difference and pixel coordinates.  People are held out for
    validation.  Writes OUT/mr.pt and OUT/mr.metrics.json: validation MAE of the ratio and the
    median relative error of the total move d_trial / ratio it implies.
    """
    m = _trained(build(MrConfig, values), out, overwrite)
    path = storage.join(out, "mr.pt")
    click.echo(f"mr: val MAE {m['val_mae']:.3f} (constant {m['constant']['val_mae']:.3f}), median move error "
               f"{m['median_move_error']:.3f}; train {m['train_size']}, val {m['val_size']}")
    click.echo(f"wrote {path} in {m['seconds']:.1f}s")


# ---------------------------------------------------------------------------------------- eval

@cli.command("eval")
@config_options(EvalConfig)
@recognizer_options
@output_options("report.json, report.md, accuracy.png and preview.png")
@click.option("--threads", default=None, type=click.IntRange(1, THREADS_MAX), help="CPU threads for the networks (default: all).")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(1, WORKERS_MAX),
              help="Worker processes that align the photos' faces (the figures do not depend on it).")
@click.option("--face-cache/--no-face-cache", default=True, show_default=True,
              help="Keep the aligned faces in the cache folder by each photo's fingerprint, and read them back "
                   "in a later evaluation of the same photos.")
@cache_option
@friendly_errors
def evaluate(out, overwrite, threads, workers, face_cache, cache_dir, **values):
    """Face verification under occlusion, with and without active perception.

    \b
    Table I:  accuracy with the second image of every pair occluded at each --levels value.
    Table II: occlusion spread over --spread, then no movement, APDC alone for 1, 2 and 3
              steps (stopping on none), APDC + trial move + MR (two moves), the oracle
              (true direction and needed distance) and the clean probe; one table per
              --steps value.
    Each accuracy comes with its 95% interval, each method with McNemar's exact test
    against no movement and against APDC-1, and the paper's figures beside them (lfw,
    cplfw).  Each move re-renders the probe with the camera simulator.  --apdc and --mr
    take the checkpoint or the folder `occgen train` wrote it into.  Pairs whose face is
    not found count as errors.
    """
    if threads:
        import torch

        torch.set_num_threads(threads)
    options = _recognizer_kwargs(values)
    cfg = build(EvalConfig, values, apdc=checkpoint_file(values["apdc"], "apdc"),
                mr=checkpoint_file(values["mr"], "mr"),
                compare_mr=checkpoint_file(values["compare_mr"], "mr"), recognizer_options=options)
    bars = Bars()
    try:
        report = api.run(cfg, out, log=click.echo, progress=bars, overwrite=overwrite, cache_dir=cache_dir,
                         workers=workers, face_cache=face_cache)
    finally:
        bars.close()
    click.echo(storage.read_member(report["files"]["markdown"], "list").decode())
    click.echo("wrote " + ", ".join(report["files"].values()))


# -------------------------------------------------------------------------------------- export

@cli.command()
@click.argument("folder", type=Location(exists=True, file_okay=False))
@click.option("--format", "fmt", type=click.Choice(EXPORT_FORMATS.names()), default="webdataset", show_default=True,
              help="The format to write: " + "; ".join(f"{name}, {text}" for name, text in export_summaries().items())
                   + ".")
@output_options("the exported files and _export.json")
@click.option("--samples-per-shard", default=1000, show_default=True, type=click.IntRange(1, SHARD_SAMPLES_MAX),
              help="Samples per tar shard (webdataset) or per data file (lance).")
@click.option("--join-scenes", default=None, type=Location(exists=True, file_okay=False), metavar="SCENES",
              help="For a pairs folder: add each pair's scene columns (the clean face, mask, occluder, placement) "
                   "from the scenes folder it was rendered from; slim pairs rows carry ids only.")
@friendly_errors
def export(folder, fmt, out, overwrite, samples_per_shard, join_scenes):
    """Write an occgen folder in another format for training: WebDataset tar shards, or a Lance
    dataset.

    \b
    webdataset: each row is one sample keyed by its sample_id (a pairs row adds _tN, its trial,
    or _n for a none scene): its image columns are members KEY.COLUMN.jpg or .png with the
    stored bytes, the other columns KEY.json; the same folder gives the same bytes.
    lance: OUT is a Lance dataset (lance.dataset(OUT)), every column with its Parquet type.
    _export.json, written last, records the format, the source, its fingerprint, the files and
    the sample count.
    """
    bars = Bars()
    try:
        cfg = ExportConfig(folder=folder, format=fmt, samples_per_shard=samples_per_shard, join_scenes=join_scenes)
        record = api.run(cfg, out, overwrite=overwrite, progress=bars)
    finally:
        seconds = bars.close()
    files = record.get("shards") or record.get("files") or []
    click.echo(f"wrote {record['samples']} samples in {len(files)} {fmt} files "
               f"({record['bytes'] / 1e6:.1f} MB) in {seconds:.1f}s to {out}")


# ----------------------------------------------------------------------------------------- hub

@cli.command()
@config_options(HubConfig)
@output_options("the repository's Parquet files and its README.md")
@friendly_errors
def hub(out, overwrite, **values):
    """Lay a pipeline's tables out as one Hugging Face dataset repository, a config a table.

    OUT/README.md is the card (licence, task and size categories, one config a table, written
    last); OUT/TABLE/train-NNNNN.parquet and OUT/TABLE/validation-NNNNN.parquet hold the rows.
    The validation split holds out whole identities, drawn as occgen train draws them (the same
    --val-fraction and --seed give the same people), in every table alike; objects keep COCO's
    split.  Upload OUT as it is; datasets.load_dataset(REPO, "pairs") then loads one table.
    """
    cfg = build(HubConfig, values)
    bars = Bars()
    try:
        record = api.run(cfg, out, overwrite=overwrite, progress=bars)
    finally:
        seconds = bars.close()
    for table, c in record["configs"].items():
        click.echo(f"{table}: " + ", ".join(f"{s} {v['rows']:,} rows" for s, v in c["splits"].items()))
    click.echo(f"held out {record['validation_identities']} of {record['identities']} identities; "
               f"wrote the repository in {seconds:.1f}s to {out} (README.md last)")


# ------------------------------------------------------------------------------------- preview

@cli.command()
@click.argument("folder", type=Location(exists=True, file_okay=False))
@output_options("the contact sheet, preview.png")
@click.option("--n", default=64, show_default=True, type=click.IntRange(1, 1024), help="Samples to show.")
@friendly_errors
def preview(folder, out, overwrite, n):
    """Draw a contact sheet of a scenes or pairs folder: each sample with its label and occlusion.

    Pairs show x_t, x_t+1 after the trial move and the target view, with the move and the ratio.
    """
    click.echo(api.run(PreviewConfig(folder=folder, n=n), out, overwrite=overwrite)["sheet"])


# ----------------------------------------------------------------------------------------- act

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp")


def _frames(path: str) -> list[str]:
    """A frame file, or a folder's image files in name order."""
    if os.path.isdir(path):
        found = sorted(os.path.join(path, n) for n in os.listdir(path) if n.lower().endswith(IMAGE_SUFFIXES))
        if not found:
            raise click.BadParameter(f"{path} holds no image files ({', '.join(IMAGE_SUFFIXES)})")
        return found
    return [path]


@cli.command()
@click.argument("frames", type=LocalPath(exists=True))
@click.option("--models", default=None, type=LocalPath(exists=True),
              help="The folder occgen train wrote apdc.pt and mr.pt into, or the APDC checkpoint itself.")
@click.option("--mr", default=None, type=LocalPath(exists=True), metavar="CHECKPOINT",
              help="The MR checkpoint, when it is not beside the APDC's.")
@click.option("--after", default=None, type=LocalPath(exists=True), metavar="FRAMES",
              help="The frame (or folder of frames, one for each, in name order) after the trial move: the MR "
                   "then says how far to go in all, in trial moves.")
@click.option("--later-round", is_flag=True,
              help="These frames come after the full method's first move: the closed loop's fitted rule decides "
                   "whether to move again.")
@click.option("--off-axis-of", default=None, metavar="MOVE",
              help="A signed MR said ask_again after a trial along MOVE: pick among the moves off MOVE's axis "
                   "(from the frame where that trial left the camera).")
@click.option("--onnx", "onnx_folder", default=None, type=LocalPath(exists=True, file_okay=False), metavar="DIR",
              help="Run the networks that occgen export-models wrote into DIR on onnxruntime, without PyTorch; "
                   "with --models too, refuse them unless they were exported from that APDC.")
@click.option("--device", default="cpu", show_default=True, help="cpu, cuda, cuda:N or auto (the checkpoints only).")
@click.option("--upsample", default=1, show_default=True, type=click.IntRange(0, 3),
              help="How many times the face detector doubles the frame first: 1 (as the pipeline aligns photos) "
                   "finds faces from about 40 pixels, 0 from about 80, four times faster on a VGA frame.")
@friendly_errors
def act(frames, models, mr, after, later_round, off_axis_of, onnx_folder, device, upsample):
    """The trained policy on camera frames: one JSON line per frame, as a robot reads it.

    FRAMES is an image file or a folder of them (a whole camera frame: the face is found and
    aligned as the pipeline aligns photos; a 112x112 crop passes as aligned).  Each line gives
    the frame, whether a face was found (and why not), its box, the move (none or one of the
    checkpoint's moves; stop says whether the closed loop would stop), its probability and every
    move's, and the verification threshold the APDC's checkpoint chose.  With --after, each
    line is the MR's reading of the trial instead: ratio, the whole move in trial moves, and what
    is left of it (a signed MR's: negative to go back past the start, or ask_again, when the trial's
    axis does not clear the face: then ask again with --off-axis-of).  A shell script or a ROS
    node can call this, or import occgen.robot.ActivePolicy (occgen.robot.onnx.OnnxPolicy without
    PyTorch).
    """
    if models is None and onnx_folder is None:
        raise click.UsageError("give the models: --models (the checkpoints) or --onnx (their export)")
    if onnx_folder is not None:  # with --models too, the checkpoint must be the one exported
        policy = OnnxPolicy(onnx_folder, upsample=upsample, checkpoint=models)
    else:
        policy = ActivePolicy(models, mr, device=device, upsample=upsample)
    if after is not None and off_axis_of is not None:
        raise click.UsageError("--off-axis-of picks a move from the frames; --after reads a trial: one at a time")
    before = _frames(frames)
    if after is None:
        for path in before:
            with open(path, "rb") as f:
                decision = policy.decide(f.read(), first_round=not later_round, off_axis_of=off_axis_of)
            click.echo(json.dumps({"frame": path, **decision.to_dict()}))
        return
    later = _frames(after)
    if len(later) != len(before):
        raise click.BadParameter(f"{len(before)} frames but {len(later)} after the trial: one after each", param_hint="--after")
    for path, next_path in zip(before, later):
        with open(path, "rb") as f, open(next_path, "rb") as g:
            distance = policy.after_trial(f.read(), g.read())
        click.echo(json.dumps({"frame": path, "after": next_path, **distance.to_dict()}))


@cli.command("export-models")
@config_options(ExportModelsConfig)
@output_options("recognizer.onnx, apdc.onnx, mr.onnx and policy.json")
@friendly_errors
def export_models(out, overwrite, **values):
    """Write the trained policy's three networks as ONNX, for a robot without PyTorch.

    The recognizer (the dlib port: from dlib's chip to the embedding and the APDC's map), the
    APDC and the MR, and policy.json last (what they are, the move set, the closed loop's rule,
    the verification threshold, every file's sha256).  occgen act --onnx OUT, or
    occgen.robot.onnx.OnnxPolicy(OUT), then runs on onnxruntime alone: pip install 'occgen[runtime]'.
    """
    cfg = build(ExportModelsConfig, values)
    record = api.run(cfg, out, overwrite=overwrite)
    click.echo(f"wrote {', '.join(record['files'])} and policy.json to {out} ({record['recognizer_id']}, "
               f"map {record['feature_map']}, moves {', '.join(record['class_names'])})")


@cli.command()
@config_options(SimulateConfig)
@output_options("the contact sheet simulate.png and simulate.json")
@friendly_errors
def simulate(out, overwrite, **values):
    """Play the robot's closed loop on occluded faces and draw what it did, step by step.

    Each face gets an occluder as Table II's probes do; the camera model moves the view. Each
    round the policy looks and picks a move; the camera makes a trial move of --step, the MR
    reads the two views, and the camera makes the rest; after the first round a move is kept
    only when the APDC's probability of none rises. simulate.png has a row for each face, every
    view with its decision; simulate.json the same, with each face's true way out.  --models
    takes the checkpoints' folder or an export-models folder (run without PyTorch).
    """
    cfg = build(SimulateConfig, values)
    record = api.run(cfg, out, overwrite=overwrite)
    moved = sum(any(s["what"] == "trial" for s in e["steps"]) for e in record["episodes"])
    click.echo(f"played {len(record['episodes'])} faces ({moved} moved); wrote {out}/simulate.png and simulate.json")


# ------------------------------------------------------------------------------------- inspect

@cli.command()
@click.argument("folder", type=Location(exists=True, file_okay=False))
@click.option("--rows", "n_rows", default=3, show_default=True, help="Sample rows to show.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of text.")
@click.option("--verify", is_flag=True, help="Check every shard against the manifest (rows, sha256, schema); "
              "exit 1 naming any that do not match.")
@friendly_errors
def inspect(folder, n_rows, as_json, verify):
    """Show an output folder: rows, shards, schema, counters and a few sample rows.

    A folder of files (eval's report, training's checkpoints, an export, a hub repository) shows
    each record it holds, the command that made it and the record's plain fields.
    """
    target = storage.folder(folder)
    if target.entry(formats.MANIFEST) is None and target.entry(formats.LEGACY_MANIFEST) is None:
        info = describe_records(folder, {s.record: (s.name, s.sidecars) for s in map(STAGES.get, STAGES.names())
                                         if s.record})
        if verify:
            raise click.UsageError("--verify checks the shards of a folder with a _manifest.json; "
                                   f"{folder} holds files, not shards")
    else:
        info = describe(folder, n_rows=n_rows, verify=verify)
    if as_json:
        click.echo(json.dumps(info, indent=2))
    else:
        click.echo(as_text(info))
    if verify and info.get("problems"):
        sys.exit(1)


# ---------------------------------------------------------------------------------------- demo

@cli.command()
@click.option("--out", default="demo-out", show_default=True, type=LocalPath(file_okay=False),
              help="Folder for every stage's output.")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(1, WORKERS_MAX), help="Worker processes.")
@click.option("--overwrite", is_flag=True, help="Replace outputs of an earlier demo made differently.")
@click.option("--quick", is_flag=True, help="Every stage on a few samples: a check that the pipeline works here "
              "(figures not worth reading). Use a fresh --out, or --overwrite.")
@click.option("--recognizer", default=None, metavar="NAME",
              help="dlib or sface: the frozen recognizer the direction classifier reads and eval verifies with "
                   "(default: occgen's default recognizer).")
@click.option("--occlusion-of", default="image", show_default=True, type=click.Choice(MEASURES),
              help="What the scenes' and the tables' occlusion is a fraction of: the whole crop (eval's default, "
                   "under which Table I takes the paper's shape, every stage's default) or the face region.")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(0, SEED_MAX),
              help="Seed of every stage: the scenes, the trial moves, the models' training and the probes.")
@click.option("--precision", default="auto", show_default=True, type=click.Choice(["auto", "fp32", "bf16"]),
              help="Arithmetic of the recognizer, the training and the evaluation: auto (bf16 where the CPU or "
                   "GPU computes it natively, else fp32), fp32 or bf16. Recorded in every checkpoint and report; "
                   "the documented figures are fp32.")
@click.option("--moves", default="axis", show_default=True, type=click.Choice(["axis", "diagonal"]),
              help="The camera moves of the scenes and the models: axis (the paper's left, right, up, down) or "
                   "diagonal (those and the four diagonals).")
@click.option("--occluders", default="1", show_default=True, metavar="N|A-B",
              help="Objects per occluded scene and per probe, N or a range A-B (at most 3), each from its own "
                   "side.")
@click.option("--compare-mr", is_flag=True,
              help="Train a second MR on trials along the label (mr_label.pt) and evaluate it beside the first on "
                   "the same probes (Table II's row APDC + the second MR).")
@friendly_errors
def demo(out, workers, overwrite, quick, recognizer, occlusion_of, seed, precision, moves, occluders, compare_mr):
    """Run the pipeline on the small sample that occgen ships, into OUT.

    extract (train and val objects) -> compose 600 scenes -> render pairs -> embed x_t with
    the recognizer -> train the direction classifier and the movement regressor -> eval: face
    verification on the two people held out, with and without active perception (Tables I and
    II, into OUT/eval).  Runs again on the same folder resume (and keep trained checkpoints, and
    the report when its models, objects, pairs and config are the same); every output folder,
    OUT/eval and OUT itself (the models) included, opens with `occgen inspect`.
    """
    start = time.perf_counter()
    bars = Bars()
    try:
        result = run_demo(out, workers=workers, overwrite=overwrite, quick=quick, recognizer=recognizer,
                          occlusion_of=occlusion_of, seed=seed, precision=precision, moves=moves,
                          occluders=counts_text(None, None, occluders), compare_mr=compare_mr, progress=bars,
                          log=click.echo)
    finally:
        bars.close()
    click.echo("seconds by step: " + ", ".join(f"{k} {v:.1f}" for k, v in result.seconds.items() if k != "total"))
    click.echo(f"demo finished in {time.perf_counter() - start:.1f}s; outputs under {result.out}/")
    for name in result.manifests:
        click.echo(f"  {result.out / name}")
    for name in ("apdc.pt", "mr.pt", "mr_label.pt"):
        if (result.out / name).is_file():
            click.echo(f"  model: {result.out / name} (with its .metrics.json)")
    if (result.out / "eval" / "report.md").is_file():
        click.echo(f"  eval: {result.out / 'eval'} (report.md, report.json, accuracy.png, roc.png)")
    for sheet in result.sheets:
        click.echo(f"  preview: {sheet}")
    cache = result.out / ".cache"
    if cache.is_dir():
        size = sum(p.stat().st_size for p in cache.rglob("*") if p.is_file())
        click.echo(f"  cache: {cache} ({size / 1e6:.0f} MB: training's decoded arrays, the APDC's maps and the MR's views; made again when "
                   "missing: safe to delete)")
    click.echo(f"every folder opens with: occgen inspect {result.out / 'pairs'}")


if __name__ == "__main__":  # pragma: no cover
    cli()

