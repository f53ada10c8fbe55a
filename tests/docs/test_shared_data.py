"""scripts/shared_data.py: the rules by which it makes each group from its public source give the
copy the tests read, byte for byte, and its check tells a whole copy from a damaged one."""

import importlib.util
import json
import shutil

from conftest import ROOT, SHARED


def _script():
    spec = importlib.util.spec_from_file_location("shared_data", ROOT / "scripts" / "shared_data.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_groups_derived_from_their_sources_are_the_copy_the_tests_read():
    sd = _script()
    pairs = (SHARED / "protocols" / "lfw_pairs.txt").read_text()
    assert sd.fold10_pairs(pairs) == (SHARED / "lfw-dev-fold10" / "pairs.txt").read_text()
    assert sd.folds3_9_pairs(pairs) == (SHARED / "lfw-dev-folds3-9" / "pairs.txt").read_text()
    for group in ("lfw-dev-fold10", "lfw-dev-folds3-9"):
        photos = SHARED / group / "lfw-deepfunneled"
        held = {p.relative_to(photos).as_posix() for p in photos.rglob("*.jpg")}
        assert sd.named_photos((SHARED / group / "pairs.txt").read_text()) == held
    splits = [json.loads((SHARED / "coco-tiny" / "source_splits" / f"instances_{s}2017.json").read_text())
              for s in ("train", "val")]
    assert json.dumps(sd.merged_annotations(*splits)) == (SHARED / "coco-tiny" / "annotations.json").read_text()
    kept_out = sd.named_people(pairs) | {p.name for p in (SHARED / "lfw-10x10").iterdir() if p.is_dir()}
    assert not {p.name for p in (SHARED / "lfw-train").iterdir() if p.is_dir()} & kept_out


def test_check_passes_the_copy_and_names_a_damaged_group(tmp_path):
    sd = _script()
    assert sd.check(SHARED) == []
    copy = tmp_path / "data"
    shutil.copytree(SHARED / "protocols", copy / "protocols")
    target = copy / "protocols" / "lfw_pairs.txt"
    target.write_bytes(target.read_bytes()[:-1])
    problems = sd.check(copy)
    assert any(p.startswith("protocols: 2 files, digest") for p in problems)
    assert "coco-tiny: missing" in problems
