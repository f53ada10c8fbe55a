"""Rebuild the sample that occgen ships for its demo (occgen/sample/) from the real data in
../shared/data.  Run from the repository root: python scripts/make_sample.py
"""

import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
OUT = ROOT / "occgen" / "sample"

COCO_PHOTOS = {
    "train": [181666, 17627, 458054, 296649, 184791, 252219, 463730, 491497],
    "val": [444010, 516168, 475546],
}


def coco_subset() -> None:
    (OUT / "coco" / "images").mkdir(parents=True, exist_ok=True)
    for split, ids in COCO_PHOTOS.items():
        src = json.loads((SHARED / "coco-tiny" / "source_splits" / f"instances_{split}2017.json").read_text())
        keep = set(ids)
        images = [im for im in src["images"] if im["id"] in keep]
        anns = [a for a in src["annotations"] if a["image_id"] in keep]
        used = {a["category_id"] for a in anns}
        subset = {"info": src.get("info", {}), "licenses": src.get("licenses", []), "images": images,
                  "annotations": anns, "categories": src["categories"]}
        (OUT / "coco" / f"instances_{split}2017.json").write_text(json.dumps(subset))
        for im in images:
            shutil.copy(SHARED / "coco-tiny" / "images" / im["file_name"], OUT / "coco" / "images" / im["file_name"])
        print(f"{split}: {len(images)} photos, {len(anns)} instances, {len(used)} categories")




def aligned_faces() -> None:
    """The lfw-10x10 photos aligned to the ArcFace 112x112 crop by occgen's own aligner (dlib)."""
    sys.path.insert(0, str(ROOT))
    from occgen.core import imageio
    from occgen.inputs.faces import align

    src = SHARED / "lfw-10x10"
    n = 0
    for photo in sorted(src.glob("*/*.jpg")):
        face = align.align(imageio.decode_rgb(photo.read_bytes()))
        dst = OUT / "faces" / photo.parent.name / photo.name
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_bytes(imageio.encode_jpeg(face, 95))
        n += 1
    print(f"faces: {n} aligned crops")


if __name__ == "__main__":
    coco_subset()
    aligned_faces()
