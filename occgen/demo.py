"""The demo: the pipeline run on the sample that occgen ships (``occgen/sample``)."""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Callable

from . import train as training
from .api import run
from .core.errors import ConfigError
from .core.progress import Progress, named
from .evaluation import evaluate as evaluation
from .evaluation.protocols import write_lfw_pairs
from .formats import LEGACY_MANIFEST, MANIFEST, folder_fingerprint
from .models.recognizers import DEFAULT, OFFLINE
from .stages.compose import ComposeConfig
from .stages.embed import EmbedConfig
from .stages.extract import ExtractConfig
from .stages.preview import write_sheet
from .stages.render import RenderConfig
from .storage import OutputConflict, write_whole


def sample_dir() -> Path:
    return Path(str(resources.files("occgen.sample")))


#: people whose faces the demo keeps out of training, for evaluation
EVAL_IDENTITIES = ("George_W_Bush", "Tony_Blair")


def _check_demo_folder(out: Path) -> None:
    """Refuse a demo folder that is, or lies inside, a stage's output folder: the demo writes its
    own folders in it, which would land among that folder's shards."""
    resolved = out.resolve()
    for folder in (resolved, *resolved.parents):
        if (folder / MANIFEST).is_file() or (folder / LEGACY_MANIFEST).is_file():
            raise OutputConflict(f"{out} {'is' if folder == resolved else 'lies inside'} an occgen output folder "
                                 f"({folder}); the demo needs a folder of its own")


@dataclass
class DemoResult:
    out: Path
    manifests: dict
    sheets: list
    metrics: dict
    #: seconds each step took, in the order they ran (the whole run under ``total``)
    seconds: dict = field(default_factory=dict)


def run_demo(out: str | Path, *, workers: int = 1, overwrite: bool = False, train: bool = True, evaluate: bool = True,
             quick: bool = False, recognizer: str | None = None, occlusion_of: str = "image", seed: int = 0,
             precision: str = "auto", moves: str = "axis", occluders: tuple[int, int] = (1, 1), compare_mr: bool = False,
             progress: Progress | None = None, log: Callable[[str], None] = lambda s: None) -> DemoResult:
    """Run every stage on the shipped sample into ``out``; return the manifests by stage.

    ``progress`` (:mod:`occgen.core.progress`) is planned once for each piece of work of each step,
    named by the step (``extract train``, ``compose``, ...), or None for no progress.
    With ``train`` (the default) the demo goes on in the paper's order: embed x_t with
    ``recognizer`` (``dlib`` or ``sface``; by default :data:`occgen.models.recognizers.DEFAULT`), train
    the APDC, render trial moves the way the frozen APDC points (``pairs_apdc``), train the MR on
    those (``mr.pt``) and, with ``compare_mr``, one on trials along the label (``mr_label.pt``) to
    compare; and with ``evaluate`` it verifies pairs of the held-out people under occlusion
    (Tables I, II), both MRs on the same probes where there are two.
    ``occlusion_of`` says what the scenes' and the tables' occlusion is a share of: ``image`` (the
    whole crop, every stage's default) or ``region`` (the face region).
    ``seed`` seeds every stage (compose, render, training, the probes) and ``precision`` (auto,
    fp32, bf16) is the arithmetic of the recognizer, the training and the evaluation; both are
    recorded in every manifest, checkpoint and report.  ``moves`` (axis or diagonal) and
    ``occluders`` (a range of objects per scene) go to compose, and ``occluders`` to eval's probes.
    ``quick`` runs every stage on a few samples (a check that the pipeline works end to end, not a
    result to read).
    """
    out = Path(out)
    _check_demo_folder(out)
    recognizer = recognizer or DEFAULT
    if recognizer not in OFFLINE:
        raise ConfigError("recognizer", recognizer, f"must be one of {', '.join(OFFLINE)} for the demo")
    sample = sample_dir()
    manifests, metrics = {}, {}
    seconds: dict[str, float] = {}
    started = time.perf_counter()

    def timed(step, fn, *args, **kwargs):
        t = time.perf_counter()
        result = fn(*args, **kwargs)
        seconds[step] = round(seconds.get(step, 0.0) + time.perf_counter() - t, 2)
        return result

    def stage(name, cfg, out_dir):
        return timed(name, run, cfg, str(out_dir), workers=workers, overwrite=overwrite,
                     command=f"occgen demo ({name})", progress=named(progress, name))

    for split in ("train", "val"):
        cfg = ExtractConfig(annotations=str(sample / "coco" / f"instances_{split}2017.json"),
                            images=str(sample / "coco" / "images"), split=split)
        manifests[f"objects_{split}"] = stage(f"extract {split}", cfg, out / f"objects_{split}")
        c = manifests[f"objects_{split}"]["counters"]
        log(f"objects_{split}: kept {c['kept']} of {c['instances']} instances")

    ccfg = ComposeConfig(faces=str(sample / "faces"), objects=str(out / "objects_train"), num=120 if quick else 600,
                         seed=seed, exclude_identities=EVAL_IDENTITIES, samples_per_shard=40 if quick else 200,
                         occlusion_of=occlusion_of, moves=moves, occluders=occluders)
    manifests["scenes"] = stage("compose", ccfg, out / "scenes")
    log("scenes: " + ", ".join(f"{k} {v}" for k, v in manifests["scenes"]["counters"]["labels"].items()))
    manifests["pairs"] = stage("render", RenderConfig(scenes=str(out / "scenes"), seed=seed), out / "pairs")
    log(f"pairs: {manifests['pairs']['rows']} rows")
    if train:
        manifests["features"] = stage("embed", EmbedConfig(data=str(out / "pairs"), recognizer=recognizer,
                                                                  precision=precision), out / "features")
        epochs = dict({"epochs": 2} if quick else {}, seed=seed, precision=precision)
        acfg = training.ApdcConfig(data=str(out / "pairs"), features=str(out / "features"), **epochs)
        metrics["apdc"] = timed("train apdc", _train, "apdc", acfg, out, progress, log)
        # the paper's order: the MR learns from trial moves the way the frozen APDC points
        rcfg = RenderConfig(scenes=str(out / "scenes"), seed=seed, apdc=str(out / "apdc.pt"),
                            features=str(out / "features"))
        manifests["pairs_apdc"] = stage("render --apdc", rcfg, out / "pairs_apdc")
        c = manifests["pairs_apdc"]["counters"]
        log(f"pairs_apdc: {manifests['pairs_apdc']['rows']} rows; the APDC pointed the wrong way for "
            f"{c['apdc_wrong']} of {c['occluded_scenes']} occluded scenes and saw none on {c['apdc_none']}")
        metrics["mr"] = timed("train mr", _train, "mr", training.MrConfig(data=str(out / "pairs_apdc"), **epochs),
                              out, progress, log)
        if compare_mr:
            metrics["mr_label"] = timed("train mr (label trials)", _train, "mr",
                                        training.MrConfig(data=str(out / "pairs"), **epochs), out, progress, log,
                                        name="mr_label")
        if evaluate:
            metrics["eval"] = timed("eval", _evaluate, out, sample, progress, log, overwrite,
                                    40 if quick else None, recognizer, occlusion_of, seed, precision, occluders,
                                    compare_mr)
    sheets = timed("preview", lambda: [write_sheet(str(out / "scenes"), str(out / "scenes_preview.png"), n=64),
                                       write_sheet(str(out / "pairs"), str(out / "pairs_preview.png"), n=24)])
    seconds["total"] = round(time.perf_counter() - started, 2)
    return DemoResult(out=out, manifests=manifests, sheets=sheets, metrics=metrics, seconds=seconds)


