"""Fingerprints see the files: a shard replaced or changed in place, an input spelled another way or
changed since, is caught."""

import json
import os
import shutil

import cv2
import numpy as np
import pytest

from occgen import formats

from conftest import ROOT, SAMPLE, run_cli, shard_bytes
from support.hostile import IMAGES, TRAIN, compose_scenes, objects_copy, one_line

# ------------------------------------------------------------------------------------ fingerprints

def test_a_shard_replaced_by_another_valid_shard_is_caught(sample_objects, tmp_path):
    scenes = compose_scenes(sample_objects, tmp_path / "scenes", 1)
    other = compose_scenes(sample_objects, tmp_path / "other", 2)
    run_cli("render", "--scenes", scenes, "--out", tmp_path / "pairs")
    same_size = (other / "part-00000.parquet").stat().st_size == (scenes / "part-00000.parquet").stat().st_size
    shutil.copy(other / "part-00000.parquet", scenes / "part-00000.parquet")  # a valid shard, another run's
    proc = run_cli("render", "--scenes", scenes, "--out", tmp_path / "pairs", check=False)
    # of another size, the shard is named; of the same size, its modification time changes the fingerprint
    line = one_line(proc)
    assert proc.returncode == 1
    if same_size:
        assert "the scenes folder's shards changed since" in line
    else:
        assert "part-00000.parquet: " in line and "its writer recorded" in line


def test_a_shard_whose_content_changed_in_place_is_caught_on_read(sample_objects, tmp_path):
    scenes = compose_scenes(sample_objects, tmp_path / "scenes", 1)
    shard = scenes / "part-00001.parquet"
    st = shard.stat()
    data = bytearray(shard.read_bytes())
    data[len(data) // 3] ^= 0x01  # one bit, same size, same modification time
    shard.write_bytes(bytes(data))
    os.utime(shard, ns=(st.st_atime_ns, st.st_mtime_ns))
    proc = run_cli("render", "--scenes", scenes, "--out", tmp_path / "pairs", check=False)
    assert proc.returncode == 1
    line = one_line(proc)
    assert "part-00001.parquet" in line and "sha256 its writer recorded" in line


@pytest.mark.parametrize("spelling", ["slash", "relative", "symlink"])
def test_an_input_spelled_another_way_is_the_same_input(sample_objects, tmp_path, spelling):
    objects, _ = objects_copy(sample_objects, tmp_path)
    out = tmp_path / "scenes"
    args = ["--faces", SAMPLE / "faces", "--out", out, "--num", 20, "--seed", 3]
    run_cli("compose", "--objects", objects, *args)
    if spelling == "symlink":
        (tmp_path / "link").symlink_to(objects)
        given = tmp_path / "link"
    elif spelling == "relative":
        given = os.path.relpath(objects, ROOT)
    else:
        given = f"{objects}/"
    before = shard_bytes(out)
    proc = run_cli("compose", "--objects", given, *args)  # a resume, not "a different run"
    assert proc.returncode == 0 and shard_bytes(out) == before


def test_a_resume_refused_for_changed_inputs_says_what_changed(sample_objects, tmp_path):
    faces = tmp_path / "faces"
    shutil.copytree(SAMPLE / "faces", faces)
    args = ["compose", "--faces", faces, "--objects", sample_objects, "--out", tmp_path / "s", "--num", 10]
    run_cli(*args)
    photo = sorted(faces.glob("*/*.jpg"))[0]
    os.utime(photo, ns=(photo.stat().st_atime_ns, photo.stat().st_mtime_ns + 10**9))
    line = one_line(run_cli(*args, check=False))
    assert "the face files (added, removed or modified) changed" in line
    assert "config differs" not in line and "inputs: {" not in line


def test_verify_checks_the_manifests_claims_against_the_folder(sample_objects, tmp_path):
    out, _ = objects_copy(sample_objects, tmp_path)
    manifest = json.loads((out / formats.MANIFEST).read_text())
    manifest["rows"] += 5
    manifest["num_shards"] += 1
    (out / formats.MANIFEST).write_text(json.dumps(manifest))
    problems = formats.verify(out)
    assert any("its shard entries add up to" in p for p in problems)
    assert any("says complete with" in p for p in problems)


def test_train_sees_a_replaced_pairs_shard(small_pairs, small_features, tmp_path):
    pairs = tmp_path / "pairs"
    shutil.copytree(small_pairs, pairs)
    proc = run_cli("train", "apdc", "--pairs", pairs, "--features", small_features, "--out", tmp_path / "m",
                   "--epochs", "1", check=False)
    assert proc.returncode == 0, proc.stderr  # a faithful copy (times kept) is the same folder
    shard = pairs / "part-00000.parquet"
    shard.write_bytes(shard.read_bytes())  # rewritten: the folder the features came from is not this one
    proc = run_cli("train", "apdc", "--pairs", pairs, "--features", small_features, "--out", tmp_path / "m2",
                   "--epochs", "1", check=False)
    assert proc.returncode == 1 and "was embedded from another pairs folder" in one_line(proc)


# ----------------------------------------------------------------------- outputs apart from inputs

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
