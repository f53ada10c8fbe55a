"""Every output folder opens, as it is, in the readers ML teams use: pyarrow, pandas, polars,
duckdb and Hugging Face datasets (by data files and by folder)."""

import pyarrow.parquet as pq
import pytest

from occgen import formats
from occgen.formats import card, schema


@pytest.fixture(scope="module", params=["objects", "scenes", "pairs", "features"])
def folder(request, sample_objects, small_pairs, small_features):
    return {"objects": sample_objects, "scenes": small_pairs.parent / "scenes", "pairs": small_pairs,
            "features": small_features}[request.param]


def _expected(folder):
    """The folder's row count, from its manifest, and its table's columns, from the schema file.
    Every reader here reads the folder with its dataset card in place."""
    m = formats.read_manifest(folder)
    assert m["complete"] and (folder / formats.MANIFEST).is_file()
    assert (folder / card.CARD).is_file() and (folder / card.HF_YAML).is_file()
    return m["rows"], schema.load(m["table"]).of_folder(m).names


def test_pyarrow_and_pandas_read_the_folder(folder):
    rows, names = _expected(folder)
    table = pq.read_table(folder)
    assert table.num_rows == rows and table.schema.names == names
    import pandas as pd

    frame = pd.read_parquet(folder)
    assert len(frame) == rows and list(frame.columns) == names


def test_polars_and_duckdb_read_the_shards(folder):
    rows, names = _expected(folder)
    pl = pytest.importorskip("polars")
    frame = pl.read_parquet(f"{folder}/*.parquet")
    assert frame.height == rows and frame.columns == names
    duckdb = pytest.importorskip("duckdb")
    con = duckdb.connect()
    [(count,)] = con.execute(f"SELECT count(*) FROM '{folder}/*.parquet'").fetchall()
    assert count == rows
    columns = [d[0] for d in con.execute(f"SELECT * FROM '{folder}/*.parquet' LIMIT 1").description]
    assert columns == names


def test_hf_datasets_loads_by_data_files_and_by_folder(folder, tmp_path):
    datasets = pytest.importorskip("datasets")
    rows, names = _expected(folder)
    by_files = datasets.load_dataset("parquet", data_files=str(folder / "*.parquet"), split="train",
                                     cache_dir=str(tmp_path / "a"))
    by_folder = datasets.load_dataset(str(folder), split="train", cache_dir=str(tmp_path / "b"))
    for ds in (by_files, by_folder):
        assert len(ds) == rows and ds.column_names == names
    # the folder's card is what datasets read: its config is named after the table, and its
    # features are the shards' own
    table = formats.read_manifest(folder)["table"]
    builder = datasets.load_dataset_builder(str(folder), cache_dir=str(tmp_path / "c"))
    assert builder.config.name == table
    assert builder.info.features == by_files.features
    assert builder.info.splits["train"].num_examples == rows
    if "label" in names:
        assert isinstance(by_folder.features["label"], datasets.ClassLabel)
    if "image" in names:
        assert isinstance(by_folder.features["image"], datasets.Image)


def test_old_folders_with_manifest_json_are_read_and_renamed_on_resume(sample_objects, tmp_path):
    import shutil

    from occgen.stages.extract import ExtractConfig, extract

    old = tmp_path / "old"
    shutil.copytree(sample_objects, old)
    (old / formats.MANIFEST).rename(old / formats.LEGACY_MANIFEST)
    assert formats.read_manifest(old)["rows"] == formats.read_manifest(sample_objects)["rows"]
    assert not formats.verify(old)
    cfg = formats.read_manifest(old)["config"]
    before = {p.name: p.read_bytes() for p in old.glob("part-*.parquet")}
    extract(ExtractConfig(**{k: v for k, v in cfg.items()}), str(old))  # resumes: nothing to redo
    assert (old / formats.MANIFEST).is_file() and not (old / formats.LEGACY_MANIFEST).exists()
    assert {p.name: p.read_bytes() for p in old.glob("part-*.parquet")} == before


def test_the_card_records_what_made_the_folder(small_pairs):
    import yaml

    m = formats.read_manifest(small_pairs)
    text = (small_pairs / card.CARD).read_text()
    head, body = text.split("---\n")[1], text.split("---\n", 2)[2]
    assert yaml.safe_load(head) == yaml.safe_load((small_pairs / card.HF_YAML).read_text())
    assert m["command"] in body and f"schema version {m['schema_version']}" in body
    assert m["config"]["inputs"]["scenes_sha256"] in body if "inputs" in m["config"] else \
        m["config"]["scenes_sha256"] in body
    assert f"{m['rows']:,} rows" in body and "docs/formats.md" in body
    for column in schema.load("pairs").of_folder(m).names:
        assert f"`{column}`" in body
