"""Draw docs/occlusion-measures.png: the same faces, occluded by the same objects from the same side,
at 30, 45 and 60 percent of the face region and of the whole crop.

    python scripts/gen_occlusion_sheet.py [--out docs/occlusion-measures.png]

Objects are the shipped sample's val split (extracted into a temporary folder); the faces are the
shipped sample's first photo of each of three people.  Each probe is drawn as ``occgen eval``
draws its probes, with compose's default settings for the measure.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

LEVELS = (0.3, 0.45, 0.6)
PEOPLE = ("Colin_Powell", "Tony_Blair", "Hugo_Chavez")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "occlusion-measures.png"))
    args = ap.parse_args()

    from occgen import storage
    from occgen.core import imageio
    from occgen.demo import sample_dir
    from occgen.evaluation.active import make_probe
    from occgen.evaluation.probes import Objects
    from occgen.sim import camera
    from occgen.stages.compose import ComposeConfig
    from occgen.stages.extract import ExtractConfig, extract
    from occgen.stages.preview import caption, grid

    sample = sample_dir()
    with tempfile.TemporaryDirectory() as tmp:
        extract(ExtractConfig(annotations=str(sample / "coco" / "instances_val2017.json"),
                              images=str(sample / "coco" / "images"), split="val"), f"{tmp}/objects")
        objects = Objects(f"{tmp}/objects", "val", f"{tmp}/cache")
        tiles = []
        for k, person in enumerate(PEOPLE):
            face = imageio.decode_rgb(sorted((sample / "faces" / person).glob("*.jpg"))[0].read_bytes())
            for of in ("region", "image"):
                cfg = ComposeConfig(faces="faces", objects="objects", num=1, occlusion_of=of, object_split="val")
                for level in LEVELS:
                    probe = make_probe(face, level, np.random.default_rng([7, k]), cfg, objects)
                    view = camera.view(probe.scene, with_mask=False)[0]
                    tiles.append(caption(view, [f"{level:.0%} of the {'crop' if of == 'image' else 'region'}",
                                                f"covers {probe.occlusion:.0%}"],
                                         (40, 110, 210) if of == "region" else (200, 90, 30)))
    storage.write_whole(args.out, imageio.encode_png(grid(tiles, 2 * len(LEVELS)), level=9))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
