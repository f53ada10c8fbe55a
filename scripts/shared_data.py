"""The real sample data the tests and benchmarks read (``../shared/data``): fetch it from its public
sources, or check a copy, each group against the digest recorded in ``scripts/shared_data.json``.

    python scripts/shared_data.py check [DIR]     # default: ../shared/data beside the repository
    python scripts/shared_data.py fetch [DIR]     # download what is missing or differs, then check
    python scripts/shared_data.py record [DIR]    # write the digests of DIR (after a change of the data)

Every group comes from a public GitHub repository at a fixed commit (``SOURCES.md``, which ``fetch``
writes beside the data, gives each one's origin and licence):

* ``coco-tiny/``: super-gradients' test fixture ``tests/data/tinycoco`` (38 COCO-2017 photos and
  their train and val annotation files), with ``annotations.json`` their merge (every image,
  annotation and category, ids kept);
* ``protocols/``: the official LFW ``pairs.txt`` and a CPLFW pair list;
* ``lfw-dev-fold10/`` and ``lfw-dev-folds3-9/``: folds 10 and 3 to 9 of ``pairs.txt`` (fold 10
  regrouped as ten folds of 30, folds 3-9 under the header ``7 300``) and the deep-funneled photos
  their pairs name;
* ``lfw-train/``: every deep-funneled photo of the LFW people that no line of ``pairs.txt`` names
  and that are not in ``lfw-10x10/``;
* ``lfw-10x10/``: ten LFW people with ten photos each, and ``labels.csv``.

A group's digest is the sha256 of its sorted listing, one ``path<TAB>sha256-of-the-file`` line a
file: a copy that passes ``check`` holds exactly the recorded files, byte for byte.  The network is
needed only by ``fetch``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT.parent / "shared" / "data"
DIGESTS = Path(__file__).with_name("shared_data.json")

#: (repository, commit) of each source
COCO = ("Deci-AI/super-gradients", "e0ccacf8")
LFW = ("umass-vis-lfw/umass-vis-lfw.github.io", "2a620cd8")
CPLFW = ("mobilesec/reduced-embeddings-analysis-icprs", "577b0a4e")
TEN = ("krasserm/face-recognition", "363e4ec0")
GROUPS = ("coco-tiny", "protocols", "lfw-dev-fold10", "lfw-dev-folds3-9", "lfw-train", "lfw-10x10")


# ------------------------------------------------------------------------------------ digests

def listing(folder: Path) -> list[str]:
    """``path<TAB>sha256`` of every file under ``folder``, sorted."""
    lines = []
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        lines.append(f"{path.relative_to(folder).as_posix()}\t{hashlib.sha256(path.read_bytes()).hexdigest()}")
    return lines


def digest(folder: Path) -> dict:
    lines = listing(folder)
    return {"files": len(lines), "sha256": hashlib.sha256(("\n".join(lines) + "\n").encode()).hexdigest()}


def check(root: Path) -> list[str]:
    """The groups of ``root`` that are missing or differ from their recorded digests, in words."""
    want = json.loads(DIGESTS.read_text())
    problems = []
    for group in GROUPS:
        folder = root / group
        if not folder.is_dir():
            problems.append(f"{group}: missing")
            continue
        got = digest(folder)
        if got != want[group]:
            problems.append(f"{group}: {got['files']} files, digest {got['sha256'][:16]}; recorded "
                            f"{want[group]['files']} files, {want[group]['sha256'][:16]}")
    return problems


# ------------------------------------------------------------------------- what each group is

def merged_annotations(train: dict, val: dict) -> dict:
    """COCO's train and val annotation files as one: every image, annotation and category (once),
    ids kept; ``info`` and ``licenses`` from the train file."""
    categories = {c["id"]: c for c in train["categories"] + val["categories"]}
    return {**{k: v for k, v in train.items() if k not in ("images", "annotations", "categories")},
            "images": train["images"] + val["images"], "annotations": train["annotations"] + val["annotations"],
            "categories": [categories[k] for k in sorted(categories)]}


def lfw_folds(pairs_text: str) -> list[tuple[list[str], list[str]]]:
    """The official ``pairs.txt`` as its ten folds, each (matched lines, mismatched lines)."""
    lines = pairs_text.splitlines()
    folds, per = (int(x) for x in lines[0].split())
    body = lines[1:]
    return [(body[2 * per * k:2 * per * k + per], body[2 * per * k + per:2 * per * (k + 1)]) for k in range(folds)]


def fold10_pairs(pairs_text: str) -> str:
    """Fold 10 regrouped as ten folds of 30: fold k is matched lines 30k..30k+29, then mismatched
    lines 30k..30k+29, the lines unchanged."""
    matched, mismatched = lfw_folds(pairs_text)[9]
    out = ["10\t30"]
    for k in range(10):
        out += matched[30 * k:30 * k + 30] + mismatched[30 * k:30 * k + 30]
    return "\n".join(out) + "\n"


def folds3_9_pairs(pairs_text: str) -> str:
    """Folds 3 to 9, each fold's 300 matched then 300 mismatched lines unchanged, under ``7 300``."""
    out = ["7\t300"]
    for matched, mismatched in lfw_folds(pairs_text)[2:9]:
        out += matched + mismatched
    return "\n".join(out) + "\n"


