"""Special files and bounds: a FIFO or a device is refused, not waited on; every read has a bound
for its kind; planning is lazy; records longer than any face are refused."""

import os
import shutil
import time
from pathlib import Path

import pytest

from occgen import formats
from occgen.core import errors

from conftest import SAMPLE, run_cli
from support.hostile import IMAGES, compose_scenes, one_line

# ------------------------------------------------------------------------ special files and bounds

def _fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


def _refused_quickly(*args):
    """Run the CLI; it must answer in one line, fast (a FIFO opened for reading would hang)."""
    start = time.perf_counter()
    proc = run_cli(*args, check=False, timeout=60)
    assert proc.returncode != 0 and time.perf_counter() - start < 60
    return one_line(proc)


def test_a_fifo_as_the_annotation_file_is_refused_not_waited_on(tmp_path):
    line = _refused_quickly("extract", "--annotations", _fifo(tmp_path / "ann.json"), "--images", IMAGES,
                            "--out", tmp_path / "o")
    assert "is a FIFO, not a regular file" in line and "ann.json" in line


def test_a_fifo_among_the_faces_is_refused(sample_objects, tmp_path):
    faces = tmp_path / "faces"
    shutil.copytree(SAMPLE / "faces", faces)
    person = sorted(p for p in faces.iterdir() if p.is_dir())[0]
    _fifo(person / f"{person.name}_9999.jpg")
    line = _refused_quickly("compose", "--faces", faces, "--objects", sample_objects, "--out", tmp_path / "s",
                            "--num", 5)
    assert "is a FIFO" in line and f"{person.name}_9999.jpg" in line


def test_a_character_device_as_a_pair_list_is_refused(tmp_path):
    (tmp_path / "pairs.txt").symlink_to("/dev/zero")  # a link to an endless device: stat the target
    (tmp_path / "img").mkdir()
    line = _refused_quickly("eval", "--protocol", "lfw", "--pairs", tmp_path / "pairs.txt", "--images",
                            tmp_path / "img", "--objects", tmp_path / "img", "--out", tmp_path / "r")
    assert "is a character device, not a regular file" in line


def test_a_fifo_as_a_checkpoint_is_refused(small_pairs, small_features, tmp_path):
    pytest.importorskip("torch")
    from occgen.train import CheckpointError, load_checkpoint

    with pytest.raises(CheckpointError, match="is a FIFO"):
        load_checkpoint(str(_fifo(tmp_path / "apdc.pt")), "apdc")
    line = _refused_quickly("render", "--scenes", small_pairs.parent / "scenes", "--apdc", tmp_path / "apdc.pt",
                            "--features", small_features, "--out", tmp_path / "p")
    assert "is a FIFO" in line


def test_a_fifo_in_place_of_an_input_shard_is_refused(sample_objects, tmp_path):
    scenes = compose_scenes(sample_objects, tmp_path / "scenes", 1)
    (scenes / "part-00001.parquet").unlink()
    _fifo(scenes / "part-00001.parquet")
    line = _refused_quickly("render", "--scenes", scenes, "--out", tmp_path / "pairs")
    assert "part-00001.parquet" in line


def test_a_fifo_as_an_identity_list_is_refused(sample_objects, tmp_path):
    line = _refused_quickly("compose", "--faces", SAMPLE / "faces", "--objects", sample_objects, "--out",
                            tmp_path / "s", "--num", 5, "--exclude-identities", _fifo(tmp_path / "people.txt"))
    assert "is a FIFO" in line


def test_every_read_of_a_user_file_has_a_bound_for_its_kind(tmp_path, monkeypatch):
    from occgen.core import userfiles

    big = tmp_path / "big.txt"
    big.write_bytes(b"x" * 5000)
    monkeypatch.setitem(userfiles.LIMITS, "list", 4096)
    with pytest.raises(userfiles.UnsafeFile, match="over the 4,096-byte bound for a list file"):
        userfiles.read_lines(big)
    assert set(userfiles.LIMITS) >= {"photo", "face", "list", "annotations", "checkpoint", "model", "manifest"}


# -------------------------------------------------------------------------------- bounded planning

