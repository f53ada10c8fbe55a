"""Folders that an earlier occgen wrote (``tests/data/legacy``, made by its ``make.py`` before the
code moved into rooms) still read, verify, and resume: each one's last shard is taken away, as a
run killed before it leaves a folder, and the same command run again by today's code finishes it
and keeps the shards that were there."""

import importlib.util
import json
import shutil
from pathlib import Path

import pytest

from occgen import formats
from occgen.stages import extract

from conftest import run_cli

LEGACY = Path(__file__).resolve().parents[1] / "data" / "legacy"
_spec = importlib.util.spec_from_file_location("legacy_make", LEGACY / "make.py")
make = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make)


def lay_out(root: Path) -> Path:
    """The inputs and the four old folders under ``root``, their paths and times as recorded."""
    make.inputs(root)
    for table in make.TABLES:
        shutil.copytree(LEGACY / table, root / table)
        for path in (root / table).iterdir():
            if path.suffix in (".json", ".md", ".yaml"):
                path.write_text(path.read_text().replace("@ROOT@", str(root)))
        make.settle(root / table)
    return root


@pytest.fixture(scope="module")
def laid_out(tmp_path_factory):
    return lay_out(tmp_path_factory.mktemp("legacy"))


@pytest.mark.parametrize("table", make.TABLES)
def test_an_old_folder_reads_and_verifies(laid_out, table):
    folder = laid_out / table
    manifest = formats.read_manifest(folder)
    assert manifest["table"] == table and manifest["complete"]
    assert formats.verify(str(folder)) == []
    rows = formats.read_table(folder)
    assert rows.num_rows == manifest["rows"] > 0
    assert set(formats.table_schema(manifest, folder).names) <= set(rows.column_names)


@pytest.mark.parametrize("table", make.TABLES)
def test_an_old_folder_killed_before_its_last_shard_resumes(table, tmp_path):
    root = lay_out(tmp_path)
    folder = root / table
    manifest = json.loads((folder / formats.MANIFEST).read_text())
    last = manifest["shards"].pop()
    (folder / last["file"]).unlink()
    for card in ("_README.md", ".huggingface.yaml"):  # written with the manifest that ends a run
        (folder / card).unlink()
    manifest.update(complete=False, rows=manifest["rows"] - last["rows"], bytes=manifest["bytes"] - last["bytes"])
    if table == "objects":  # the photos' fingerprint names their paths: these photos, where they lie now
        cfg = extract.ExtractConfig(annotations=str(root / "coco" / "instances.json"), images=str(root / "coco" / "images"))
        photos = [p["file_name"] for p in extract.prepare(cfg, str(folder)).photos]
        manifest["config"]["images_files"] = extract.photos_fingerprint(cfg.images, photos)
    (folder / formats.MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    kept = {e["file"]: (folder / e["file"]).stat().st_mtime_ns for e in manifest["shards"]}

    run_cli("--progress", "none", *make.commands(root)[table])

    after = formats.read_manifest(folder)
    assert after["complete"] and len(after["shards"]) == len(manifest["shards"]) + 1
    assert {f: (folder / f).stat().st_mtime_ns for f in kept} == kept  # the old shards were kept, not redone
    made = after["shards"][-1]
    assert (made["file"], made["rows"]) == (last["file"], last["rows"])
    if table == "objects":  # integer work: the same bytes on every CPU
        assert made["sha256"] == last["sha256"]
    assert formats.verify(str(folder)) == []
    assert (folder / "_README.md").is_file()


def test_a_setting_added_since_resumes_an_old_folder_at_its_default_only(tmp_path):
    """The old scenes folder knows no --object-variants: at its default (what compose drew before
    the setting existed) the run goes on, given otherwise it is refused as made differently."""
    root = lay_out(tmp_path)
    folder = root / "scenes"
    manifest = json.loads((folder / formats.MANIFEST).read_text())
    assert "object_variants" not in manifest["config"]
    command = make.commands(root)["scenes"]
    proc = run_cli("--progress", "none", *command, "--object-variants", 2, check=False)
    assert proc.returncode != 0 and "made by a different run" in proc.stderr + proc.stdout
    assert "object_variants" in proc.stderr + proc.stdout
    run_cli("--progress", "none", *command, "--object-variants", 1)  # the default: nothing to make again
    assert formats.verify(str(folder)) == []
