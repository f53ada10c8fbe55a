"""The WebDataset recipes of docs/datasets.md against the decode floor.

    python bench/bench_webdataset_loader.py [--num 2000] [--rounds 3]

Composes ``--num`` scenes from the shipped sample, renders their pairs (3 trials each) and exports
them with ``occgen export --format webdataset``, then reads (x_t, x_t+1, ratio) of every trial
row in one run, best of ``--rounds`` interleaved rounds, batch 64, no loader workers:

* floor: the same JPEG bytes, already in memory, decoded in a loop by occgen's decoder, and the
  ratio read from the sample's JSON;
* the PIL recipe: ``wds.WebDataset(...).select(...).map(decoded)`` with ``PIL.Image.open`` per
  view, through a DataLoader (how the docs read it before);
* the occgen decoder: ``.decode(decode_image)`` then ``.to_tuple(...)``, through a DataLoader;
* the occgen decoder, batched in the pipeline: ``.batched(64)`` with the loader's ``batch_size=None``;
* only the two views decoded: ``.to_tuple(...)`` first, then ``decode_image`` in ``.map_tuple``
  (a pairs sample also holds the target view, which ``.decode`` decodes too);
* the tar read alone (webdataset's iteration, nothing decoded): what the format itself costs.

Each figure is rows per second with its ratio to the floor.
"""

from __future__ import annotations

import glob
import io
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.bench_dataloader import make_pairs  # noqa: E402
from bench.timing import interleaved_best, rates_table, rows_and_rounds, scratch  # noqa: E402
from occgen.models.device import cpu_description  # noqa: E402


def main() -> None:
    args = rows_and_rounds(__doc__)

    import numpy as np
    import torch
    import webdataset as wds
    from PIL import Image
    from torch.utils.data import DataLoader

    from occgen.core import imageio
    from occgen.formats.webdataset import decode_image
    from occgen.stages.export import export

    torch.set_num_threads(1)
    with scratch("wds") as tmp:
        pairs = make_pairs(tmp, args.num)
        export(str(pairs), str(tmp / "wds"), format="webdataset")
        tars = sorted(glob.glob(str(tmp / "wds" / "shard-*.tar")))
        held = [s for s in wds.WebDataset(tars, shardshuffle=False) if "next_image.jpg" in s]
        rows = len(held)

        def floor():
            n = 0
            for s in held:
                for key in ("image.jpg", "next_image.jpg"):
                    torch.from_numpy(imageio.decode_any(s[key]).transpose(2, 0, 1))
                json.loads(s["json"])["ratio"]
                n += 1
            return n

        def pil_recipe():
            def decoded(sample):
                view = lambda key: torch.from_numpy(np.array(Image.open(io.BytesIO(sample[key])))).permute(2, 0, 1)  # noqa: E731
                return view("image.jpg"), view("next_image.jpg"), json.loads(sample["json"])["ratio"]

            data = wds.WebDataset(tars, shardshuffle=False).select(lambda s: "next_image.jpg" in s).map(decoded)
            return sum(len(r) for _, _, r in DataLoader(data, batch_size=64))

        def occgen_decoder():
            data = (wds.WebDataset(tars, shardshuffle=False).select(lambda s: "next_image.jpg" in s)
                    .decode(decode_image).to_tuple("image.jpg", "next_image.jpg", "json")
                    .map_tuple(None, None, lambda meta: meta["ratio"]))
            return sum(len(r) for _, _, r in DataLoader(data, batch_size=64))

        def views_only():
            view = lambda data: decode_image("jpg", data)  # noqa: E731
            data = (wds.WebDataset(tars, shardshuffle=False).select(lambda s: "next_image.jpg" in s)
                    .to_tuple("image.jpg", "next_image.jpg", "json")
                    .map_tuple(view, view, lambda meta: json.loads(meta)["ratio"]))
            return sum(len(r) for _, _, r in DataLoader(data, batch_size=64))

        def tar_only():
            return sum(1 for s in wds.WebDataset(tars, shardshuffle=False) if "next_image.jpg" in s)

        def batched():
            data = (wds.WebDataset(tars, shardshuffle=False).select(lambda s: "next_image.jpg" in s)
                    .decode(decode_image).to_tuple("image.jpg", "next_image.jpg", "json")
                    .map_tuple(None, None, lambda meta: meta["ratio"]).batched(64))
            return sum(len(r) for _, _, r in DataLoader(data, batch_size=None))

        ways = {"floor (the bytes in memory, decoded in a loop)": floor, "PIL recipe (.map, PIL per view)": pil_recipe,
                "occgen decoder (.decode(decode_image))": occgen_decoder,
                "occgen decoder, .batched(64) in the pipeline": batched,
                "only the two views decoded (.to_tuple, then decode_image in .map_tuple)": views_only,
                "the tar read alone, nothing decoded": tar_only}
        best = interleaved_best(ways, args.rounds, rows)
        print(f"CPU: {cpu_description()}; {rows} trial rows (x_t, x_t+1, ratio), batch 64, 0 loader workers")
        print("\n".join(rates_table(best, rows, "of the floor")))


if __name__ == "__main__":
    main()
