"""The demo: the pipeline run on the sample that occgen ships (``occgen/sample``)."""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Callable

from .objects import ExtractConfig, extract


def sample_dir() -> Path:
    return Path(str(resources.files("occgen.sample")))


@dataclass
class DemoResult:
    out: Path
    manifests: dict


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
    for split in ("train", "val"):
        cfg = ExtractConfig(annotations=str(sample / "coco" / f"instances_{split}2017.json"),
                            images=str(sample / "coco" / "images"), split=split)
        bar = progress_factory("photo", f"extract {split}") if progress_factory else None
        manifests[f"objects_{split}"] = extract(
            cfg, str(out / f"objects_{split}"), workers=workers, overwrite=overwrite,
            command=f"occgen demo (extract --split {split})",
            progress=bar, on_plan=bar.set_total if bar else None)
        if bar:
            bar.close()
        c = manifests[f"objects_{split}"]["counters"]
        log(f"objects_{split}: kept {c['kept']} of {c['instances']} instances")
    return DemoResult(out=out, manifests=manifests)
