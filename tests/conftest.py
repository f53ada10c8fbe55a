import atexit
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from pycocotools import mask as mask_utils

# a suite started in the background of a shell without job control (`make test &`, nohup) inherits
# SIGINT ignored, and every process it starts would too: the Ctrl-C tests need it delivered.  A
# handler set here is reset to the default in the processes the tests start.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def _own_folder(prefix: str) -> str:
    """A temporary folder that the process which made it removes when it exits (the suite's
    controller outlives its workers, so a folder it hands them down stays while they run)."""
    folder = tempfile.mkdtemp(prefix=prefix)
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    return folder


# the object packs that compose and eval cache go to a folder of the test run's own
if "OCCGEN_CACHE_DIR" not in os.environ:
    os.environ["OCCGEN_CACHE_DIR"] = _own_folder("occgen-test-cache-")
# and so does what the libraries keep under the user's cache (onnxruntime's device id and telemetry
# store, matplotlib's font list, Hugging Face's files): a test touches only its own folders
os.environ["XDG_CACHE_HOME"] = _own_folder("occgen-test-xdg-cache-")

ROOT = Path(__file__).resolve().parents[1]
#: the real sample data beside the repository (OCCGEN_SHARED_DATA names another copy);
#: scripts/shared_data.py checks a copy against its recorded digests
SHARED = Path(os.environ.get("OCCGEN_SHARED_DATA") or ROOT.parent / "shared" / "data")
COCO_TINY = SHARED / "coco-tiny"
LFW = SHARED / "lfw-10x10"
PROTOCOLS = SHARED / "protocols"


#: the files whose tests start Ray (a cluster, or a local one): they run one after another in one
#: process, so that two Ray instances never compete for the two cores (each test ends only the Ray
#: processes it started)
RAY_FILES = {"test_cluster.py", "test_engines.py", "test_export.py", "test_s3.py"}


def pytest_collection_modifyitems(config, items):
    """When the suite runs in several processes (``make test``: pytest-xdist's ``--dist
    loadgroup``), each file's tests run in one process, so its module fixtures are made once, and
    the Ray files share one.  Without the real sample data (``../shared/data``), the tests that
    read it skip, saying so, and the rest run on the sample occgen ships."""
    missing = not SHARED.is_dir()
    for item in items:
        name = item.path.name
        item.add_marker(pytest.mark.xdist_group("ray" if name in RAY_FILES else name))
        if missing and _reads_shared(item):
            item.add_marker(pytest.mark.skip(reason=f"needs the real sample data in {SHARED} (COCO photos, LFW "
                                                    "faces, pair lists): python scripts/shared_data.py fetch"))


def _under_shared(value) -> bool:
    try:
        return isinstance(value, Path) and (value == SHARED or SHARED in value.parents)
    except TypeError:
        return False


def _code_names(code) -> set[str]:
    """The global names a function's code (its nested functions and comprehensions too) reads."""
    names = set(code.co_names)
    for const in code.co_consts:
        if hasattr(const, "co_names"):
            names |= _code_names(const)
    return names


def _reads_shared(item) -> bool:
    """Whether a test, a fixture it uses, or a helper of the tests either calls, names a path
    under the shared data (a constant of its module whose value lies there, or SHARED itself)."""
    functions = [getattr(item, "function", None)]
    info = getattr(item, "_fixtureinfo", None)
    if info is not None:
        functions += [defs[-1].func for defs in info.name2fixturedefs.values() if defs]
    seen = set()
    while functions:
        fn = functions.pop()
        fn = getattr(fn, "__wrapped__", fn)
        code = getattr(fn, "__code__", None)
        if code is None or code in seen or not code.co_filename.startswith(str(ROOT / "tests")):
            continue
        seen.add(code)
        module = getattr(fn, "__globals__", {})
        names = _code_names(code)
        ours = {k for k, v in globals().items() if _under_shared(v)}  # LFW, COCO_TINY...: imported in a function too
        if names & ({k for k, v in module.items() if _under_shared(v)} | ours | {"SHARED"}):
            return True
        functions += [module[n] for n in names if callable(module.get(n))]
    return False


