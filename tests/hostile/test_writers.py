"""Export and preview are writers like the stages: the folder's lock, whole files only, the inputs
checked; the dataset card treats every name it prints as user data."""

import os
import re
import subprocess
import sys
import tarfile

import pytest

from occgen import formats, storage
from occgen.core.errors import InputError

from conftest import ROOT

# ------------------------------------------------------------------ export is a writer like others

def test_export_takes_the_folder_lock(small_pairs, tmp_path):
    pytest.importorskip("webdataset")
    from occgen.stages.export import export as export_webdataset

    out = tmp_path / "wds"
    with storage.FolderLock(out):
        with pytest.raises(storage.OutputLocked, match="in use by another occgen run"):
            export_webdataset(str(small_pairs), str(out), samples_per_shard=100)
    assert not list(out.glob("shard-*.tar"))
    record = export_webdataset(str(small_pairs), str(out), samples_per_shard=100)
    assert sorted(p.name for p in out.glob("shard-*.tar")) == record["shards"]
    assert not [p for p in out.iterdir() if p.name not in record["shards"] + ["_export.json", storage.LOCK]]


def test_preview_takes_the_folder_lock_and_keeps_a_sheet_without_overwrite(small_pairs, tmp_path):
    """preview is a writer like the others: it waits its turn on its output's lock, and keeps an
    existing sheet unless told to replace it."""
    from occgen.stages.preview import write_preview

    out = tmp_path / "sheets"
    with storage.FolderLock(out):
        with pytest.raises(storage.OutputLocked, match="in use by another occgen run"):
            write_preview(str(small_pairs), str(out), n=4)
    assert not (out / "preview.png").exists()
    sheet = write_preview(str(small_pairs), str(out), n=4)
    assert sheet == str(out / "preview.png")
    assert sorted(p.name for p in out.iterdir()) == [storage.LOCK, "preview.png"]
    first = (out / "preview.png").read_bytes()
    with pytest.raises(storage.OutputConflict, match="exists; pass --overwrite"):
        write_preview(str(small_pairs), str(out), n=2)
    assert (out / "preview.png").read_bytes() == first
    write_preview(str(small_pairs), str(out), n=2, overwrite=True)
    assert (out / "preview.png").read_bytes() != first


def test_a_failed_export_leaves_no_partial_shard_and_is_replaced_by_the_next(small_pairs, tmp_path, monkeypatch):
    pytest.importorskip("webdataset")
    from occgen.formats import webdataset
    from occgen.stages import export

    out = tmp_path / "wds"
    real, calls = webdataset.sample_key, []

    def failing(table, row):
        calls.append(1)
        if len(calls) == 150:
            raise OSError(28, "No space left on device")
        return real(table, row)

    monkeypatch.setattr(webdataset, "sample_key", failing)
    with pytest.raises(storage.WriteFailed, match=f"cannot write {out}: No space left on device"):
        export.export(str(small_pairs), str(out), samples_per_shard=100)
    shards = sorted(out.glob("shard-*.tar"))
    assert [p.name for p in shards] == ["shard-000000.tar"]  # the one finished shard, whole
    with tarfile.open(shards[0]) as tar:
        assert len({m.name.split(".")[0] for m in tar.getmembers()}) == 100
    assert not [p for p in out.iterdir() if p.name.startswith(".")  and p.name != storage.LOCK]  # no temporary left
    assert not (out / "_export.json").exists()
    monkeypatch.setattr(webdataset, "sample_key", real)
    record = export.export(str(small_pairs), str(out), samples_per_shard=100)  # no --overwrite needed
    assert record["samples"] == formats.read_manifest(small_pairs)["rows"]


def test_join_scenes_refuses_scenes_the_pairs_were_not_rendered_from(small_pairs, sample_objects, tmp_path):
    pytest.importorskip("webdataset")
    from occgen.stages.export import export as export_webdataset

    from conftest import compose_sample

    made_dir = small_pairs.parent / "scenes"
    made = formats.read_manifest(made_dir)
    other = compose_sample(sample_objects, tmp_path / "other", num=made["rows"], seed=4,
                           samples_per_shard=made["config"]["samples_per_shard"])
    assert [e["rows"] for e in formats.shard_entries(other)] == [e["rows"] for e in formats.shard_entries(made_dir)]
    with pytest.raises(InputError, match="was not rendered from"):
        export_webdataset(str(small_pairs), str(tmp_path / "wds"), join_scenes=str(other))
    assert not (tmp_path / "wds" / "_export.json").exists()
    assert made_dir.exists()


# --------------------------------------------------------------------------- the card is user data

