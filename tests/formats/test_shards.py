import json

import pyarrow.parquet as pq
import pytest

from occgen import formats, storage
from occgen.formats import schema
from occgen.stages.extract import ExtractConfig, extract

from conftest import COCO_TINY, run_cli

TRAIN = COCO_TINY / "source_splits" / "instances_train2017.json"
IMAGES = COCO_TINY / "images"


@pytest.fixture(scope="module")
def objects_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("objects")
    extract(ExtractConfig(annotations=str(TRAIN), images=str(IMAGES), photos_per_shard=8), str(out))
    return out


def test_hf_datasets_decodes_rgba(objects_dir):
    datasets = pytest.importorskip("datasets")
    ds = datasets.load_dataset("parquet", data_files=str(objects_dir / "*.parquet"), split="train")
    assert len(ds) == formats.read_manifest(objects_dir)["rows"]
    assert isinstance(ds.features["image"], datasets.Image)
    img = ds[0]["image"]
    assert img.mode == "RGBA"
    assert img.size == (ds[0]["width"], ds[0]["height"])
    assert ds.features["bbox"].feature.dtype == "float32"


def test_schema_built_from_file(objects_dir):
    shard = formats.shard_paths(objects_dir)[0]
    arrow = pq.read_schema(shard)
    spec = json.loads(schema.schema_text("objects"))
    assert arrow.names == [c["name"] for c in spec["columns"]]
    hf = json.loads(arrow.metadata[b"huggingface"])["info"]["features"]
    assert hf["image"] == {"_type": "Image"}
    assert pq.ParquetFile(shard).metadata.row_group(0).column(0).compression == "ZSTD"


def test_manifest_records_each_shard(objects_dir):
    m = formats.read_manifest(objects_dir)
    assert m["complete"] and m["num_shards"] == len(m["shards"]) == 4
    assert m["config"]["min_size"] == 50 and m["occgen_version"]
    for e in m["shards"]:
        p = objects_dir / e["file"]
        assert p.stat().st_size == e["bytes"] and storage.file_sha256(p) == e["sha256"]
        assert pq.read_metadata(p).num_rows == e["rows"]
        assert "instances" in e["counters"]


def test_inspect_json_and_verify(objects_dir, tmp_path):
    proc = run_cli("inspect", objects_dir, "--json")
    info = json.loads(proc.stdout)
    assert info["table"] == "objects" and info["rows"] == formats.read_manifest(objects_dir)["rows"]
    assert info["sample_rows"] and info["sample_rows"][0]["image"].startswith("<image")
    text = run_cli("inspect", objects_dir, "--verify").stdout
    assert "every shard matches" in text and "counters:" in text

    import shutil
    broken = tmp_path / "broken"
    shutil.copytree(objects_dir, broken)
    victim = broken / "part-00001.parquet"
    data = bytearray(victim.read_bytes())
    data[100] ^= 0xFF
    victim.write_bytes(bytes(data))
    (broken / "part-00002.parquet").unlink()
    proc = run_cli("inspect", broken, "--verify", check=False)
    assert proc.returncode == 1
    assert "part-00001.parquet: sha256 differs" in proc.stdout
    assert "part-00002.parquet: missing" in proc.stdout
    proc = run_cli("inspect", tmp_path, check=False)
    assert proc.returncode != 0 and "no _manifest.json" in proc.stderr


def test_inspect_shows_a_folder_of_files_by_its_records(objects_dir, small_models, tmp_path):
    """A folder without shards (an export, training's checkpoints) shows the records it holds and
    the command that made each, with their plain fields; --verify, which checks shards, refuses."""
    pytest.importorskip("webdataset")
    run_cli("export", objects_dir, "--out", tmp_path / "wds")
    text = run_cli("inspect", tmp_path / "wds").stdout
    assert "_export.json" in text and "made by occgen export" in text and "format: webdataset" in text
    info = json.loads(run_cli("inspect", tmp_path / "wds", "--json").stdout)
    assert info["records"][0]["fields"]["samples"] == formats.read_manifest(objects_dir)["rows"]
    models = small_models[0].parent
    text = run_cli("inspect", models).stdout
    assert "apdc.pt" in text and "made by occgen train apdc" in text and "made by occgen train mr" in text
    assert "val_accuracy:" in text  # from apdc.metrics.json beside it
    proc = run_cli("inspect", models, "--verify", check=False)
    assert proc.returncode != 0 and "holds files, not shards" in proc.stderr