def named_photos(pairs_text: str) -> set[str]:
    """``Name/Name_NNNN.jpg`` of every photo a pairs file names."""
    photos = set()
    for line in pairs_text.splitlines()[1:]:
        f = line.split("\t")
        if len(f) == 3:
            photos |= {f"{f[0]}/{f[0]}_{int(f[1]):04d}.jpg", f"{f[0]}/{f[0]}_{int(f[2]):04d}.jpg"}
        elif len(f) == 4:
            photos |= {f"{f[0]}/{f[0]}_{int(f[1]):04d}.jpg", f"{f[2]}/{f[2]}_{int(f[3]):04d}.jpg"}
    return photos


def named_people(pairs_text: str) -> set[str]:
    return {p.split("/")[0] for p in named_photos(pairs_text)}


# --------------------------------------------------------------------------------- the network

def _get(url: str, tries: int = 4) -> bytes:
    for attempt in range(tries):
        try:
            with urllib.request.urlopen(urllib.request.Request(url, headers={"User-Agent": "occgen"}), timeout=60) as r:
                return r.read()
        except OSError:
            if attempt == tries - 1:
                raise
            time.sleep(2 ** attempt)
    raise AssertionError("unreachable")


class Repo:
    """A public GitHub repository at one commit: its files and their bytes."""

    def __init__(self, name: str, commit: str):
        self.name = name
        self.sha = json.loads(_get(f"https://api.github.com/repos/{name}/commits/{commit}"))["sha"]
        self._tree = None

    def files(self, under: str) -> list[str]:
        if self._tree is None:
            tree = json.loads(_get(f"https://api.github.com/repos/{self.name}/git/trees/{self.sha}?recursive=1"))
            if tree.get("truncated"):
                raise RuntimeError(f"{self.name}: GitHub gave a truncated listing")
            self._tree = [t["path"] for t in tree["tree"] if t["type"] == "blob"]
        return [p for p in self._tree if p.startswith(under.rstrip("/") + "/")]

    def read(self, path: str) -> bytes:
        return _get(f"https://raw.githubusercontent.com/{self.name}/{self.sha}/{path}")

    def copy(self, pairs: list[tuple[str, Path]]) -> None:
        """Each (path in the repository, local file), 16 at a time, skipping files already there."""
        todo = [(p, t) for p, t in pairs if not t.is_file()]

        def one(item):
            path, target = item
            target.parent.mkdir(parents=True, exist_ok=True)
            tmp = target.with_suffix(target.suffix + ".part")
            tmp.write_bytes(self.read(path))
            tmp.replace(target)

        with ThreadPoolExecutor(16) as pool:
            for k, _ in enumerate(pool.map(one, todo), 1):
                if k % 500 == 0 or k == len(todo):
                    print(f"  {self.name}: {k}/{len(todo)} files", file=sys.stderr)


def fetch(root: Path) -> None:
    coco, lfw = Repo(*COCO), Repo(*LFW)
    base = "tests/data/tinycoco"
    out = root / "coco-tiny"
    coco.copy([(p, out / "images" / Path(p).name) for p in coco.files(f"{base}/images")])
    splits = {s: coco.read(f"{base}/annotations/instances_{s}2017.json") for s in ("train", "val")}
    for s, data in splits.items():
        (out / "source_splits").mkdir(parents=True, exist_ok=True)
        (out / "source_splits" / f"instances_{s}2017.json").write_bytes(data)
    merged = merged_annotations(*(json.loads(splits[s]) for s in ("train", "val")))
    (out / "annotations.json").write_text(json.dumps(merged))

    pairs = lfw.read("pairs.txt").decode()
    (root / "protocols").mkdir(parents=True, exist_ok=True)
    (root / "protocols" / "lfw_pairs.txt").write_text(pairs)
    (root / "protocols" / "pairs_CPLFW.txt").write_bytes(Repo(*CPLFW).read("data/pairs_CPLFW.txt"))
    photos = "images_deepfunneled"
    for group, text in (("lfw-dev-fold10", fold10_pairs(pairs)), ("lfw-dev-folds3-9", folds3_9_pairs(pairs))):
        (root / group).mkdir(parents=True, exist_ok=True)
        (root / group / "pairs.txt").write_text(text)
        lfw.copy([(f"{photos}/{p}", root / group / "lfw-deepfunneled" / p) for p in sorted(named_photos(text))])

    ten = Repo(*TEN)
    listed = ten.files("images")
    ten.copy([(p, root / "lfw-10x10" / Path(p).relative_to("images")) for p in listed])
    (root / "lfw-10x10" / "labels.csv").write_text(
        "path,identity\n" + "".join(f"{Path(p).relative_to('images').as_posix()},{Path(p).parent.name}\n"
                                    for p in sorted(listed)))
    kept_out = named_people(pairs) | {Path(p).parent.name for p in listed}
    train = [p for p in lfw.files(photos) if p.endswith(".jpg") and Path(p).parent.name not in kept_out]
    lfw.copy([(p, root / "lfw-train" / Path(p).relative_to(photos)) for p in train])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=["check", "fetch", "record"])
    ap.add_argument("dir", nargs="?", default=str(DEFAULT))
    args = ap.parse_args()
    root = Path(args.dir)
    if args.what == "record":
        DIGESTS.write_text(json.dumps({g: digest(root / g) for g in GROUPS}, indent=1) + "\n")
        print(f"wrote {DIGESTS}")
        return
    if args.what == "fetch":
        root.mkdir(parents=True, exist_ok=True)
        fetch(root)
        sources = ROOT / "scripts" / "shared_data_sources.md"
        (root / "SOURCES.md").write_text(sources.read_text())
    problems = check(root)
    for p in problems:
        print(p)
    print(f"{root}: {'every group matches its recorded digest' if not problems else f'{len(problems)} problem(s)'}")
    sys.exit(1 if problems else 0)


if __name__ == "__main__":
    main()