def run_cli(*args, check=True, **kwargs):
    """Run the ``occgen`` CLI in a subprocess; return the CompletedProcess."""
    proc = subprocess.run([sys.executable, "-m", "occgen.cli.main", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, **kwargs)
    if check and proc.returncode != 0:
        raise AssertionError(f"occgen {' '.join(map(str, args))} failed ({proc.returncode}):\n"
                             f"{proc.stdout}\n{proc.stderr}")
    return proc


def shard_bytes(folder) -> dict:
    return {p.name: p.read_bytes() for p in sorted(Path(folder).glob("part-*.parquet"))}


def _photo(path: Path, w: int, h: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 255, size=(h, w, 3), dtype=np.uint8)
    img = cv2.GaussianBlur(img, (7, 7), 2)
    cv2.imwrite(str(path), img)


def _rle_uncompressed(mask: np.ndarray) -> dict:
    """COCO uncompressed RLE: run lengths in column-major order, starting with zeros."""
    flat = mask.flatten(order="F").astype(np.uint8)
    counts, current, run = [], 0, 0
    for v in flat:
        if v == current:
            run += 1
        else:
            counts.append(run)
            current, run = v, 1
    counts.append(run)
    return {"size": [int(mask.shape[0]), int(mask.shape[1])], "counts": counts}


@pytest.fixture()
def known_coco(tmp_path):
    """A COCO file of generated photos where every instance's fate is known in advance.

    Returns (annotations path, images dir, {ann_id: expected counter}).
    """
    images = tmp_path / "images"
    images.mkdir()
    W, H = 240, 200
    _photo(images / "a.jpg", W, H, 1)
    _photo(images / "b.jpg", W, H, 2)
    (tmp_path / "outside.jpg").write_bytes((images / "a.jpg").read_bytes())

    def square(x, y, s):
        return [[x, y, x + s, y, x + s, y + s, x, y + s]]

    ring = np.zeros((H, W), np.uint8)
    cv2.circle(ring, (120, 100), 60, 1, thickness=3)
    disk = np.zeros((H, W), np.uint8)
    cv2.circle(disk, (120, 100), 40, 1, thickness=-1)
    disk_rle = mask_utils.encode(np.asfortranarray(disk))
    disk_rle["counts"] = disk_rle["counts"].decode()
    sq = np.zeros((H, W), np.uint8)
    sq[20:100, 30:130] = 1

    anns = []
    expect = {}

    def add(ann_id, image_id, seg, bbox, fate, crowd=0, cat=1):
        anns.append({"id": ann_id, "image_id": image_id, "category_id": cat, "segmentation": seg,
                     "bbox": bbox, "area": float(bbox[2] * bbox[3]), "iscrowd": crowd})
        expect[ann_id] = fate

    add(1, 1, square(10, 10, 60), [10, 10, 60, 60], "kept")
    add(2, 1, square(10, 10, 30) + square(100, 100, 30), [10, 10, 120, 120], "multi_blob")
    add(3, 1, square(10, 10, 49), [10, 10, 49, 49], "too_small")
    add(4, 1, _rle_uncompressed(ring), [60, 40, 121, 121], "coverage_not_reached")
    add(5, 1, disk_rle, [80, 60, 81, 81], "kept", cat=2)
    add(6, 1, _rle_uncompressed(sq), [30, 20, 100, 80], "kept", cat=2)
    add(7, 1, _rle_uncompressed(sq), [30, 20, 100, 80], "crowd", crowd=1)
    add(8, 1, [[1.0, 2.0, 3.0]], [0, 0, 80, 80], "bad_mask")
    add(9, 1, {"size": [H + 1, W], "counts": [H * W]}, [0, 0, 80, 80], "bad_mask")
    add(10, 2, [[10, 10, 150, 10, 10, 150]], [10, 10, 140, 140], "kept")  # triangle: trimmed
    add(11, 3, square(10, 10, 60), [10, 10, 60, 60], "bad_image")  # photo file missing
    add(12, 4, square(10, 10, 60), [10, 10, 60, 60], "bad_image")  # file_name escapes
    add(13, 99, square(10, 10, 60), [10, 10, 60, 60], "unknown_image")  # no such image id
    add(14, 5, square(10, 10, 60), [10, 10, 60, 60], "bad_image")  # not a JPEG at all
    (images / "broken.jpg").write_bytes(b"this is not an image")

    coco = {
        "info": {}, "licenses": [],
        "images": [
            {"id": 1, "file_name": "a.jpg", "width": W, "height": H},
            {"id": 2, "file_name": "b.jpg", "width": W, "height": H},
            {"id": 3, "file_name": "missing.jpg", "width": W, "height": H},
            {"id": 4, "file_name": "../outside.jpg", "width": W, "height": H},
            {"id": 5, "file_name": "broken.jpg", "width": W, "height": H},
        ],
        "annotations": anns,
        "categories": [{"id": 1, "name": "thing"}, {"id": 2, "name": "other"}],
    }
    path = tmp_path / "instances.json"
    path.write_text(json.dumps(coco))
    return path, images, expect


SAMPLE = ROOT / "occgen" / "sample"


@pytest.fixture(scope="session")
def sample_objects(tmp_path_factory):
    """Objects extracted from the shipped sample's train photos."""
    from occgen.stages.extract import ExtractConfig, extract

    out = tmp_path_factory.mktemp("sample_objects")
    extract(ExtractConfig(annotations=str(SAMPLE / "coco" / "instances_train2017.json"),
                          images=str(SAMPLE / "coco" / "images")), str(out))
    return out


def compose_sample(objects, out, num, seed, samples_per_shard, **settings):
    from occgen.stages.compose import ComposeConfig, compose

    compose(ComposeConfig(faces=str(SAMPLE / "faces"), objects=str(objects), num=num, seed=seed,
                          samples_per_shard=samples_per_shard, **settings), str(out))
    return out


@pytest.fixture(scope="session")
def small_pairs(sample_objects, tmp_path_factory):
    """Pairs rendered from 320 scenes of the shipped sample faces."""
    from occgen.stages.render import RenderConfig, render

    root = tmp_path_factory.mktemp("small")
    compose_sample(sample_objects, root / "scenes", num=320, seed=3, samples_per_shard=160)
    render(RenderConfig(scenes=str(root / "scenes"), seed=3), str(root / "pairs"))
    return root / "pairs"


@pytest.fixture(scope="session")
def small_features(small_pairs, tmp_path_factory):
    from occgen.stages.embed import EmbedConfig, embed

    out = tmp_path_factory.mktemp("small_features")
    embed(EmbedConfig(data=str(small_pairs)), str(out))
    return out


@pytest.fixture(scope="session")
def small_models(small_pairs, small_features, tmp_path_factory):
    """(apdc.pt, mr.pt) trained briefly on the small pairs."""
    from occgen.train import ApdcConfig, MrConfig, train_apdc, train_mr

    root = tmp_path_factory.mktemp("models")
    train_apdc(ApdcConfig(data=str(small_pairs), features=str(small_features), epochs=8), str(root / "apdc.pt"))
    train_mr(MrConfig(data=str(small_pairs), epochs=4), str(root / "mr.pt"))
    return root / "apdc.pt", root / "mr.pt"


@pytest.fixture(scope="session")
def small_signed(small_pairs, small_features, small_models, tmp_path_factory):
    """(pairs, mr.pt): the small scenes rendered with the small APDC and half their trials the wrong
    way (render --wrong-trials), and a signed MR trained briefly on them (train mr --signed)."""
    from occgen.stages.render import RenderConfig, render
    from occgen.train import MrConfig, train_mr

    root = tmp_path_factory.mktemp("signed")
    render(RenderConfig(scenes=str(small_pairs.parent / "scenes"), apdc=str(small_models[0]),
                        features=str(small_features), wrong_trials=0.5, seed=3), str(root / "pairs"))
    train_mr(MrConfig(data=str(root / "pairs"), signed=True, epochs=6), str(root / "mr.pt"))
    return root / "pairs", root / "mr.pt"