def test_resume_keeps_matching_shards_and_redoes_damaged(objects_dir, tmp_path):
    import shutil
    out = tmp_path / "o"
    shutil.copytree(objects_dir, out)
    good = (out / "part-00000.parquet").stat().st_mtime_ns
    (out / "part-00003.parquet").write_bytes(b"garbage")
    (out / "part-00001.parquet.tmp-123").write_bytes(b"half a shard")
    extract(ExtractConfig(annotations=str(TRAIN), images=str(IMAGES), photos_per_shard=8), str(out))
    assert (out / "part-00000.parquet").stat().st_mtime_ns == good
    assert not formats.verify(out)
    assert not list(out.glob("*.tmp-*"))
    assert (out / "part-00003.parquet").read_bytes() == (objects_dir / "part-00003.parquet").read_bytes()


def test_shard_writer_writes_parts_as_row_groups_and_nothing_on_error(objects_dir, tmp_path):
    rows = formats.read_table(objects_dir).to_pylist()[:10]
    with formats.ShardWriter(tmp_path, 0, "objects") as writer:
        writer.write(rows[:4])
        writer.write(rows[4:4])  # an empty part adds nothing
        writer.write(rows[4:])
    entry = writer.entry
    shard = tmp_path / entry["file"]
    meta = pq.ParquetFile(shard).metadata
    assert [meta.row_group(i).num_rows for i in range(meta.num_row_groups)] == [4, 6]
    assert entry["rows"] == 10 and entry["bytes"] == shard.stat().st_size
    assert entry["sha256"] == storage.file_sha256(shard)
    assert pq.read_table(shard).to_pylist() == rows

    # a failure inside the block leaves neither the shard nor its temporary file
    (tmp_path / "bad").mkdir()
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="holds nulls"):
        with formats.ShardWriter(tmp_path / "bad", 0, "objects") as writer:
            writer.write(rows[:2])
            writer.write([dict(rows[0], object_id=None)])
    assert not list((tmp_path / "bad").iterdir())
    # an OSError of the stage's own work is not taken for a failed write
    with pytest.raises(OSError) as raised:
        with formats.ShardWriter(tmp_path / "bad", 0, "objects") as writer:
            writer.write(rows[:2])
            raise FileNotFoundError("an input went missing")
    assert not isinstance(raised.value, storage.WriteFailed)
    assert not list((tmp_path / "bad").iterdir())

    # a shard with no rows still opens, with the table's schema
    with formats.ShardWriter(tmp_path / "empty", 0, "objects") as writer:
        pass
    empty = pq.read_table(tmp_path / "empty" / writer.entry["file"])
    assert empty.num_rows == 0 and empty.schema.names == schema.load("objects").arrow_schema().names


def test_a_read_shard_holds_none_of_pythons_bytes(objects_dir, monkeypatch):
    """The reader decodes from memory Arrow owns: Arrow's threads never let go of a Python object, so
    a process that ends right after a read (a refused run) cannot abort as the interpreter shuts down."""
    import gc
    import weakref

    class Bytes(bytearray):  # bytes that a weak reference can follow
        pass

    read = storage.read_member
    held = []
    monkeypatch.setattr(storage, "read_member", lambda path, kind: held.append(Bytes(read(path, kind))) or held[-1])
    entry = formats.shard_entries(objects_dir)[0]
    shard = formats.open_shard(entry["path"], entry["sha256"])
    gone = weakref.ref(held.pop())
    gc.collect()
    assert gone() is None, "the shard's reader keeps the bytes read from storage"
    assert shard.read().num_rows == entry["rows"]
