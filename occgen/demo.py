"""The demo: the pipeline run on the sample that occgen ships (``occgen/sample``)."""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Callable

from .compose import ComposeConfig, compose
from .objects import ExtractConfig, extract
from .preview import write_sheet
from .render import RenderConfig, render


def sample_dir() -> Path:
    return Path(str(resources.files("occgen.sample")))


#: people whose faces the demo keeps out of training, for evaluation
EVAL_IDENTITIES = ("George_W_Bush", "Tony_Blair")


@dataclass
class DemoResult:
    out: Path
    manifests: dict
    sheets: list


def run_demo(out: str | Path, *, workers: int = 1, overwrite: bool = False,
             progress_factory: Callable[[str, str], object] | None = None,
             log: Callable[[str], None] = lambda s: None) -> DemoResult:
    """Run every stage on the shipped sample into ``out``; return the manifests by stage.

    ``progress_factory(unit, desc)`` returns a progress object with ``set_total`` and
    ``__call__(n)`` (as the CLI's bars do), or None for no progress.
    """
    out = Path(out)
    sample = sample_dir()
    manifests = {}

    def stage(name, unit, fn, cfg, out_dir):
        bar = progress_factory(unit, name) if progress_factory else None
        result = fn(cfg, str(out_dir), workers=workers, overwrite=overwrite, command=f"occgen demo ({name})",
                    progress=bar, on_plan=bar.set_total if bar else None)
        if bar:
            bar.close()
        return result

    for split in ("train", "val"):
        cfg = ExtractConfig(annotations=str(sample / "coco" / f"instances_{split}2017.json"),
                            images=str(sample / "coco" / "images"), split=split)
        manifests[f"objects_{split}"] = stage(f"extract {split}", "photo", extract, cfg, out / f"objects_{split}")
        c = manifests[f"objects_{split}"]["counters"]
        log(f"objects_{split}: kept {c['kept']} of {c['instances']} instances")

    ccfg = ComposeConfig(faces=str(sample / "faces"), objects=str(out / "objects_train"), num=600, seed=0,
                         exclude_identities=EVAL_IDENTITIES, samples_per_shard=200)
    manifests["scenes"] = stage("compose", "sample", compose, ccfg, out / "scenes")
    log("scenes: " + ", ".join(f"{k} {v}" for k, v in manifests["scenes"]["counters"]["labels"].items()))
    manifests["pairs"] = stage("render", "scene", render, RenderConfig(scenes=str(out / "scenes"), seed=0),
                               out / "pairs")
    log(f"pairs: {manifests['pairs']['rows']} rows")
    sheets = [write_sheet(str(out / "scenes"), str(out / "scenes_preview.png"), n=64),
              write_sheet(str(out / "pairs"), str(out / "pairs_preview.png"), n=24)]
    return DemoResult(out=out, manifests=manifests, sheets=sheets)
