"""occgen hub: a pipeline's tables as one Hugging Face dataset repository, a config a table, with a
validation split of held-out identities, read back by ``datasets.load_dataset(REPO, CONFIG)``."""

import pytest

from occgen import formats
from occgen.train.loop import split_identities

from conftest import run_cli

datasets = pytest.importorskip("datasets")
yaml = pytest.importorskip("yaml")


def _header(path):
    text = path.read_text()
    assert text.startswith("---\n")
    return yaml.safe_load(text.split("---\n")[1])


def test_one_repository_a_config_a_table_split_by_held_out_identities(small_pairs, small_features, tmp_path,
                                                                      monkeypatch):
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "hf"))
    scenes = small_pairs.parent / "scenes"
    repo = tmp_path / "repo"
    proc = run_cli("hub", "--scenes", scenes, "--pairs", small_pairs, "--features", small_features, "--out", repo,
                   "--faces-license", "the shipped sample's terms", "--samples-per-file", 150)
    assert "held out" in proc.stdout
    people = set(formats.read_table(small_features, ["identity"]).column("identity").to_pylist())
    held_out = split_identities(people, 0.25, 0)  # as occgen train apdc draws them, by default
    for table, folder in (("scenes", scenes), ("pairs", small_pairs), ("features", small_features)):
        loaded = datasets.load_dataset(str(repo), table)
        assert set(loaded) == {"train", "validation"}
        rows = formats.read_table(folder, ["sample_id", "identity"]).to_pylist()
        want_val = sorted(r["sample_id"] for r in rows if r["identity"] in held_out)
        assert sorted(loaded["validation"]["sample_id"]) == want_val
        assert len(loaded["train"]) + len(loaded["validation"]) == len(rows)
        assert set(loaded["validation"]["identity"]) == held_out and not set(loaded["train"]["identity"]) & held_out
        assert len(list((repo / table).glob("train-*.parquet"))) == -(-(len(rows) - len(want_val)) // 150)
    pairs = datasets.load_dataset(str(repo), "pairs", split="train")
    assert pairs.features["label"].names[0] == "none" and pairs[0]["image"].size == (112, 112)  # decoded

    header = _header(repo / "README.md")
    assert header["license"] == "other" and header["task_categories"] == ["image-classification"]
    assert header["size_categories"] == ["n<1K"]
    assert [c["config_name"] for c in header["configs"]] == ["scenes", "pairs", "features"]
    card = (repo / "README.md").read_text()
    assert "the shipped sample's terms" in card and "CC BY 4.0" in card

    again = run_cli("hub", "--pairs", small_pairs, "--out", repo, check=False)
    assert again.returncode == 1 and "--overwrite" in again.stderr
    run_cli("hub", "--pairs", small_pairs, "--out", repo, "--overwrite", "--val-fraction", 0.5, "--license",
            "cc-by-4.0")
    assert sorted(p.name for p in repo.iterdir() if not p.name.startswith(".")) == ["README.md", "pairs"]
    assert _header(repo / "README.md")["license"] == "cc-by-4.0"


def test_a_stage_folders_own_card_carries_the_hubs_keys(small_pairs):
    header = _header(small_pairs / "_README.md")
    assert header["license"] == "other" and header["size_categories"] == ["n<1K"]
    assert header["task_categories"] == ["image-classification"]
    assert "CC BY 4.0" in (small_pairs / "_README.md").read_text()


def test_hub_refuses_what_it_cannot_publish(small_pairs, tmp_path):
    none = run_cli("hub", "--out", tmp_path / "a", check=False)
    assert none.returncode != 0 and "at least one folder" in none.stderr
    wrong = run_cli("hub", "--scenes", small_pairs, "--out", tmp_path / "b", check=False)
    assert wrong.returncode != 0 and "pairs" in wrong.stderr
    inside = run_cli("hub", "--pairs", small_pairs, "--out", small_pairs / "repo", check=False)
    assert inside.returncode != 0
    bad = run_cli("hub", "--pairs", small_pairs, "--out", tmp_path / "c", "--license", "Not An Id", check=False)
    assert bad.returncode != 0 and "license" in bad.stderr
