"""Outputs are safe: inputs are never touched, only occgen's files are, stray files are reported,
resume notices changed inputs, folders that must belong together are checked."""

import json
import os
import shutil

import cv2
import numpy as np
import pytest

from conftest import SAMPLE, run_cli

from occgen import formats, storage

TRAIN = SAMPLE / "coco" / "instances_train2017.json"
IMAGES = SAMPLE / "coco" / "images"


def _snapshot(folder):
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture()
def inputs(tmp_path, sample_objects, small_pairs, small_features):
    """Copies of every kind of input, so that a test can see they stay as they were."""
    root = tmp_path / "in"
    shutil.copytree(IMAGES, root / "images")
    shutil.copy(TRAIN, root / "images" / "instances.json")
    shutil.copytree(SAMPLE / "faces", root / "faces")
    shutil.copytree(sample_objects, root / "objects")
    shutil.copytree(small_pairs.parent / "scenes", root / "scenes")
    shutil.copytree(small_pairs, root / "pairs")
    shutil.copytree(small_features, root / "features")
    return root


CASES = [
    # (command, the input folder that --out collides with, how)
    (["extract", "--annotations", "{root}/images/instances.json", "--images", "{root}/images"], "images", "is"),
    (["extract", "--annotations", "{root}/images/instances.json", "--images", "{root}/images"], "images", "inside"),
    (["extract", "--annotations", "{root}/images/instances.json", "--images", "{root}/images"], "", "contains"),
    (["compose", "--faces", "{root}/faces", "--objects", "{root}/objects", "--num", "5"], "faces", "inside"),
    (["compose", "--faces", "{root}/faces", "--objects", "{root}/objects", "--num", "5"], "objects", "is"),
    (["render", "--scenes", "{root}/scenes"], "scenes", "is"),
    (["render", "--scenes", "{root}/scenes"], "scenes", "inside"),
    (["embed", "--pairs", "{root}/pairs"], "pairs", "inside"),
    (["train", "apdc", "--pairs", "{root}/pairs", "--features", "{root}/features", "--epochs", "1"], "features", "is"),
    (["train", "mr", "--pairs", "{root}/pairs", "--epochs", "1"], "pairs", "inside"),
]


@pytest.mark.parametrize("overwrite", [False, True])
@pytest.mark.parametrize("args,target,how", CASES, ids=[f"{c[0][0]}{'-' + c[0][1] if c[0][0] == 'train' else ''}-"
                                                         f"{c[2]}-{c[1] or 'root'}" for c in CASES])
def test_an_output_that_is_inside_or_holds_an_input_is_refused(inputs, args, target, how, overwrite):
    root = inputs
    out = {"is": root / target, "inside": root / target / "out", "contains": root}[how]
    before = _snapshot(root)
    proc = run_cli(*[a.format(root=root) for a in args], "--out", out, *(["--overwrite"] if overwrite else []),
                   check=False)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    line = proc.stderr.strip().splitlines()[-1]
    assert {"is": "is the input", "inside": "lies inside the input", "contains": "contains the input"}[how] in line
    assert str(out) in line
    assert _snapshot(root) == before  # nothing read was touched, nothing written


def test_overwrite_and_resume_touch_only_occgens_files(sample_objects, tmp_path):
    out = tmp_path / "objects"
    shutil.copytree(sample_objects, out)
    cfg = formats.read_manifest(out)["config"]
    rows = formats.read_manifest(out)["rows"]
    stray = out / "part-00099.parquet"
    shutil.copy(out / "part-00000.parquet", stray)
    (out / "notes.txt").write_text("mine")
    problems = formats.verify(out)
    assert problems == ["part-00099.parquet: not in the manifest (not read as data; remove it, or readers that "
                        "open the whole folder will)"]
    assert formats.read_table(out).num_rows == rows  # occgen's readers go by the manifest
    proc = run_cli("inspect", out, "--verify", check=False)
    assert proc.returncode == 1 and "part-00099.parquet: not in the manifest" in proc.stdout

    args = ["extract", "--annotations", cfg["annotations"], "--images", cfg["images"], "--out", out]
    run_cli(*args)  # a resume: keeps everything, the stray file included
    assert stray.is_file() and (out / "notes.txt").read_text() == "mine"
    proc = run_cli(*args, "--min-size", "60", "--overwrite", check=False)  # a different run
    assert proc.returncode == 1 and "holds files occgen did not make" in proc.stderr
    assert "notes.txt" in proc.stderr and "part-00099.parquet" in proc.stderr
    assert stray.is_file() and (out / "notes.txt").read_text() == "mine"
    assert (out / formats.MANIFEST).exists() and not formats.verify(out)[1:]  # decided first: nothing was removed
    stray.unlink()
    (out / "notes.txt").unlink()
    run_cli(*args, "--min-size", "60", "--overwrite")
    assert not formats.verify(out)


