"""Write the small folders that ``tests/runtime/test_legacy_folders.py`` reads and resumes: one
of each table (objects, scenes, pairs, features), each made from the one before by the occgen of
the day, on a part of the shipped sample.  Paths in the manifests are written as ``@ROOT@``; every
file has the modification time ``MTIME``, so that the input fingerprints the manifests record hold
again where the test lays the folders out.

Run it with the occgen whose folders a later occgen must still read, before a change to the
layout or the manifest:

    python tests/data/legacy/make.py
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
SAMPLE = HERE.parents[2] / "occgen" / "sample"
MTIME = 1_750_000_000 * 10**9
PHOTOS = ["000000017627.jpg", "000000181666.jpg"]
PEOPLE = ["Ariel_Sharon", "Colin_Powell", "Tony_Blair"]
TABLES = ("objects", "scenes", "pairs", "features")


def inputs(root: Path) -> None:
    """The inputs the folders were made from, laid out under ``root`` with the fixed times."""
    coco = json.loads((SAMPLE / "coco" / "instances_train2017.json").read_text())
    images = [im for im in coco["images"] if im["file_name"] in PHOTOS]
    ids = {im["id"] for im in images}
    coco.update(images=images, annotations=[a for a in coco["annotations"] if a["image_id"] in ids])
    (root / "coco" / "images").mkdir(parents=True)
    (root / "coco" / "instances.json").write_text(json.dumps(coco))
    for name in PHOTOS:
        shutil.copyfile(SAMPLE / "coco" / "images" / name, root / "coco" / "images" / name)
    for person in PEOPLE:
        shutil.copytree(SAMPLE / "faces" / person, root / "faces" / person)
    settle(root)


def settle(root: Path) -> None:
    for path in [root, *root.rglob("*")]:
        os.utime(path, ns=(MTIME, MTIME))


def commands(root: Path) -> dict[str, list[str]]:
    return {
        "objects": ["extract", "--annotations", f"{root}/coco/instances.json", "--images", f"{root}/coco/images",
                    "--photos-per-shard", "1", "--out", f"{root}/objects"],
        "scenes": ["compose", "--faces", f"{root}/faces", "--objects", f"{root}/objects", "--num", "4",
                   "--samples-per-shard", "2", "--seed", "0", "--cache-dir", f"{root}/cache", "--out", f"{root}/scenes"],
        "pairs": ["render", "--scenes", f"{root}/scenes", "--trials", "1", "--out", f"{root}/pairs"],
        "features": ["embed", "--pairs", f"{root}/pairs", "--recognizer", "dlib", "--precision", "fp32",
                     "--batch-size", "4", "--out", f"{root}/features"],
    }


def main() -> None:
    root = Path(tempfile.mkdtemp(prefix="occgen-legacy-"))
    inputs(root)
    occgen = str(Path(sys.executable).with_name("occgen"))
    for table, args in commands(root).items():
        subprocess.run([occgen, "--progress", "none", *args], check=True, stdout=subprocess.DEVNULL)
        settle(root / table)  # the next stage fingerprints these times
    for table in TABLES:
        target = HERE / table
        if target.exists():
            shutil.rmtree(target)
        shutil.copytree(root / table, target, ignore=shutil.ignore_patterns(".occgen.lock"))
        for name in ("_manifest.json", "_README.md", ".huggingface.yaml"):
            if (target / name).exists():
                (target / name).write_text((target / name).read_text().replace(str(root), "@ROOT@"))
    shutil.rmtree(root)


if __name__ == "__main__":
    main()