def _evaluate(out: Path, sample: Path, progress, log, overwrite: bool, max_pairs: int | None,
              recognizer: str, occlusion_of: str, seed: int = 0, precision: str = "auto",
              occluders: tuple[int, int] = (1, 1), compare_mr: bool = False) -> dict:
    """Tables I and II on pairs of the people the models never saw, occluded by val objects."""
    pairs = out / "eval_pairs.txt"
    write_lfw_pairs(str(pairs), str(sample / "faces"), list(EVAL_IDENTITIES), seed=0)
    cfg = evaluation.EvalConfig(protocol="lfw", pairs=str(pairs), images=str(sample / "faces"),
                                objects=str(out / "objects_val"), apdc=str(out / "apdc.pt"), mr=str(out / "mr.pt"),
                                compare_mr=str(out / "mr_label.pt") if compare_mr else None, max_pairs=max_pairs,
                                recognizer=recognizer,
                                occlusion_of=occlusion_of, seed=seed, precision=precision, occluders=occluders)
    # what the report is made from: a resume whose models, objects, pairs and config are all the same
    # keeps the report an earlier run made, as it keeps the checkpoints
    made_from = {"config": json.loads(json.dumps(cfg.to_dict())), "objects_val": folder_fingerprint(cfg.objects),
                 "pairs": hashlib.sha256(pairs.read_bytes()).hexdigest(),
                 **{name: hashlib.sha256((out / name).read_bytes()).hexdigest()
                    for name in ("apdc.pt", "mr.pt", "mr_label.pt") if name != "mr_label.pt" or compare_mr}}
    record, report_file = out / "eval_made_from.json", out / "eval" / "report.json"
    if not overwrite and record.is_file() and report_file.is_file():
        try:
            if json.loads(record.read_text()) == made_from:
                log(f"eval: kept {report_file} from an earlier run (the same models, objects, pairs and config)")
                log((out / "eval" / "report.md").read_text())
                return json.loads(report_file.read_text())
        except (OSError, ValueError):
            pass  # an unreadable record: the report is made again
    record.unlink(missing_ok=True)
    report = run(cfg, str(out / "eval"), progress=progress, overwrite=overwrite, log=log)
    write_whole(record, (json.dumps(made_from, indent=1) + "\n").encode())
    log((out / "eval" / "report.md").read_text())
    return report


def _train(kind: str, cfg, out: Path, progress, log, name: str | None = None) -> dict:
    """Train one model of the demo into ``out/NAME.pt``, or keep the checkpoint an earlier run made
    from the same data."""
    name = name or kind
    path = out / f"{name}.pt"
    folders = [cfg.data] + ([cfg.features] if kind == "apdc" else [])
    if training.is_current(str(path), kind, cfg.to_dict(), *folders):
        metrics = training.load_checkpoint(str(path), kind)["metrics"]
        log(f"{name}: kept {path} from an earlier run")
    else:  # as train's command runs: the models folder's lock is held
        metrics = run(cfg, str(out), overwrite=True, progress=progress, name=name, beside_inputs=True)
    if kind == "apdc":
        log(f"apdc on the recognizer's feature map {metrics['feature_map']}: val accuracy {metrics['val_accuracy']:.3f} "
            f"(embedding-only head {metrics['embedding_head']['val_accuracy']:.3f}, constant "
            f"{metrics['constant_accuracy']:.3f}), people held out: {', '.join(metrics['val_identities'])}")
    else:
        log(f"{name} on {Path(cfg.data).name}: val MAE {metrics['val_mae']:.3f} (constant {metrics['constant']['val_mae']:.3f}), "
            f"median error of the implied move {metrics['median_move_error']:.3f}")
    return metrics
