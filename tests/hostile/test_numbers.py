"""No number goes wrong silently: native code sees only checked values, NaN and inf are stopped
where they appear, and numbers at their limits are refused in one line."""

import json
import os
import re
import shutil

import numpy as np
import pytest

from occgen import formats
from occgen.core.errors import ConfigError

from conftest import SAMPLE, run_cli
from support.hostile import IMAGES, TRAIN, lfw_list, objects_copy, one_line

# ------------------------------------------------------------------------- native code and numbers

def _coco(tmp_path, image=None, ann=None):
    photo = sorted(IMAGES.glob("*.jpg"))[0]
    data = json.loads(TRAIN.read_text())
    img = next(i for i in data["images"] if i["file_name"] == photo.name)
    anns = [a for a in data["annotations"] if a["image_id"] == img["id"]][:1]
    img.update(image or {})
    anns[0].update(ann or {})
    data["images"], data["annotations"] = [img], anns
    path = tmp_path / "ann.json"
    path.write_text(json.dumps(data))
    return path


def test_an_absurd_image_size_never_reaches_native_code(tmp_path):
    for width in (2 ** 40, 2 ** 31, 70_000):
        proc = run_cli("extract", "--annotations", _coco(tmp_path, {"width": width}), "--images", IMAGES,
                       "--out", tmp_path / f"o{width}", check=False)
        assert proc.returncode == 1 and "'width'" in one_line(proc)  # a crash in native code is -11


def test_polygon_coordinates_far_outside_the_photo_are_a_bad_mask(tmp_path):
    ann = {"segmentation": [[0, 0, 1e300, 0, 1e300, 1e300, 0, 1e300]], "bbox": [0, 0, 100, 100]}
    out = tmp_path / "o"
    proc = run_cli("extract", "--annotations", _coco(tmp_path, ann=ann), "--images", IMAGES, "--out", out,
                   check=False)
    assert proc.returncode == 0, proc.stderr
    assert formats.read_manifest(out)["counters"]["bad_mask"] == 1


@pytest.mark.parametrize("value", ["yes", 2, 1.0, None])
def test_iscrowd_must_be_the_integer_the_format_defines(tmp_path, value):
    out = tmp_path / "o"
    run_cli("extract", "--annotations", _coco(tmp_path, ann={"iscrowd": value}), "--images", IMAGES, "--out", out)
    counters = formats.read_manifest(out)["counters"]
    assert counters["malformed_record"] == 1 and counters.get("crowd", 0) == 0


def test_a_number_that_overflows_to_inf_in_a_manifest_is_refused(sample_objects, tmp_path):
    out, _ = objects_copy(sample_objects, tmp_path)
    text = (out / formats.MANIFEST).read_text()
    (out / formats.MANIFEST).write_text(text.replace('"rows": ', '"rows": 1e999, "x": ', 1))
    proc = run_cli("inspect", out, check=False)
    assert proc.returncode == 1 and "out of range" in one_line(proc)


@pytest.mark.parametrize("where", ["annotations", "manifest"])
def test_deeply_nested_json_gives_one_line(tmp_path, where):
    deep = '{"images": ' + "[" * 200_000 + "]" * 200_000 + "}"
    if where == "annotations":
        path = tmp_path / "ann.json"
        path.write_text(deep)
        proc = run_cli("extract", "--annotations", path, "--images", IMAGES, "--out", tmp_path / "o", check=False)
    else:
        (tmp_path / "f").mkdir()
        (tmp_path / "f" / formats.MANIFEST).write_text(deep)
        proc = run_cli("inspect", tmp_path / "f", "--verify", check=False)
    assert proc.returncode == 1 and "nested" in one_line(proc)


# ------------------------------------------------------------------------- no silent wrong numbers

class _NanRecognizer:
    id = "onnx:broken.onnx:0"
    embedding_size = 128
    precision = "fp32"

    def __init__(self, real):
        self.real = real

    def __getattr__(self, name):
        return getattr(self.real, name)

    def __call__(self, faces, maps=()):
        emb, out = self.real(faces, maps)
        emb = emb.copy()
        emb[min(2, len(emb) - 1), 5] = np.nan
        return emb, out


def test_a_recognizer_returning_nan_is_stopped_at_embed(small_pairs, tmp_path, monkeypatch):
    from occgen.stages import embed as embedding

    real = embedding.recognizer_of
    monkeypatch.setattr(embedding, "recognizer_of", lambda cfg, threads=None: _NanRecognizer(real(cfg)))
    from occgen.models.recognizers import NonFiniteOutput

    with pytest.raises(NonFiniteOutput, match=r"recognizer onnx:broken.onnx:0 returned NaN or inf for \S+"):
        embedding.embed(embedding.EmbedConfig(data=str(small_pairs)), str(tmp_path / "f"))
    assert not list((tmp_path / "f").glob("part-*.parquet"))  # nothing non-finite was written


def test_a_recognizer_returning_inf_is_stopped_in_eval():
    from occgen.evaluation import active
    from occgen.models.recognizers import NonFiniteOutput

    class Inf:
        id = "onnx:inf.onnx:1"

        def __call__(self, faces, maps=()):
            e = np.ones((len(faces), 4), np.float32)
            e[-1, 0] = np.inf
            return e, {}

    session = active.Session(Inf(), None, None, None, False)
    keys = [("first", "A/A_0001.jpg"), ("first", "B/B_0001.jpg")]
    with pytest.raises(NonFiniteOutput, match="onnx:inf.onnx:1 returned NaN or inf for view first/B/B_0001.jpg"):
        session.features(keys, lambda key: np.zeros((112, 112, 3), np.uint8))