def test_a_run_of_billions_of_one_sample_shards_fails_fast(sample_objects, tmp_path):
    start = time.perf_counter()
    proc = run_cli("compose", "--faces", SAMPLE / "faces", "--objects", sample_objects, "--out", tmp_path / "s",
                   "--num", 10 ** 10, "--samples-per-shard", 1, check=False, timeout=60)
    assert time.perf_counter() - start < 30 and proc.returncode in (1, 2)
    assert "--samples-per-shard" in proc.stderr and "100,000" in proc.stderr
    assert not (tmp_path / "s").exists()


def test_planning_is_lazy(tmp_path):
    from occgen.runtime.stage import ShardWork, run_stage, stage_of_table

    calls = []

    def task(i):
        calls.append(i)
        return formats.write_shard(tmp_path / "o", i, "objects", []), {}

    with pytest.raises(errors.OccgenError, match="at most 100,000"):
        run_stage(stage_of_table("objects"), ShardWork(task, formats.MAX_SHARDS + 1), {}, str(tmp_path / "o"))
    assert not calls and not (tmp_path / "o").exists()
    run_stage(stage_of_table("objects"), ShardWork(task, 3), {}, str(tmp_path / "o"))
    assert calls == [0, 1, 2]


# -------------------------------------------------------------- symlinks are never written through

def test_a_fifo_as_a_manifest_and_a_model_that_is_not_onnx_give_one_line(small_pairs, tmp_path):
    (tmp_path / "f").mkdir()
    _fifo(tmp_path / "f" / formats.MANIFEST)
    assert "is a FIFO" in _refused_quickly("inspect", tmp_path / "f", "--verify")
    pytest.importorskip("onnxruntime")
    (tmp_path / "model.onnx").write_text("not a model")
    line = _refused_quickly("embed", "--pairs", small_pairs, "--recognizer", f"onnx:{tmp_path / 'model.onnx'}",
                            "--out", tmp_path / "feat")
    assert "is not an ONNX model" in line and not (tmp_path / "feat").exists()
    _fifo(tmp_path / "fifo.onnx")
    assert "is a FIFO" in _refused_quickly("embed", "--pairs", small_pairs, "--recognizer",
                                           f"onnx:{tmp_path / 'fifo.onnx'}", "--out", tmp_path / "feat")


def test_a_tsv_line_longer_than_any_face_is_refused_not_read_whole(tmp_path, monkeypatch):
    from occgen.core.errors import InputError
    from occgen.inputs.faces import tsv

    path = tmp_path / "faces.tsv"
    path.write_bytes(b"m.1\t1\turl\tpage\tf1\trect\t" + b"A" * 5000 + b"\n")
    monkeypatch.setattr(tsv, "MAX_LINE", 4096)
    with pytest.raises(InputError, match="a line of more than 4,096 bytes at byte 0"):
        tsv.TsvFaces(path)


def test_a_recordio_record_longer_than_any_face_is_refused(tmp_path, monkeypatch):
    import io

    from occgen.inputs.faces import recordio

    data = recordio.pack_record(b"x" * 5000)
    assert recordio.read_record(io.BytesIO(data)) == b"x" * 5000
    monkeypatch.setattr(recordio, "MAX_RECORD", 4096)
    with pytest.raises(recordio.RecordError, match="a record of more than 4,096 bytes"):
        recordio.read_record(io.BytesIO(data))


# ----------------------------------------------------------------------- outputs apart from inputs

def test_every_decoded_format_has_a_pixel_limit():
    from occgen.core import imageio

    big = 20000
    headers = {
        "gif": b"GIF89a" + big.to_bytes(2, "little") + big.to_bytes(2, "little") + b"\x00" * 20,
        "bmp": b"BM" + b"\x00" * 16 + big.to_bytes(4, "little") + big.to_bytes(4, "little") + b"\x00" * 30,
        "webp": b"RIFF\x00\x00\x00\x00WEBPVP8X\x0a\x00\x00\x00\x00\x00\x00\x00"
                + (big - 1).to_bytes(3, "little") + (big - 1).to_bytes(3, "little") + b"\x00" * 8,
    }
    for fmt, data in headers.items():
        assert imageio.probe_size(data) == (big, big), fmt
        with pytest.raises(imageio.BadImage, match="pixel limit; refused before decoding"):
            imageio.decode_rgb(data)
    assert os.environ["OPENCV_IO_MAX_IMAGE_PIXELS"] == str(imageio.MAX_PIXELS)  # every other format


# ------------------------------------------------------------ inputs the option checks let through

def _bytes_path(path: Path, name: bytes) -> str:
    return os.fsdecode(os.path.join(os.fsencode(path), name))


