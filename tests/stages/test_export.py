"""occgen export --format webdataset: tar shards read back by webdataset, Hugging Face datasets
and Ray Data, every sample checked against its Parquet row."""

import io
import json
from pathlib import Path

import numpy as np
import pytest

from occgen import formats

from conftest import run_cli

wds = pytest.importorskip("webdataset")


def _expected(folder, scenes=None):
    """key -> the Parquet row (joined with its scene), as the export should hold it."""
    from occgen.formats.webdataset import sample_key

    table = formats.read_manifest(folder)["table"]
    joined = {r["sample_id"]: r for r in formats.read_table(scenes).to_pylist()} if scenes else {}
    out = {}
    for row in formats.read_table(folder).to_pylist():
        row = {**joined.get(row.get("sample_id"), {}), **row}
        out[sample_key(table, row)] = row
    return out


def _check(sample: dict, row: dict) -> None:
    meta = json.loads(sample["json"]) if isinstance(sample["json"], (bytes, str)) else sample["json"]
    for name, value in row.items():
        if isinstance(value, dict) and "bytes" in value:  # an image column: the stored bytes
            got = [v for k, v in sample.items() if k.split(".")[0] == name]
            assert got == [value["bytes"]], name
        elif value is None and name not in meta:
            continue
        elif isinstance(value, float):
            assert meta[name] == pytest.approx(value, rel=1e-7, abs=1e-7) if np.isfinite(value) else meta[name] is None
        elif isinstance(value, list) and value and isinstance(value[0], float):
            assert meta[name] == pytest.approx(value, rel=1e-7)
        else:
            assert meta[name] == value, name


@pytest.fixture(scope="module")
def exported(small_pairs, tmp_path_factory):
    out = tmp_path_factory.mktemp("wds")
    run_cli("export", small_pairs, "--format", "webdataset", "--out", out / "pairs", "--samples-per-shard", 100,
            "--join-scenes", small_pairs.parent / "scenes")
    return out / "pairs"


def test_every_sample_is_its_parquet_row_read_with_webdataset(small_pairs, exported):
    record = json.loads((exported / "_export.json").read_text())
    want = _expected(small_pairs, small_pairs.parent / "scenes")
    assert record["samples"] == len(want) == formats.read_manifest(small_pairs)["rows"]
    tars = sorted(str(p) for p in exported.glob("shard-*.tar"))
    assert [Path(t).name for t in tars] == record["shards"] and len(tars) == -(-len(want) // 100)
    seen = 0
    for sample in wds.WebDataset(tars, shardshuffle=False):
        _check(sample, want[sample["__key__"]])
        seen += 1
    assert seen == len(want)


def test_occgens_decoder_keeps_every_channel_the_generic_one_drops(small_pairs, exported):
    """The joined export holds the scene's mask (grey PNG) and occluder (RGBA PNG): decode_image
    gives them with one and four channels, as ShardDataset does; "torchrgb8" makes both RGB."""
    torch = pytest.importorskip("torch")
    from occgen.core import imageio
    from occgen.formats.webdataset import decode_image

    tars = sorted(str(p) for p in exported.glob("shard-*.tar"))
    want = _expected(small_pairs, small_pairs.parent / "scenes")
    checked = 0
    for sample in wds.WebDataset(tars, shardshuffle=False).decode(decode_image):
        if "occluder.png" not in sample:
            continue
        row = want[sample["__key__"]]
        for member, column in (("occluder.png", "occluder"), ("mask.png", "mask"), ("image.jpg", "image")):
            pixels = imageio.decode_any(row[column]["bytes"])
            expected = torch.from_numpy(pixels if pixels.ndim == 3 else pixels[:, :, None]).permute(2, 0, 1)
            assert sample[member].dtype == torch.uint8 and torch.equal(sample[member], expected), member
        assert sample["occluder.png"].shape[0] == 4 and sample["mask.png"].shape[0] == 1
        assert isinstance(sample["json"], dict)
        checked += 1
    assert checked
    generic = next(s for s in wds.WebDataset(tars, shardshuffle=False).decode("torchrgb8") if "occluder.png" in s)
    assert generic["occluder.png"].shape[0] == 3  # the alpha the generic decoder drops


def test_the_same_folder_exports_to_the_same_bytes_and_foreign_files_are_refused(small_pairs, exported, tmp_path):
    again = tmp_path / "again"
    run_cli("export", small_pairs, "--out", again, "--samples-per-shard", 100, "--join-scenes",
            small_pairs.parent / "scenes")
    assert {p.name: p.read_bytes() for p in again.glob("*.tar")} == {p.name: p.read_bytes() for p in exported.glob("*.tar")}
    proc = run_cli("export", small_pairs, "--out", again, check=False)
    assert proc.returncode == 1 and "--overwrite" in proc.stderr
    (again / "notes.txt").write_text("mine")
    proc = run_cli("export", small_pairs, "--out", again, "--overwrite", check=False)
    assert proc.returncode == 1 and "notes.txt" in proc.stderr and (again / "notes.txt").exists()
    proc = run_cli("export", small_pairs.parent / "scenes", "--out", tmp_path / "x", "--join-scenes",
                   small_pairs.parent / "scenes", check=False)
    assert proc.returncode == 1 and "pairs" in proc.stderr


def test_hugging_face_datasets_reads_the_shards(small_pairs, exported, tmp_path, monkeypatch):
    datasets = pytest.importorskip("datasets")
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "hf"))
    want = _expected(small_pairs, small_pairs.parent / "scenes")
    ds = datasets.load_dataset("webdataset", data_files={"train": sorted(str(p) for p in exported.glob("*.tar"))},
                               split="train")
    assert len(ds) == len(want)
    for sample in ds.select(range(0, len(ds), 7)):
        row = want[sample["__key__"]]
        assert sample["json"]["sample_id"] == row["sample_id"] and sample["json"]["label"] == row["label"]
        image = sample["image.jpg"]  # decoded by datasets
        from PIL import Image

        assert np.array_equal(np.asarray(image), np.asarray(Image.open(io.BytesIO(row["image"]["bytes"]))))


def test_ray_data_reads_the_shards(small_pairs, exported):
    pytest.importorskip("ray")
    import ray.data

    want = _expected(small_pairs, small_pairs.parent / "scenes")
    ray.init(num_cpus=1, include_dashboard=False, ignore_reinit_error=True, log_to_driver=False)
    try:
        rows = ray.data.read_webdataset(sorted(str(p) for p in exported.glob("*.tar")), decoder=None).take_all()
    finally:
        ray.shutdown()
    assert len(rows) == len(want)
    for r in rows[::11]:
        _check(r, want[r["__key__"]])
