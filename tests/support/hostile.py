"""What the tests of hostile and careless use share: the sample's COCO files, a folder's state
seen without following anything, a copy of the sample objects, extract through the CLI, and the
one line a refused command prints."""

import os
import shutil
from pathlib import Path

from occgen import formats, storage

from conftest import SAMPLE, run_cli

TRAIN = SAMPLE / "coco" / "instances_train2017.json"
IMAGES = SAMPLE / "coco" / "images"


def state(folder: Path) -> dict:
    """Every entry of ``folder`` (not followed), with what identifies its content; occgen's lock
    file, which every run writes its owner into, aside."""
    out = {}
    for p in sorted(folder.iterdir()):
        if p.name == storage.LOCK and p.is_file() and not p.is_symlink() and p.stat().st_nlink == 1:
            continue
        if p.is_symlink():
            out[p.name] = ("link", os.readlink(p))
        elif p.is_dir():
            out[p.name] = ("dir", tuple(sorted((q.name, q.read_bytes()) for q in p.iterdir())))
        elif p.is_file():
            out[p.name] = ("file", p.read_bytes())
        else:
            out[p.name] = ("special",)
    return out


def objects_copy(sample_objects, tmp_path, name="objects"):
    out = tmp_path / name
    shutil.copytree(sample_objects, out)
    return out, formats.read_manifest(out)["config"]


def run_extract(cfg, out, *extra, check=False, **kwargs):
    return run_cli("extract", "--annotations", cfg["annotations"], "--images", cfg["images"], "--out", out, *extra,
                   check=check, **kwargs)


def one_line(proc):
    """The last line a refused command printed, which must be its only word (no traceback)."""
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.strip().splitlines() if line.strip()]
    return lines[-1]


def compose_scenes(objects, out, seed, num=60):
    """A scenes folder composed through the CLI from the sample faces."""
    run_cli("compose", "--faces", SAMPLE / "faces", "--objects", objects, "--out", out, "--num", num,
            "--seed", seed, "--samples-per-shard", 30)
    return out


def lfw_list(path, rows, header="10\t1"):
    """An LFW pair list of ``rows`` under ``header``, written at ``path``."""
    path.write_text("\n".join([header] + rows) + "\n")
    return path
