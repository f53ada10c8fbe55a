"""occgen export --format lance: the output folder is a Lance dataset, read back with
``lance.dataset`` (every row against its Parquet row, in order) and as a PyTorch dataset."""

import json

import numpy as np
import pytest

from occgen import formats, storage

from conftest import run_cli

lance = pytest.importorskip("lance")


def joined_rows(pairs, scenes=None):
    """The pairs rows, each with its scene's columns, in the folder's order: what the export holds."""
    by_id = {r["sample_id"]: r for r in formats.read_table(scenes).to_pylist()} if scenes else {}
    return [{**by_id.get(r["sample_id"], {}), **r} for r in formats.read_table(pairs).to_pylist()]


def check_rows(got: list[dict], want: list[dict]) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert set(g) == set(w)
        for name, value in w.items():
            if isinstance(value, float) and not np.isfinite(value):
                assert not np.isfinite(g[name]), name
            else:
                assert g[name] == value, name


@pytest.fixture(scope="module")
def exported(small_pairs, tmp_path_factory):
    out = tmp_path_factory.mktemp("lance") / "pairs"
    run_cli("export", small_pairs, "--format", "lance", "--out", out, "--samples-per-shard", 100,
            "--join-scenes", small_pairs.parent / "scenes")
    return out


def test_every_row_is_its_parquet_row_read_with_lance(small_pairs, exported):
    record = json.loads((exported / "_export.json").read_text())
    want = joined_rows(small_pairs, small_pairs.parent / "scenes")
    ds = lance.dataset(str(exported))
    check_rows(ds.to_table().to_pylist(), want)
    assert record["format"] == "lance" and record["samples"] == len(want) == ds.count_rows()
    assert len([f for f in record["files"] if f.startswith("data/")]) == -(-len(want) // 100)
    assert sorted(record["files"]) == sorted(p.relative_to(exported).as_posix() for p in exported.rglob("*")
                                             if p.is_file() and p.name not in ("_export.json", ".occgen.lock"))
    # random access, the reason to pick the format: any row, its image bytes as stored
    for k in (0, len(want) // 2, len(want) - 1):
        row = ds.take([k]).to_pylist()[0]
        assert row["image"]["bytes"] == want[k]["image"]["bytes"] and row["sample_id"] == want[k]["sample_id"]


def test_lance_streams_to_pytorch(small_pairs, exported):
    torch = pytest.importorskip("torch")
    from lance.torch.data import LanceDataset

    want = formats.read_table(small_pairs, columns=["sample_id", "ratio"]).to_pydict()
    got = {"sample_id": [], "ratio": []}
    for batch in LanceDataset(lance.dataset(str(exported)), batch_size=64, columns=["sample_id", "ratio"]):
        assert isinstance(batch["ratio"], torch.Tensor)
        for name in got:
            got[name] += batch[name].tolist()
    assert got["sample_id"] == want["sample_id"]
    assert np.allclose(np.array(got["ratio"], dtype=float), np.array(want["ratio"], dtype=float), equal_nan=True)


def test_a_lance_export_is_replaced_only_with_overwrite_and_never_over_foreign_files(small_pairs, tmp_path):
    out = tmp_path / "out"
    run_cli("export", small_pairs, "--format", "lance", "--out", out)
    again = run_cli("export", small_pairs, "--format", "lance", "--out", out, check=False)
    assert again.returncode == 1 and "--overwrite" in again.stderr
    # --overwrite to another format removes every file of the Lance dataset, and its folders
    run_cli("export", small_pairs, "--format", "webdataset", "--out", out, "--overwrite")
    left = sorted(p.relative_to(out).as_posix() for p in out.rglob("*"))
    assert not [n for n in left if n.split("/")[0] in ("data", "_versions", "_transactions")], left
    run_cli("export", small_pairs, "--format", "lance", "--out", out, "--overwrite")
    assert not list(out.glob("shard-*.tar")) and lance.dataset(str(out)).count_rows() > 0
    (out / "data" / "notes.txt").write_text("mine")  # a file the export did not write, inside its folder
    refused = run_cli("export", small_pairs, "--format", "lance", "--out", out, "--overwrite", check=False)
    assert refused.returncode == 1 and "data/notes.txt" in refused.stderr
    assert (out / "data" / "notes.txt").read_text() == "mine"


def test_a_failed_lance_export_leaves_no_dataset(small_pairs, tmp_path, monkeypatch):
    from occgen.formats import lance as lance_format
    from occgen.stages import export

    def failing(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(lance, "write_dataset", failing)
    with pytest.raises(storage.WriteFailed, match="No space left on device"):  # one line, naming the output
        export.export(str(small_pairs), str(tmp_path / "out"), format="lance")
    out = tmp_path / "out"
    left = [p.name for p in out.iterdir() if p.name != ".occgen.lock"] if out.exists() else []
    assert left == [], left  # no staging folder, no version, no _export.json (the folder it made is gone)
    monkeypatch.undo()
    record = export.export(str(small_pairs), str(tmp_path / "out"), format="lance")  # no --overwrite needed
    assert record["samples"] == formats.read_manifest(small_pairs)["rows"] and lance_format.owns(record["files"][0])