def test_bin_flags_must_be_booleans(tmp_path):
    import pickle

    from occgen.evaluation.protocols import ProtocolError, read_bin

    path = tmp_path / "lfw.bin"
    path.write_bytes(pickle.dumps(([b"a", b"b"], [1])))
    with pytest.raises(ProtocolError, match="same/different flags must be booleans"):
        read_bin(str(path))


def test_duplicate_and_unbalanced_pairs_are_warned_about(tmp_path):
    from occgen.evaluation.protocols import read_pairs

    same = [f"P{i}\t1\t2" for i in range(10)]
    diff = [f"P{i}\t1\tQ{i}\t1" for i in range(10)]
    pairs = read_pairs("lfw", str(lfw_list(tmp_path / "p.txt", same + diff + [same[0]] * 3)), str(tmp_path))
    assert any("3 pairs repeat an earlier pair" in w for w in pairs.warnings)
    pairs = read_pairs("lfw", str(lfw_list(tmp_path / "q.txt", same * 4 + diff)), str(tmp_path))
    assert any("unbalanced: 40 same and 10 different" in w for w in pairs.warnings)
    assert not read_pairs("lfw", str(lfw_list(tmp_path / "r.txt", same + diff)), str(tmp_path)).warnings


def test_a_pair_list_too_small_for_its_folds_is_refused(tmp_path):
    from occgen.evaluation.protocols import ProtocolError, read_pairs

    rows = ["A\t1\t2", "B\t1\tC\t1"] * 3
    with pytest.raises(ProtocolError, match="10 folds need at least 20 pairs, 10 of each kind"):
        read_pairs("lfw", str(lfw_list(tmp_path / "p.txt", rows)), str(tmp_path))


def test_a_byte_order_mark_never_keeps_a_held_out_person(sample_objects, tmp_path):
    people = sorted(p.name for p in (SAMPLE / "faces").iterdir() if p.is_dir())
    names = tmp_path / "held_out.txt"
    names.write_bytes("\ufeff".encode() + f"{people[0]}\n".encode())
    out = tmp_path / "s"
    run_cli("compose", "--faces", SAMPLE / "faces", "--objects", sample_objects, "--out", out, "--num", 60,
            "--exclude-identities", names, "--strict")
    assert people[0] not in set(formats.read_table(out, ["identity"]).column("identity").to_pylist())


def test_a_byte_order_mark_in_a_pair_list_is_not_part_of_its_header(tmp_path):
    from occgen.evaluation.protocols import read_pairs

    path = lfw_list(tmp_path / "p.txt", [f"P{i}\t1\t2" for i in range(10)] + [f"P{i}\t1\tQ{i}\t1" for i in range(10)])
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    assert len(read_pairs("lfw", str(path), str(tmp_path))) == 20


def test_a_face_folder_name_that_is_not_utf8_gives_one_line(sample_objects, tmp_path):
    faces = tmp_path / "faces"
    shutil.copytree(SAMPLE / "faces", faces)
    person = sorted(p for p in faces.iterdir() if p.is_dir())[0]
    os.rename(bytes(person), os.fsencode(faces) + b"/Jos\xe9")
    line = one_line(run_cli("compose", "--faces", faces, "--objects", sample_objects, "--out", tmp_path / "s",
                             "--num", 5, check=False))
    assert "is not valid UTF-8" in line and "Jos\\xe9" in line


# ------------------------------------------------------------------------- numbers at their limits

def test_every_seed_has_one_range_that_every_stage_accepts():
    import torch

    from occgen.core.config import SEED_MAX, settings
    from occgen.evaluation.evaluate import EvalConfig
    from occgen.stages.compose import ComposeConfig
    from occgen.stages.render import RenderConfig
    from occgen.train import ApdcConfig, MrConfig

    for cls in (ComposeConfig, RenderConfig, ApdcConfig, MrConfig, EvalConfig):
        meta = {f.name: f.metadata for f in settings(cls)}["seed"]
        assert (meta["min"], meta["max"]) == (0, SEED_MAX), cls
    torch.Generator().manual_seed(SEED_MAX)  # the largest is one that training takes
    import numpy as np

    np.random.default_rng([SEED_MAX, 7])
    with pytest.raises(ConfigError, match="seed"):
        RenderConfig(scenes="x", seed=SEED_MAX + 1)


def test_the_demo_refuses_a_seed_beyond_the_range_before_any_work(tmp_path):
    proc = run_cli("demo", "--quick", "--seed", 2 ** 64, "--out", tmp_path / "demo", check=False)
    assert proc.returncode == 2 and "--seed" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "demo").exists()


def test_an_empty_checkpoint_file_gives_one_line(tmp_path):
    pytest.importorskip("torch")
    from occgen.models.checkpoints import CheckpointError, load_checkpoint

    (tmp_path / "apdc.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match="not an occgen checkpoint"):
        load_checkpoint(str(tmp_path / "apdc.pt"), "apdc")


def test_a_report_with_a_number_that_is_not_finite_is_refused_naming_it():
    from occgen.core.errors import OccgenError
    from occgen.evaluation.report import report_json

    assert json.loads(report_json({"a": [1, 0.5], "b": None})) == {"a": [1, 0.5], "b": None}
    for bad, where in (({"a": [1, float("nan")]}, "report.a[1]"), ({"t": {"x": float("inf")}}, "report.t.x")):
        with pytest.raises(OccgenError, match=re.escape(where)):
            report_json(bad)
