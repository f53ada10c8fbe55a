"""How long work shows its progress where there is no terminal: ``occgen --progress``."""

import pytest

from conftest import SAMPLE, run_cli


def _compose(tmp_path, sample_objects, *before):
    return run_cli(*before, "compose", "--faces", SAMPLE / "faces", "--objects", sample_objects, "--out",
                   tmp_path / "scenes", "--num", 200, "--samples-per-shard", 10, "--overwrite")


def test_without_a_terminal_progress_is_a_few_plain_lines(tmp_path, sample_objects):
    """auto under a pipe (as under a scheduler, CI or nohup): log lines, no carriage returns, at most
    one per 5% and one at the end."""
    err = _compose(tmp_path, sample_objects).stderr
    lines = [line for line in err.splitlines() if line.startswith("compose: ")]
    assert "\r" not in err
    assert 2 <= len(lines) <= 22, err
    assert lines[-1].startswith("compose: 200/200 sample (100%)")
    shares = [int(line.split("(")[1].split("%")[0]) for line in lines]
    assert shares == sorted(shares)


@pytest.mark.parametrize("how", [("--progress", "none"), ("env", "none")])
def test_progress_none_writes_no_progress(tmp_path, sample_objects, how, monkeypatch):
    if how[0] == "env":
        monkeypatch.setenv("OCCGEN_PROGRESS", "none")
        proc = _compose(tmp_path, sample_objects)
    else:
        proc = _compose(tmp_path, sample_objects, *how)
    assert "compose:" not in proc.stderr and "wrote 200 rows" in proc.stdout


def test_progress_bar_is_the_bar_even_without_a_terminal(tmp_path, sample_objects):
    err = _compose(tmp_path, sample_objects, "--progress", "bar").stderr
    assert "100%|" in err and "sample/s]" in err  # tqdm's own format


def test_a_bad_progress_mode_is_refused(tmp_path):
    proc = run_cli("--progress", "loud", "inspect", tmp_path, check=False)
    assert proc.returncode == 2 and "loud" in proc.stderr