@pytest.mark.parametrize("stage", ["compose", "render"])
def test_an_output_path_that_is_not_utf8_is_refused_before_anything_is_written(stage, small_pairs, sample_objects,
                                                                               tmp_path):
    import subprocess
    import sys

    from conftest import ROOT

    out = _bytes_path(tmp_path, b"out\xff")
    args = {"compose": ["compose", "--faces", SAMPLE / "faces", "--objects", sample_objects, "--num", 20],
            "render": ["render", "--scenes", small_pairs.parent / "scenes"]}[stage]
    proc = subprocess.run([os.fsencode(sys.executable), b"-m", b"occgen.cli.main", *map(os.fsencode, map(str, args)),
                           b"--out", os.fsencode(out)], cwd=ROOT, capture_output=True, text=True)
    line = one_line(proc)
    assert proc.returncode == 1 and "not valid UTF-8 text" in line and "out\\xff" in line, proc.stderr
    assert list(tmp_path.iterdir()) == []  # no folder, no lock, no manifest, no temporary shard


def test_a_config_path_that_is_not_utf8_or_holds_nul_is_refused_naming_the_field():
    from occgen.stages.compose import ComposeConfig

    for faces, words in (("a\0b", "NUL"), (os.fsdecode(b"faces\xff"), "UTF-8"), (None, "must be a path")):
        with pytest.raises(errors.ConfigError, match=words) as caught:
            ComposeConfig(faces=faces, objects="objects", num=1)
        assert caught.value.field == "faces"


@pytest.mark.parametrize("where", ["the output", "inside it", "by the variable"])
def test_the_cache_is_kept_apart_from_the_output(where, sample_objects, tmp_path):
    out = tmp_path / "scenes"
    cache = {"the output": out, "inside it": out / "cache", "by the variable": out / "c"}[where]
    env = dict(os.environ, OCCGEN_CACHE_DIR=str(cache)) if where == "by the variable" else None
    extra = [] if env else ["--cache-dir", cache]
    proc = run_cli("compose", "--faces", SAMPLE / "faces", "--objects", sample_objects, "--out", out, "--num", 10,
                   *extra, check=False, env=env)
    assert proc.returncode == 1 and "keep caches apart from outputs" in one_line(proc), proc.stderr
    assert not out.exists()


API_CASES = {
    "workers as text": ({"workers": "2"}, "workers"),
    "workers as a flag": ({"workers": True}, "workers"),
    "too many workers": ({"workers": 10 ** 20}, "workers"),
    "progress a number": ({"progress": 5}, "progress"),
    "an unknown option": ({"bogus": 1}, "takes no option 'bogus'"),
    "overwrite as text": ({"overwrite": "no"}, "overwrite"),
    "an unknown engine": ({"engine": "spark"}, "engine"),
}


@pytest.mark.parametrize("case", API_CASES)
def test_the_python_api_checks_its_options_at_its_edge(case, sample_objects, tmp_path):
    import occgen
    from occgen.stages.compose import ComposeConfig

    options, words = API_CASES[case]
    cfg = ComposeConfig(faces=str(SAMPLE / "faces"), objects=str(sample_objects), num=10)
    with pytest.raises(errors.OccgenError, match=words):
        occgen.run(cfg, str(tmp_path / "out"), **options)
    assert not (tmp_path / "out").exists()
    with pytest.raises(errors.OccgenError, match="not None"):
        occgen.describe(None)


@pytest.mark.parametrize("dtype", ["O", "bool"])
def test_a_bin_asking_for_an_array_larger_than_itself_is_refused_before_it_is_made(dtype, tmp_path):
    """Found by the .bin fuzzer: numpy makes an array at its full size before reading its data, and
    fills an object array at once; 200 bytes asked for gigabytes."""
    import pickle

    import numpy as np

    from occgen.evaluation.protocols import ProtocolError, read_bin

    class Huge:
        def __reduce__(self):
            return (np._core.multiarray._reconstruct, (np.ndarray, (3 * 10 ** 8,), np.dtype(dtype)))

    path = tmp_path / "huge.bin"
    path.write_bytes(pickle.dumps(([b"a", b"b"], Huge()), protocol=2))
    with pytest.raises(ProtocolError, match="more than its data could fill") as caught:
        read_bin(str(path))
    assert str(caught.value).startswith(str(path))
