"""Training refuses numbers that are not data: the values a model learns from (a pairs folder's
ratios and distances, a features folder's maps) are checked as they are read, and the training
cache, documented as reusable and shareable, is checked as the object pack is."""

import json
import math
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

pytest.importorskip("torch")

from occgen import formats, storage
from occgen.core.errors import OccgenWarning
from occgen.train import MrConfig, train_mr
from occgen.train.loop import TrainError
from occgen.train.mr import load_pairs

from conftest import run_cli


def _with_column(source, out, name, values_for):
    """A copy of folder ``source`` whose ``name`` column is ``values_for(old values)``, each shard
    rewritten and its manifest entry made to match: a folder that ``inspect --verify`` passes."""
    shutil.copytree(source, out)
    manifest = json.loads((out / formats.MANIFEST).read_text())
    for entry in manifest["shards"]:
        path = out / entry["file"]
        table = pq.read_table(path)
        k = table.schema.get_field_index(name)
        old = table.column(k).to_pylist()
        table = table.set_column(k, table.schema.field(k), pa.array(values_for(old), table.schema.field(k).type))
        pq.write_table(table, path, compression="zstd")
        entry["bytes"], entry["sha256"] = path.stat().st_size, storage.file_sha256(path)
    (out / formats.MANIFEST).write_text(json.dumps(manifest))
    assert not formats.verify(out)
    return out


def _trial_rows_set(value):
    def values_for(old):
        trial = [i for i, v in enumerate(old) if v is not None]
        return [value if i == trial[len(trial) // 2] else v for i, v in enumerate(old)]
    return values_for


@pytest.mark.parametrize("value", [math.nan, math.inf, -5.0, 0.0, 1.5])
def test_train_mr_refuses_a_ratio_that_is_not_data(value, small_pairs, tmp_path):
    bad = _with_column(small_pairs, tmp_path / "pairs", "ratio", _trial_rows_set(value))
    proc = run_cli("train", "mr", "--pairs", bad, "--out", tmp_path / "m", "--epochs", 1, check=False)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    shards = len(formats.read_manifest(bad)["shards"])  # one bad row in each
    assert f": {shards} of " in proc.stderr and "have a ratio that is not a number in (0, 1]" in proc.stderr
    assert not (tmp_path / "m" / "mr.pt").exists()


@pytest.mark.parametrize("column", ["trial_distance", "needed_distance"])
def test_train_mr_refuses_a_distance_that_is_not_data(column, small_pairs, tmp_path):
    bad = _with_column(small_pairs, tmp_path / "pairs", column, _trial_rows_set(math.nan))
    with pytest.raises(TrainError, match="distance that is not a positive finite number"):
        load_pairs(str(bad), 32)


def _cache_of(small_pairs, tmp_path):
    load_pairs(str(small_pairs), 32, str(tmp_path / "cache"))
    (folder,) = (tmp_path / "cache").iterdir()
    return folder


def test_a_cache_whose_ratios_were_replaced_is_made_again(small_pairs, tmp_path):
    folder = _cache_of(small_pairs, tmp_path)
    true = load_pairs(str(small_pairs), 32)["ratio"]
    with np.load(folder / "meta.npz") as meta:
        kept = {k: meta[k] for k in meta.files}
    kept["ratio"] = np.full_like(kept["ratio"], 0.5)  # plausible, and wrong
    np.savez(folder / "meta.npz", **kept)
    with pytest.warns(OccgenWarning, match="damaged or changed"):
        again = load_pairs(str(small_pairs), 32, str(tmp_path / "cache"))
    assert np.array_equal(again["ratio"], true)
    load_pairs(str(small_pairs), 32, str(tmp_path / "cache"))  # made again whole: no second warning


@pytest.mark.parametrize("damage", ["truncated", "emptied", "digest removed"])
def test_a_damaged_cache_is_made_again_with_a_warning(damage, small_pairs, tmp_path):
    folder = _cache_of(small_pairs, tmp_path)
    views = folder / "x_next.npy"
    if damage == "truncated":
        views.write_bytes(views.read_bytes()[: views.stat().st_size // 2])
    elif damage == "emptied":
        views.write_bytes(b"")
    else:
        (folder / "digest.json").unlink()
    with pytest.warns(OccgenWarning, match="making it again"):
        again = load_pairs(str(small_pairs), 32, str(tmp_path / "cache"))
    assert np.array_equal(np.asarray(again["x_next"]), load_pairs(str(small_pairs), 32)["x_next"])


def test_train_mr_through_a_truncated_cache_trains_as_from_the_pairs(small_pairs, tmp_path):
    cfg = MrConfig(data=str(small_pairs), epochs=1, precision="fp32", cache=str(tmp_path / "cache"), size=32)
    first = train_mr(cfg, str(tmp_path / "a" / "mr.pt"))
    (folder,) = (tmp_path / "cache").iterdir()
    (folder / "scenes.npy").write_bytes((folder / "scenes.npy").read_bytes()[:100])
    with pytest.warns(OccgenWarning):
        second = train_mr(cfg, str(tmp_path / "b" / "mr.pt"))
    assert first["val_mae"] == second["val_mae"]


def test_train_apdc_refuses_maps_that_are_not_finite(small_pairs, small_features, tmp_path):
    def values_for(old):
        new = list(old)
        new[3] = np.full(len(old[3]), np.nan, np.float16)
        return new

    bad = _with_column(small_features, tmp_path / "features", "feature_map", values_for)
    proc = run_cli("train", "apdc", "--pairs", small_pairs, "--features", bad, "--out", tmp_path / "m", "--epochs", 1,
                   check=False)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "map that is not finite" in proc.stderr and "row 3" in proc.stderr