def _card_sections(text: str) -> dict:
    """The card's level-2 sections, as markdown renders them: a fence opens a block that only a
    fence of at least its length closes; a '## ' line inside a block is text."""
    sections, name, fence = {}, None, None
    for line in text.splitlines():
        m = re.match(r"^(`{3,})", line)
        if fence is None and m:
            fence = m.group(1)
        elif fence is not None and re.fullmatch(r"`{%d,}\s*" % len(fence), line):
            fence = None
        elif fence is None and line.startswith("## "):
            name = line[3:]
            sections[name] = []
            continue
        if name:
            sections[name].append(line)
    return sections


@pytest.mark.parametrize("hostile", [
    "faces/x\n```\n## Injected\n<img src=x onerror=alert(1)>\n```",
    "a````b\n````\n## Injected",
    "---\ntitle: injected\n---",
])
def test_no_input_name_breaks_out_of_the_cards_blocks(sample_objects, hostile):
    import yaml

    from occgen.formats import card

    manifest = formats.read_manifest(sample_objects)
    benign = card.card_text(manifest)
    evil = dict(manifest, command=f"occgen extract --images '{hostile}'",
                config=dict(manifest["config"], images=hostile))
    text = card.card_text(evil)
    assert list(_card_sections(text)) == list(_card_sections(benign))  # no section injected
    head = lambda t: yaml.safe_load(t.split("\n---\n")[0].removeprefix("---\n"))  # noqa: E731
    assert head(text).keys() == head(benign).keys()
    assert hostile in text  # the name itself is still shown, in a block


# ------------------------------------------------------------- every writer fails in one line

def _small_files():
    import resource

    resource.setrlimit(resource.RLIMIT_FSIZE, (65536, 65536))  # EFBIG: the path a full disk takes


@pytest.mark.parametrize("command", ["train mr", "export webdataset", "export lance"])
def test_a_full_disk_is_one_line_naming_what_could_not_be_written(command, small_pairs, tmp_path):
    if command == "export lance":
        pytest.importorskip("lance")
    out = tmp_path / "out"
    args = {"train mr": ["train", "mr", "--pairs", small_pairs, "--out", out, "--epochs", 1],
            "export webdataset": ["export", small_pairs, "--out", out],
            "export lance": ["export", small_pairs, "--format", "lance", "--out", out]}[command]
    proc = subprocess.run([sys.executable, "-m", "occgen.cli.main", *map(str, args)], cwd=ROOT,
                          preexec_fn=_small_files, capture_output=True, text=True)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[-1].startswith(f"Error: cannot write {out}") and lines[-1].endswith("File too large"), lines
    assert not [p for p in out.rglob("*") if p.is_file() and not p.name.startswith(".occgen")]


@pytest.mark.parametrize("signum,code", [("TERM", 143), ("INT", 130)])
@pytest.mark.parametrize("part", [1, 2, 3])
def test_a_signal_while_lance_pulls_the_rows_ends_in_one_line(part, signum, code, small_pairs, tmp_path):
    """The signal is sent from Lance's own thread as it asks for a part: the run ends once the
    writer has returned, never while Lance's threads still hold Python's objects."""
    pytest.importorskip("lance")
    out = tmp_path / "lance"
    proc = subprocess.run([sys.executable, "-m", "occgen.cli.main", "export", str(small_pairs), "--format", "lance",
                           "--out", str(out), "--samples-per-shard", "100"], cwd=ROOT, capture_output=True, text=True,
                          env=dict(os.environ, OCCGEN_KILL_AT=f"export_part:{part}:{signum}", OCCGEN_PROGRESS="none"))
    assert proc.returncode == code, proc.stderr
    assert proc.stderr.strip().splitlines()[-1].endswith("run the same command again to resume"), proc.stderr
    assert "Fatal Python error" not in proc.stderr and "Traceback" not in proc.stderr
    assert not (out / "_export.json").exists()
    again = subprocess.run([sys.executable, "-m", "occgen.cli.main", "export", str(small_pairs), "--format", "lance",
                            "--out", str(out)], cwd=ROOT, capture_output=True, text=True)
    assert again.returncode == 0 and (out / "_export.json").exists(), again.stderr


def test_a_kill_point_that_is_not_one_is_one_line(small_pairs, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "occgen.cli.main", "render", "--scenes", str(small_pairs.parent / "scenes"),
                           "--out", str(tmp_path / "p")], cwd=ROOT, capture_output=True, text=True,
                          env=dict(os.environ, OCCGEN_KILL_AT="render_scene:abc"))
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "OCCGEN_KILL_AT: must be POINT" in proc.stderr.strip().splitlines()[-1]