def test_verify_lists_every_problem_of_a_damaged_folder_and_never_crashes(sample_objects, small_pairs, tmp_path):
    out = tmp_path / "damaged"
    shutil.copytree(sample_objects, out)
    shards = sorted(out.glob("part-*.parquet"))
    assert len(shards) >= 1
    truncated = shards[0].read_bytes()
    shards[0].write_bytes(truncated[: len(truncated) // 2])
    foreign = formats.shard_paths(small_pairs)[0]
    manifest = json.loads((out / formats.MANIFEST).read_text())
    # a foreign shard under a listed name, its size and sha256 made to match the manifest
    manifest["shards"].append({"index": 99, "file": "part-00099.parquet", "rows": 3,
                               "bytes": foreign.stat().st_size, "sha256": storage.file_sha256(foreign)})
    shutil.copy(foreign, out / "part-00099.parquet")
    manifest["shards"].append({"index": 98, "file": "part-00098.parquet", "rows": 1, "bytes": 1, "sha256": "0"})
    manifest["shards"].append({"file": "part-00097.parquet"})
    (out / formats.MANIFEST).write_text(json.dumps(manifest))
    proc = run_cli("inspect", out, "--verify", check=False)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    text = proc.stdout
    assert f"{shards[0].name}: {len(truncated) // 2} bytes, manifest says {len(truncated)}" in text
    assert "part-00099.parquet: schema mismatch" in text
    assert "part-00098.parquet: missing" in text
    assert "shard entry" in text and "is malformed" in text

    empty = tmp_path / "no-shards"
    empty.mkdir()
    (empty / formats.MANIFEST).write_text(json.dumps({"table": "objects", "shards": [], "num_shards": 3,
                                                    "complete": False}))
    proc = run_cli("inspect", empty, "--verify", check=False)
    assert proc.returncode == 1 and "run incomplete: 3 of 3 shards not written" in proc.stdout
    (empty / formats.MANIFEST).write_text("{not json")
    proc = run_cli("inspect", empty, "--verify", check=False)
    assert proc.returncode == 1 and "is not valid JSON" in proc.stderr and "Traceback" not in proc.stderr


def test_resume_notices_a_renamed_identity_or_a_replaced_photo(sample_objects, tmp_path):
    faces = tmp_path / "faces"
    shutil.copytree(SAMPLE / "faces", faces)
    args = ["compose", "--faces", faces, "--objects", sample_objects, "--out", tmp_path / "scenes", "--num", 20]
    run_cli(*args)
    run_cli(*args)  # unchanged: resumes
    person = sorted(p for p in faces.iterdir() if p.is_dir())[0]
    photo = sorted(person.glob("*.jpg"))[0]
    image = cv2.imread(str(photo))
    cv2.imwrite(str(photo), np.ascontiguousarray(image[:, ::-1]))  # the same name, another photo
    proc = run_cli(*args, check=False)
    assert proc.returncode == 1 and "made by a different run" in proc.stderr and "inputs" in proc.stderr
    run_cli(*args, "--overwrite")
    renamed = person.with_name(person.name + "_renamed")
    person.rename(renamed)
    for p in renamed.glob("*.jpg"):
        p.rename(renamed / p.name.replace(person.name, renamed.name))
    proc = run_cli(*args, check=False)
    assert proc.returncode == 1 and "made by a different run" in proc.stderr

    images = tmp_path / "images"
    shutil.copytree(IMAGES, images)
    ext = ["extract", "--annotations", TRAIN, "--images", images, "--out", tmp_path / "objects"]
    run_cli(*ext)
    photo = sorted(images.glob("*.jpg"))[0]
    data = photo.read_bytes()
    photo.write_bytes(data)  # rewritten: a new modification time
    os.utime(photo, ns=(photo.stat().st_atime_ns, photo.stat().st_mtime_ns + 10**9))
    proc = run_cli(*ext, check=False)
    assert proc.returncode == 1 and "made by a different run" in proc.stderr


def test_features_from_another_pairs_folder_are_refused(small_pairs, small_features, sample_objects, tmp_path):
    from occgen.stages.compose import ComposeConfig, compose
    from occgen.stages.render import RenderConfig, render

    compose(ComposeConfig(faces=str(SAMPLE / "faces"), objects=str(sample_objects), num=40, seed=11),
            str(tmp_path / "scenes"))
    render(RenderConfig(scenes=str(tmp_path / "scenes")), str(tmp_path / "pairs"))
    proc = run_cli("train", "apdc", "--pairs", tmp_path / "pairs", "--features", small_features,
                   "--out", tmp_path / "models", check=False)
    assert proc.returncode == 1
    assert "was embedded from another pairs folder" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "models" / "apdc.pt").exists()


def test_text_inputs_in_a_wrong_encoding_name_the_file(sample_objects, tmp_path):
    names = tmp_path / "people.txt"
    names.write_bytes("Jos\xe9_Mar\xeda\n".encode("latin-1"))
    proc = run_cli("compose", "--faces", SAMPLE / "faces", "--objects", sample_objects, "--out", tmp_path / "s",
                   "--num", 5, "--exclude-identities", names, check=False)
    assert proc.returncode == 2 and str(names) in proc.stderr and "is not UTF-8 text" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "s").exists()


def test_faces_with_alpha_are_flattened_onto_black(tmp_path):
    from occgen.inputs import imageio

    rgba = np.zeros((112, 112, 4), np.uint8)
    rgba[:, :, :3] = (10, 200, 30)  # a colour under the transparent half that must not show
    rgba[:, :56, 3] = 255
    rgba[:, :56, :3] = (120, 80, 40)
    ok, png = cv2.imencode(".png", cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
    rgb = imageio.decode_rgb(png.tobytes())
    assert rgb.shape == (112, 112, 3)
    assert (rgb[:, :56] == (120, 80, 40)).all() and (rgb[:, 56:] == imageio.ALPHA_BACKGROUND).all()


def test_every_decoded_format_has_a_pixel_limit():
    from occgen.inputs import imageio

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
