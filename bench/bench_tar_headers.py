"""What a float modification time costs a WebDataset tar: the same samples written with
``mtime=0.0`` (every member gets a PAX header, as occgen's export wrote them before) and with
``mtime=0`` (as it writes them now), then iterated with ``wds.WebDataset``.

    python bench/bench_tar_headers.py [--num 1000] [--rounds 5]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.bench_dataloader import make_pairs  # noqa: E402
from bench.timing import rows_and_rounds, scratch  # noqa: E402
from occgen.models.device import cpu_description  # noqa: E402


def main() -> None:
    args = rows_and_rounds(__doc__, num=1000, rounds=5)
    import webdataset as wds

    from occgen.stages.export import export

    with scratch("tar") as tmp:
        pairs = make_pairs(tmp, args.num)
        export(str(pairs), str(tmp / "wds"), format="webdataset")
        tars = sorted(str(p) for p in (tmp / "wds").glob("shard-*.tar"))
        samples = [{k: v for k, v in s.items() if k == "__key__" or not k.startswith("__")}
                   for s in wds.WebDataset(tars, shardshuffle=False)]
        print(f"CPU: {cpu_description()}; {len(samples)} pairs samples; best of {args.rounds}")
        for name, mtime in (("float mtime (before)", 0.0), ("int mtime (now)", 0)):
            path = tmp / f"{type(mtime).__name__}.tar"
            with open(path, "wb") as f:
                writer = wds.TarWriter(f, encoder=False, mtime=mtime)
                for s in samples:
                    writer.write(s)
                writer.close()
            best = float("inf")
            for _ in range(args.rounds):
                t = time.perf_counter()
                assert sum(1 for _ in wds.WebDataset([str(path)], shardshuffle=False)) == len(samples)
                best = min(best, time.perf_counter() - t)
            print(f"| {name} | {best:.3f} s | {path.stat().st_size / 1e6:.1f} MB |")


if __name__ == "__main__":
    main()
