"""Evaluation: protocol readers, the 10-fold protocol, and an end-to-end run."""

import json
import pickle

import cv2
import numpy as np
import pytest

from occgen.evaluation import protocols
from occgen.evaluation.protocols import ProtocolError, read_bin, read_cplfw, read_lfw, write_lfw_pairs
from occgen.evaluation.verification import THRESHOLDS, ten_fold_accuracy
from occgen.sim import moves

from conftest import LFW, PROTOCOLS, run_cli


def test_lfw_reader_parses_the_official_pairs_file(tmp_path):
    pairs = read_lfw(str(PROTOCOLS / "lfw_pairs.txt"), "/lfw")
    assert len(pairs) == 6000
    for fold in range(10):  # LFW lays out each fold as 300 matched then 300 mismatched pairs
        chunk = pairs[600 * fold:600 * (fold + 1)]
        assert [p.same for p in chunk] == [True] * 300 + [False] * 300
    first = pairs[0]
    assert first.first.path == "/lfw/Abel_Pacheco/Abel_Pacheco_0001.jpg"
    assert first.second.path == "/lfw/Abel_Pacheco/Abel_Pacheco_0004.jpg"
    mismatched = pairs[300]
    assert mismatched.first.key.split("/")[0] != mismatched.second.key.split("/")[0]
    bad = tmp_path / "bad.txt"
    bad.write_text("1\t1\nAbel_Pacheco\t1\nAbel_Pacheco\t1\t4\n")
    read = read_lfw(str(bad), "/lfw")
    assert len(read) == 1 and len(read.skipped) == 1 and "line 2" in read.skipped[0]
    short = tmp_path / "short.txt"
    short.write_text("10\t300\nAbel_Pacheco\t1\t4\n")
    assert "header promises" in read_lfw(str(short), "/lfw").skipped[0]
    with pytest.raises(ProtocolError, match="first line"):
        read_lfw(str(PROTOCOLS / "pairs_CPLFW.txt"), "/lfw")


def test_cplfw_reader_with_and_without_header(tmp_path):
    pairs = read_cplfw(str(PROTOCOLS / "pairs_CPLFW.txt"), "/cplfw")
    assert len(pairs) == 6000 and sum(p.same for p in pairs) == 3000
    assert pairs[0].first.key == "Ingrid_Betancourt_1.jpg" and pairs[0].second.key == "Ingrid_Betancourt_2.jpg"
    assert pairs[0].same
    lines = (PROTOCOLS / "pairs_CPLFW.txt").read_text().splitlines()
    bare = tmp_path / "bare.txt"
    bare.write_text("\n".join(lines[1:]) + "\n")
    assert read_cplfw(str(bare), "/cplfw") == pairs
    odd = tmp_path / "odd.txt"
    odd.write_text("\n".join(lines[1:4]) + "\n")
    assert len(read_cplfw(str(odd), "/cplfw")) == 1
    assert "not two per pair" in read_cplfw(str(odd), "/cplfw").skipped[0]
    mixed = tmp_path / "mixed.txt"
    mixed.write_text("A_1.jpg 1\nB_1.jpg 0\nC_1.jpg 1\nC_2.jpg 1\nD_1.jpg\nD_2.jpg 1\n")
    got = read_cplfw(str(mixed), "/cplfw")
    assert [p.first.key for p in got] == ["C_1.jpg"]
    assert "disagree" in got.skipped[0] and "line 5" in got.skipped[1]


def _jpeg(seed):
    img = np.random.default_rng(seed).integers(0, 255, (112, 112, 3), dtype=np.uint8)
    return cv2.imencode(".jpg", img)[1].tobytes()


@pytest.mark.parametrize("protocol_version", [2, 4])
def test_bin_reads_back(tmp_path, protocol_version):
    images = [_jpeg(i) for i in range(6)]
    issame = [True, False, True]
    path = tmp_path / "lfw.bin"
    path.write_bytes(pickle.dumps((images, issame), protocol=protocol_version))
    pairs = read_bin(str(path))
    assert [p.same for p in pairs] == issame
    assert pairs[1].first.read() == images[2] and pairs[1].second.read() == images[3]
    # numpy arrays of bytes and bools, as some exporters write them
    path.write_bytes(pickle.dumps((np.array(images, dtype=object), np.array(issame)), protocol=protocol_version))
    assert [p.same for p in read_bin(str(path))] == issame


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def test_bin_that_would_run_code_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.bin"
    path.write_bytes(pickle.dumps(([_Exploit(marker)], [True])))
    with pytest.raises(ProtocolError, match="refused and nothing was run"):
        read_bin(str(path))
    assert not marker.exists()
    proc = run_cli("eval", "--protocol", "bin", "--pairs", path, "--objects", tmp_path, "--out", tmp_path / "r",
                   check=False)
    assert proc.returncode != 0 and not marker.exists()


def _reference_ten_fold(dist, same, valid):
    """A direct, loop-by-loop computation of the insightface protocol."""
    n = len(dist)
    sizes = [n // 10 + (1 if k < n % 10 else 0) for k in range(10)]
    starts = np.cumsum([0] + sizes)
    accs = []
    for k in range(10):
        test = list(range(starts[k], starts[k + 1]))
        train = [i for i in range(n) if i not in test]
        best_t, best_acc = None, -1.0
        for t in THRESHOLDS:
            acc = sum(1 for i in train if valid[i] and (dist[i] < t) == same[i]) / len(train)
            if acc > best_acc:
                best_t, best_acc = t, acc
        accs.append(sum(1 for i in test if valid[i] and (dist[i] < best_t) == same[i]) / len(test))
    return np.mean(accs), np.std(accs)


def test_ten_fold_matches_a_direct_computation():
    rng = np.random.default_rng(5)
    n = 437  # folds of unequal size
    same = rng.random(n) < 0.5
    dist = np.where(same, rng.normal(0.8, 0.3, n), rng.normal(1.6, 0.35, n)).clip(0, 4)
    valid = rng.random(n) > 0.03
    got = ten_fold_accuracy(dist, same, valid)
    want = _reference_ten_fold(dist, same, valid)
    assert got["mean"] == pytest.approx(want[0], abs=1e-12) and got["std"] == pytest.approx(want[1], abs=1e-12)
    assert 0.7 < got["mean"] < 0.97  # overlapping distributions: neither trivial nor perfect
    assert ten_fold_accuracy(dist, same, np.zeros(n, bool))["mean"] == 0.0  # failures are errors


def test_write_lfw_pairs_uses_the_real_file_numbers(tmp_path):
    path = tmp_path / "pairs.txt"
    n = write_lfw_pairs(str(path), str(LFW), ["George_W_Bush", "Tony_Blair"])
    pairs = read_lfw(str(path), str(LFW))
    assert len(pairs) == n and sum(p.same for p in pairs) == n // 2
    assert all(protocols.Face.read(p.first) and protocols.Face.read(p.second) for p in pairs)


def test_eval_end_to_end_on_lfw_photos(tmp_path, small_models, sample_objects):
    pytest.importorskip("torch")
    pytest.importorskip("dlib")
    from occgen.stages.extract import ExtractConfig, extract

    from conftest import SAMPLE

    objects_val = tmp_path / "objects_val"
    extract(ExtractConfig(annotations=str(SAMPLE / "coco" / "instances_val2017.json"),
                          images=str(SAMPLE / "coco" / "images"), split="val"), str(objects_val))
    pairs = tmp_path / "pairs.txt"
    write_lfw_pairs(str(pairs), str(LFW), ["George_W_Bush", "Tony_Blair", "Colin_Powell"])
    lines = pairs.read_text().splitlines()
    lines[1] = "George_W_Bush\t1\t999"  # a photo that does not exist: a failure, not dropped
    pairs.write_text("\n".join(lines) + "\n")
    apdc, mr = small_models
    out = tmp_path / "report"
    proc = run_cli("eval", "--protocol", "lfw", "--pairs", pairs, "--images", LFW, "--objects", objects_val,
                   "--apdc", apdc, "--mr", mr, "--out", out, "--levels", "0,0.5", "--max-pairs", "120",
                   "--steps", "4,8")
    assert "Table I" in proc.stdout and "Table II" in proc.stdout
    assert "### step 4 camera units" in proc.stdout and "### step 8 camera units" in proc.stdout
    report = json.loads((out / "report.json").read_text())
    assert report["pairs"] == 120 and report["pairs_failed"] == 1 and report["failed_pairs"] == [0]
    assert set(report["table1"]) == {"0", "0.5"}
    assert set(report["table2"]) == {"4", "8"}
    t1 = report["table1"]
    assert t1["0"]["mean"] > t1["0.5"]["mean"]
    assert t1["0"]["paper"] == 99.81 and t1["0.5"]["paper"] == 89.75
    for t2 in report["table2"].values():
        assert set(t2) == {"baseline", "apdc_1", "apdc_2", "apdc_3", "apdc_mr", "apdc_mr_3", "oracle", "clean"}
        # the closed loop starts as the full method does, and only goes on where the APDC asks
        assert t2["apdc_mr_3"]["moves"] >= t2["apdc_mr"]["moves"] and t2["apdc_mr_3"]["moves"] <= 6
        assert t2["clean"]["mean"] == t1["0"]["mean"]  # the same clean probes
        assert t2["clean"]["mean"] >= 0.9
        assert t2["baseline"]["moves"] == 0 and 1 <= t2["apdc_mr"]["moves"] <= 2 and t2["oracle"]["moves"] <= 1
        assert t2["apdc_3"]["moves"] >= t2["apdc_1"]["moves"]
        for row in t2.values():
            lo, hi = row["ci95"]
            assert 0 <= lo <= row["mean"] + 0.05 and row["mean"] - 0.05 <= hi <= 1
            assert 0 <= row["p_vs_baseline"] <= 1
        assert t2["baseline"]["p_vs_baseline"] == 1.0 and t2["apdc_1"]["p_vs_apdc_1"] == 1.0
        assert t2["apdc_mr"]["paper"] == 99.8 and abs(t2["apdc_mr"]["paper_gap_recovered"] - 0.998) < 1e-3
    # the steps share one embedding cache: baseline, oracle and clean are the same in both
    # (their comparisons with APDC-1, which moves with the step, may differ)
    shared = ("mean", "std", "ci95", "moves", "travel", "p_vs_baseline")
    for name in ("baseline", "oracle", "clean"):
        assert {k: report["table2"]["4"][name][k] for k in shared} == {k: report["table2"]["8"][name][k] for k in shared}
    assert report["table2"]["4"]["apdc_1"]["travel"] < report["table2"]["8"]["apdc_1"]["travel"]
    assert report["probes_not_placed"] == {"0": 0, "0.5": 0, "table2": 0}
    assert report["alignment"].get("not_found", 0) == 0 and report["alignment"]["unreadable"] == 1
    assert report["alignment_cache"]["reused"] + report["alignment_cache"]["aligned"] == sum(report["alignment"].values())
    assert list(report["seconds_by_part"]) == ["setup", "align", "first faces", "table I", "table II", "probes drawn"]
    assert sum(report["seconds_by_part"].values()) <= report["seconds"] + 0.1
    # the APDC's wrong first calls, by kind, recounted from its confusion; its validation scenes' beside
    confusion = np.array(report["apdc_confusion"]["matrix"])
    kinds = report["apdc_confusion"]["wrong_by_kind"]
    assert sum(kinds.values()) == report["apdc_confusion"]["wrong"] == confusion.sum() - np.trace(confusion)
    assert kinds["none_for_a_move"] == confusion[1:, 0].sum() and kinds["move_for_none"] == confusion[0, 1:].sum()
    val = report["apdc_validation"]
    assert val["calls"] == sum(map(sum, json.loads((apdc.parent / "apdc.metrics.json").read_text())["confusion"]))
    assert "validation scenes" in (out / "report.md").read_text()
    # eval follows the measure of the APDC's training scenes (composed at compose's default, the
    # crop's): so the probes take those scenes' occluder sizes, and say so
    # every miss of the full method is put down to one cause, recounted here from the per-pair table
    import pyarrow.parquet as pq

    from occgen.evaluation.names import method_prefix
    from occgen.stages.compose import SCALES

    table = pq.read_table(out / "pairs.parquet").to_pydict()
    for step, block in report["table2_misses"]["steps"].items():
        full, oracle = method_prefix(float(step), "apdc_mr"), method_prefix(float(step), "oracle")
        miss = [i for i, (a, b) in enumerate(zip(table[f"{full}_correct"], table[f"{oracle}_correct"])) if b and not a]
        wrong = [i for i in miss if table["t2_apdc_choice"][i] != table["t2_way_out"][i]]
        short = [i for i in miss if i not in wrong and table[f"{full}_travel"][i] < table["t2_needed"][i]]
        assert block["misses"] == len(miss) and block["counts"] == {
            "wrong_direction": len(wrong), "too_short": len(short), "recognizer": len(miss) - len(wrong) - len(short)}
    assert "misses (pairs the oracle gets right and it gets wrong)" in (out / "report.md").read_text()
    dist = report["probe_distribution"]
    assert report["occlusion_of"] == "image" and not report["pair_warnings"]
    assert dist["source"]["gain"] == dist["source"]["scale"] == "the APDC's training scenes"
    assert dist["values"]["gain"] == [1.5, 4.0] and dist["values"]["scale"] == list(SCALES["image"])
    assert report["views_reused"] > 0
    assert report["paper"]["gap_recovered"]["apdc_mr"] > 0.99
    # every method against every other, per step, recomputable from its discordant counts
    from scipy import stats as scipy_stats

    for step, pw in report["pairwise"].items():
        names = pw["methods"]
        assert names == list(report["table2"][step])
        for i, _a in enumerate(names):
            assert pw["p"][i][i] == 1.0 and pw["only_right"][i][i] == 0
            for j, _b in enumerate(names):
                k, n = pw["only_right"][i][j], pw["only_right"][i][j] + pw["only_right"][j][i]
                want = 1.0 if n == 0 else scipy_stats.binomtest(min(k, n - k), n, 0.5).pvalue
                assert abs(pw["p"][i][j] - want) < 1e-9 and pw["p"][i][j] == pw["p"][j][i]
        assert pw["p"][names.index("apdc_1")][names.index("baseline")] == report["table2"][step]["apdc_1"]["p_vs_baseline"]
    # the APDC's confusion on the Table II probes: every probe once, its diagonal the direction accuracy
    c = np.array(report["apdc_confusion"]["matrix"])
    assert report["apdc_confusion"]["labels"] == ["none", "left", "right", "up", "down"]
    assert c.sum() == 120 and abs(np.trace(c) / c.sum() - report["apdc_direction_accuracy"]) < 1e-12
    # the closed loop's stopping rule is the one the APDC's checkpoint fitted, recorded
    from occgen.train import load_checkpoint

    rule = report["closed_loop_rule"]
    assert rule == load_checkpoint(str(apdc), "apdc")["loop_rule"] and rule["log_threshold"] <= np.log(0.5)
    md = (out / "report.md").read_text()
    assert "Occlusion is a share of the whole 112x112 crop" in md
    assert "The paper's claim, that two moves of the full method beat the APDC's three" in md
    assert "| true way out | none | left | right | up | down |" in md and "stopping rule" in md
    for name in ["report.md", "accuracy.png", "roc.png", "preview.png"]:
        assert (out / name).stat().st_size > 0
    _check_pairs_table(out, report)


def _check_pairs_table(out, report):
    """report/pairs.parquet holds every figure of the report, pair by pair: the accuracies, each
    fold's threshold and every McNemar p-value are recomputed from it alone."""
    import pyarrow.parquet as pq
    from scipy import stats as scipy_stats

    from occgen.evaluation.names import level_prefix, method_prefix

    t = pq.read_table(out / "pairs.parquet").to_pandas()
    assert len(t) == report["pairs"] and list(t["pair"]) == sorted(t["pair"])
    failed = t[t["failure"] != ""]
    assert list(failed["pair"]) == report["failed_pairs"] and failed["failure"].iloc[0] == "second face unreadable"
    assert failed.filter(like="_distance").isna().all().all() and not failed.filter(like="_correct").any().any()
    folds = np.array_split(np.arange(len(t)), 10)
    assert [int(t["fold"].iloc[f[0]]) for f in folds] == list(range(10))

    def figures(prefix, row):
        correct = t[f"{prefix}_correct"].to_numpy()
        accs = [correct[f].mean() for f in folds]
        assert abs(np.mean(accs) - row["mean"]) < 1e-12 and abs(np.std(accs) - row["std"]) < 1e-12
        assert [float(t[f"{prefix}_threshold"].iloc[f[0]]) for f in folds] == row["fold_thresholds"]
        # the call is the distance against the fold's threshold
        d, thr, same = t[f"{prefix}_distance"], t[f"{prefix}_threshold"], t["same"]
        ok = d.notna()
        assert (((d[ok] < thr[ok]) == same[ok]) == t.loc[ok, f"{prefix}_correct"]).all()
        return correct

    for level, row in report["table1"].items():
        figures(level_prefix(float(level)), row)
    for step, rows in report["table2"].items():
        right = {name: figures(method_prefix(float(step), name), row) for name, row in rows.items()}
        for name in rows:
            if name != "clean":
                moves = t[f"{method_prefix(float(step), name)}_moves"][t["failure"] == ""]
                assert abs(moves.mean() - rows[name]["moves"]) < 1e-9
        pw = report["pairwise"][step]
        for i, a in enumerate(pw["methods"]):
            for j, b in enumerate(pw["methods"]):
                k, m = int(np.sum(right[a] & ~right[b])), int(np.sum(~right[a] & right[b]))
                want = 1.0 if k + m == 0 else scipy_stats.binomtest(min(k, m), k + m, 0.5).pvalue
                assert abs(pw["p"][i][j] - want) < 1e-9
        # Table II by level and by way out: the same per-pair calls, grouped; every pair in one group
        by_level = report["table2_by_level"]["steps"][step]
        assert sum(by_level["pairs"]) == len(t)
        by_way = report["table2_by_way_out"]["steps"][step]
        for g, name in enumerate(by_way["groups"]):
            rows_g = t["t2_way_out"] == name
            assert by_way["pairs"][g] == rows_g.sum()
            assert abs(by_way["accuracy"]["apdc_mr"][g] - right["apdc_mr"][rows_g.to_numpy()].mean()) < 1e-12
    # the APDC's accuracy per way out is its confusion matrix's recall
    c = np.array(report["apdc_confusion"]["matrix"])
    names = report["apdc_confusion"]["labels"]
    for g, name in enumerate(report["table2_by_way_out"]["directions"]):
        k = names.index(name)
        assert abs(report["table2_by_way_out"]["apdc_direction_accuracy"][g] - c[k, k] / c[k].sum()) < 1e-12
    # operating points rest on the pairs with both faces found, and say how many impostors
    roc = report["table2"]["4"]["apdc_mr"]["roc"]
    assert roc["pairs"] == len(t) - len(failed) and roc["impostors"] == int((~t["same"][t["failure"] == ""]).sum())
    assert [p["false_accepts_allowed"] for p in roc["tar_at_far"]] == [int(f * roc["impostors"] + 1e-9)
                                                                        for f in (0.1, 0.01, 0.001)]


def test_operating_points_against_direct_computations():
    from occgen.evaluation.verification import roc_figures

    rng = np.random.default_rng(3)
    same = rng.random(400) < 0.5
    dist = np.round(rng.random(400) * 2, 2)  # rounded: ties between matched and mismatched pairs
    dist[same] *= 0.7
    valid = np.ones(400, bool)
    valid[[5, 9]] = False
    r = roc_figures(dist, same, valid)
    d, s = dist[valid], same[valid]
    g, i = d[s], d[~s]
    assert r["genuine"] == len(g) and r["impostors"] == len(i) and r["pairs"] == 398
    # AUC: the share of (matched, mismatched) couples in which the matched pair is closer, ties half
    auc = (np.sum(g[:, None] < i[None, :]) + 0.5 * np.sum(g[:, None] == i[None, :])) / (len(g) * len(i))
    assert abs(r["auc"] - auc) < 1e-12
    # TAR at FAR: the best accept rate over every threshold that accepts few enough impostors
    for pt in r["tar_at_far"]:
        allowed = int(np.floor(pt["far"] * len(i) + 1e-9))
        best = max([np.mean(g <= t) for t in np.unique(d) if np.sum(i <= t) <= allowed] or [0.0])
        assert abs(pt["tar"] - best) < 1e-12 and pt["false_accepts_allowed"] == allowed
    # EER: between the two error rates at the thresholds around their crossing
    cuts = np.unique(d)
    far = np.array([np.mean(i <= t) for t in cuts])
    frr = np.array([np.mean(g > t) for t in cuts])
    k = int(np.argmax(far >= frr))
    assert min(far[k], frr[k - 1]) - 1e-12 <= r["eer"] <= max(far[k - 1], frr[k]) + 1e-12
    # a perfect separation: AUC 1, EER 0, TAR 1 at every FAR
    perfect = roc_figures(np.r_[np.zeros(50), np.ones(50)], np.r_[np.ones(50, bool), np.zeros(50, bool)])
    assert perfect["auc"] == 1.0 and perfect["eer"] == 0.0 and all(p["tar"] == 1.0 for p in perfect["tar_at_far"])


def test_a_fixed_threshold_is_used_in_every_fold():
    from occgen.evaluation.verification import verify

    rng = np.random.default_rng(4)
    same = rng.random(100) < 0.5
    dist = rng.random(100) * (1.5 - same)
    r = verify(dist, same, fixed=0.4)
    assert r["thresholds"] == [0.4] * 10 and (r["right"] == ((dist < 0.4) == same)).all()
    assert abs(r["mean"] - np.mean([r["right"][f].mean() for f in np.array_split(np.arange(100), 10)])) < 1e-12


def test_paired_statistics_against_direct_computations():
    from scipy import stats as scipy_stats

    from occgen.evaluation import statistics

    rng = np.random.default_rng(0)
    a = rng.random(300) < 0.9
    b = a.copy()
    flip = rng.choice(300, 25, replace=False)
    b[flip] = ~b[flip]
    only_a, only_b = int(np.sum(a & ~b)), int(np.sum(~a & b))
    expected = scipy_stats.binomtest(min(only_a, only_b), only_a + only_b, 0.5).pvalue
    assert abs(statistics.mcnemar_exact(a, b) - expected) < 1e-12
    assert statistics.mcnemar_exact(a, a) == 1.0
    lo, hi = statistics.wilson_interval(a)
    ci = scipy_stats.binomtest(int(a.sum()), len(a)).proportion_ci(0.95, method="wilson")
    assert abs(lo - ci.low) < 1e-9 and abs(hi - ci.high) < 1e-9

    # per-pair correctness averages, fold by fold, to the protocol's accuracy
    dist = rng.random(200) * 2
    same = rng.random(200) < 0.5
    dist[same] *= 0.6
    valid = np.ones(200, bool)
    valid[[3, 50]] = False
    right = statistics.correct_per_pair(dist, same, valid)
    r = ten_fold_accuracy(dist, same, valid)
    assert np.allclose([right[f].mean() for f in np.array_split(np.arange(200), 10)], r["folds"])
    assert not right[3] and not right[50]


def test_max_pairs_takes_a_balanced_subset_spread_over_the_folds():
    from occgen.evaluation.statistics import balanced_subset

    same = np.array(([True] * 30 + [False] * 30) * 10)  # LFW's layout: each fold matched, then mismatched
    chosen = balanced_subset(same, 40)
    assert len(chosen) == 40 and same[chosen].sum() == 20
    folds = np.array_split(np.arange(600), 10)
    per_fold = [np.isin(chosen, f).sum() for f in folds]
    assert per_fold == [4] * 10
    sub_folds = np.array_split(chosen, 10)  # the subset's own folds fall inside the original ones
    assert all(np.isin(sf, f).all() for sf, f in zip(sub_folds, folds))
    assert [int(same[sf].sum()) for sf in sub_folds] == [2] * 10


def test_probe_distribution_follows_the_apdc_then_the_options():
    from occgen.evaluation.probes import EvalConfig, probe_distribution

    cfg = EvalConfig(protocol="lfw", pairs="p.txt", objects="o", gain=(2.0, 3.0), occlusion_of="region")
    trained = {"gain": [1.0, 1.2], "scale": [1.1, 1.3], "occlusion": [0.3, 0.5], "across": 0.1, "soften": 0.5,
               "tolerance": 0.02, "max_rescales": 3, "max_redraws": 10}
    occ, used = probe_distribution(cfg, trained)
    assert occ.gain == (2.0, 3.0) and occ.scale == (1.1, 1.3) and occ.across == 0.1 and occ.soften == 0.5
    assert used["source"]["gain"] == "option" and used["source"]["scale"] == "the APDC's training scenes"
    occ, used = probe_distribution(EvalConfig(protocol="lfw", pairs="p.txt", objects="o"), None)
    assert occ.gain == (1.5, 4.0) and set(used["source"].values()) == {"compose's default"}


def test_no_face_is_lost_at_detection_on_real_lfw_photos():
    """The photos of lfw-dev-fold10 where dlib's HOG detector finds no face: the CNN detector
    aligns each; a photo with no face at all is aligned at its centre only when asked."""
    pytest.importorskip("dlib")
    from occgen.core import imageio
    from occgen.inputs.faces import align
    from occgen.sim import template

    from conftest import SHARED

    root = SHARED / "lfw-dev-fold10" / "lfw-deepfunneled"
    for name in ["Micky_Ward/Micky_Ward_0001.jpg", "Pierce_Brosnan/Pierce_Brosnan_0006.jpg",
                 "Rob_Ramsay/Rob_Ramsay_0001.jpg"]:
        rgb = imageio.decode_rgb((root / name).read_bytes())
        detector, _ = align._dlib_models()
        assert len(detector(rgb, 1)) == 0  # HOG alone loses it
        crop, how = align.canonical_with_path(rgb)
        assert how == "cnn" and crop.shape == (*template.size()[::-1], 3)
        # the crop is a face: its eyes land near the template's (landmarks found again on the crop)
        points = align.five_points(align.locate_face(cv2.resize(crop, (224, 224)))[0]) / 2
        assert np.abs(points[:2] - template.landmarks()[:2]).max() < 6
    blank = np.full((250, 250, 3), 128, np.uint8)
    with pytest.raises(align.NoFace, match="HOG and CNN"):
        align.canonical_with_path(blank)
    _, how = align.canonical_with_path(blank, centre_fallback=True)
    assert how == "centre"


def test_the_closed_loops_stopping_rule_is_fitted_on_validation_scenes_and_obeyed():
    pytest.importorskip("torch")
    from occgen.evaluation import active
    from occgen.models.policy import fit_loop_rule

    rng = np.random.default_rng(3)
    labels = np.array([0] * 40 + [1] * 60)
    log_none = np.log(np.concatenate([rng.uniform(0.3, 1.0, 40), rng.uniform(1e-30, 0.4, 60)]))
    rule = fit_loop_rule(log_none, labels, rate=0.95)
    occluded = np.sort(log_none[40:])
    assert occluded[55] <= rule["log_threshold"] <= occluded[57]  # the 95% quantile of 60 occluded scenes
    assert rule["miss_rate"] == float((log_none[40:] >= rule["log_threshold"]).mean()) <= 0.05
    assert rule["false_move_rate"] == float((log_none[:40] < rule["log_threshold"]).mean())
    assert rule["val_clear_scenes"] == 40 and rule["val_occluded_scenes"] == 60 and rule["accept_only_if_none_rises"]
    assert fit_loop_rule(np.log(np.full(10, 0.9)), np.ones(10, int))["log_threshold"] == np.log(0.5)  # never above a coin's toss
    # saturated probabilities keep their order in logs: a rule fitted there still separates them
    assert fit_loop_rule(np.array([-200.0, -150.0, -100.0, -0.001]), np.array([1, 1, 1, 0]))["false_move_rate"] == 0.0

    class Fake:
        """An APDC that says 'left' from everywhere, its probability of none a function of where the
        camera stands (``none_at``); and an MR that always asks for twice the trial move."""
        move_set = moves.AXIS

        def __init__(self, none_at):
            self.none_at = none_at

        def features(self, keys, render):  # (embeddings, the APDC's log-probabilities) of the views
            p = np.array([self.none_at(abs(float(k[2]))) for k in keys])
            return None, np.log(np.stack([p, 1 - p, 0 * p + 1e-9, 0 * p + 1e-9, 0 * p + 1e-9], 1))

        def ratios(self, x_t, x_next, mr=None):
            return np.full(len(x_t), 0.5)

        def keep_layers(self, scene):
            pass

    scene = active.Scene(np.zeros((112, 112, 3), np.uint8), None, 0.0, 0.0, 2.0)
    probes = [active.Probe(scene, 1, 8.0, 0.3)]
    falls = Fake(lambda x: {0.0: 0.1, 8.0: 0.2, 16.0: 0.15}.get(x, 0.0))  # clearest after the first round
    rises = Fake(lambda x: 0.1 + x / 100)
    free = active.run_apdc_mr(falls, probes, "t", 4.0, 40.0, rounds=3)
    assert free.moves[0] == 6 and free.travel[0] == 24.0 and abs(free.offsets[0, 0]) == 24.0
    # the second round's move makes the APDC less sure of a clear view: undone, and the loop stops
    undone = active.run_apdc_mr(falls, probes, "t", 4.0, 40.0, rounds=3, rule={"log_threshold": np.log(0.3),
                                                                              "accept_only_if_none_rises": True})
    assert abs(undone.offsets[0, 0]) == 8.0 and undone.moves[0] == 5 and undone.travel[0] == 24.0
    # the APDC not sure enough of an occlusion after the first round: no second round at all
    stopped = active.run_apdc_mr(falls, probes, "t", 4.0, 40.0, rounds=3, rule={"log_threshold": np.log(0.15)})
    assert abs(stopped.offsets[0, 0]) == 8.0 and stopped.moves[0] == 2 and stopped.travel[0] == 8.0
    # moves after which the APDC grows surer of a clear view are kept
    kept = active.run_apdc_mr(rises, probes, "t", 4.0, 40.0, rounds=3, rule={"log_threshold": np.log(0.3),
                                                                            "accept_only_if_none_rises": True})
    assert abs(kept.offsets[0, 0]) == 24.0 and kept.moves[0] == 6
    # the first round is the paper's full method, whatever the rule
    first = active.run_apdc_mr(falls, probes, "t", 4.0, 40.0, rounds=1, rule={"log_threshold": -np.inf})
    assert abs(first.offsets[0, 0]) == 8.0 and first.moves[0] == 2


def test_probes_under_another_measure_than_the_apdcs_scenes_take_that_measures_sizes():
    from occgen.evaluation.probes import EvalConfig, probe_distribution
    from occgen.stages.compose import SCALES

    trained_on = {"gain": [2.0, 3.0], "scale": [0.9, 1.5], "occlusion": [0.2, 0.6], "occlusion_of": "region",
                  "across": 0.25, "soften": 0.8, "tolerance": 0.02, "max_rescales": 3, "max_redraws": 10}
    same, dist = probe_distribution(EvalConfig(protocol="lfw", pairs="p", objects="o", occlusion_of="region"),
                                    trained_on)
    assert same.occlusion_of == "region" and same.gain == (2.0, 3.0) and dist["source"]["gain"] == "the APDC's training scenes"
    other, dist = probe_distribution(EvalConfig(protocol="lfw", pairs="p", objects="o", occlusion_of="image"),
                                     trained_on)
    assert other.occlusion_of == "image" and other.scale == SCALES["image"] and other.gain == (1.5, 4.0)
    assert dist["source"]["scale"] == "compose's default" and dist["values"]["scale"] == list(SCALES["image"])


def test_the_trained_threshold_is_chosen_on_training_scenes_and_used_by_eval(tmp_path, small_models, small_features,
                                                                               sample_objects):
    pytest.importorskip("dlib")
    import pyarrow.parquet as pq

    from occgen import formats
    from occgen.train import load_checkpoint

    apdc, mr = small_models
    ck = load_checkpoint(str(apdc), "apdc")
    chosen = ck["verification_threshold"]
    assert ck["metrics"]["verification_threshold"] == chosen
    # recomputed from the features: every two clear training scenes, the best balanced accuracy
    t = formats.read_table(str(small_features), ["identity", "label", "embedding"]).to_pandas()
    t = t[t["identity"].isin(ck["metrics"]["train_identities"]) & (t["label"] == 0)]
    emb = np.stack(t["embedding"].to_numpy()).astype(np.float64)
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    ids = t["identity"].to_numpy()
    i, j = np.triu_indices(len(t), 1)
    d = ((emb[i] - emb[j]) ** 2).sum(1)
    same = ids[i] == ids[j]
    assert chosen["matched_pairs"] == same.sum() and chosen["mismatched_pairs"] == (~same).sum()
    balanced = [((d[same] < x).mean() + (d[~same] >= x).mean()) / 2 for x in THRESHOLDS]
    assert abs(balanced[int(np.argmax(balanced))] - balanced[int(round(chosen["value"] / 0.01))]) < 1e-12

    pairs = tmp_path / "pairs.txt"
    write_lfw_pairs(str(pairs), str(LFW), ["George_W_Bush", "Tony_Blair", "Colin_Powell"])
    common = ["eval", "--protocol", "lfw", "--pairs", pairs, "--images", LFW, "--objects", sample_objects,
              "--split", "train", "--apdc", apdc, "--levels", "0,0.5", "--max-pairs", "40", "--steps", "4"]
    for option, value in (("train", chosen["value"]), ("0.37", 0.37)):
        out = tmp_path / f"report-{option}"
        run_cli(*common, "--threshold", option, "--out", out)
        report = json.loads((out / "report.json").read_text())
        assert report["threshold"]["kind"] == ("train" if option == "train" else "fixed")
        assert report["table1"]["0.5"]["fold_thresholds"] == [value] * 10
        table = pq.read_table(out / "pairs.parquet").to_pandas()
        assert (table["t2_s4_apdc_1_threshold"] == value).all()
        assert "the same in every fold" in (out / "report.md").read_text() or option != "train"
    # the probes are those of the pair, whatever the threshold and the subset
    a = pq.read_table(tmp_path / "report-train" / "pairs.parquet").to_pandas()
    b = pq.read_table(tmp_path / "report-0.37" / "pairs.parquet").to_pandas()
    assert np.array_equal(a["t1_50_distance"], b["t1_50_distance"])
    common[common.index("40")] = "20"
    run_cli(*common, "--out", tmp_path / "report-20")
    c = pq.read_table(tmp_path / "report-20" / "pairs.parquet").to_pandas().set_index("pair")
    assert set(c.index) < set(a["pair"])
    a = a.set_index("pair").loc[c.index]
    for column in ("t1_50_distance", "t2_level", "t2_way_out", "t2_s4_apdc_1_distance", "t2_s4_apdc_1_moves"):
        assert (a[column] == c[column]).all(), column
    for bad, words in (("-1", "from 0 to 4"), ("often", "auto, train or a number")):
        proc = run_cli(*common, "--threshold", bad, "--out", tmp_path / "bad", check=False)
        assert proc.returncode != 0 and words in proc.stderr and not (tmp_path / "bad" / "report.json").exists()


def test_the_documented_cplfw_and_bin_examples_run(tmp_path, small_models, sample_objects):
    """docs/eval.md's worked examples: a CPLFW folder (flat Name_N.jpg files and a two-lines-a-pair
    list) and an insightface .bin of aligned crops, each built from the shipped photos."""
    pytest.importorskip("dlib")
    import shutil

    from occgen.core import imageio
    from occgen.inputs.faces.align import canonical_with_path

    lfw_list = tmp_path / "pairs.txt"
    write_lfw_pairs(str(lfw_list), str(LFW), ["George_W_Bush", "Tony_Blair", "Colin_Powell"], seed=0)
    pairs = read_lfw(str(lfw_list), str(LFW))[:40]
    flat = tmp_path / "cplfw" / "images"
    flat.mkdir(parents=True)
    lines = []
    for p in pairs:
        for f in (p.first, p.second):
            name = f"{f.key.split('/')[0]}_{int(f.key.rsplit('_', 1)[1][:4])}.jpg"
            shutil.copyfile(f.path, flat / name)
            lines.append(f"{name} {int(p.same)}")
    (tmp_path / "cplfw" / "pairs_CPLFW.txt").write_text("\n".join(lines) + "\n")
    apdc, mr = small_models
    models = ["--objects", sample_objects, "--split", "train", "--apdc", apdc, "--mr", mr, "--levels", "0,0.5",
              "--steps", "8"]
    run_cli("eval", "--protocol", "cplfw", "--pairs", tmp_path / "cplfw" / "pairs_CPLFW.txt", "--images", flat,
            *models, "--out", tmp_path / "report-cplfw", "--centre-fallback")
    cplfw = json.loads((tmp_path / "report-cplfw" / "report.json").read_text())
    assert cplfw["protocol"] == "cplfw" and cplfw["pairs"] == len(pairs) and cplfw["pairs_failed"] == 0
    assert cplfw["table1"]["0"]["paper"] == 92.23  # the paper's CPLFW figures stand beside
    # the same photos as an insightface .bin: aligned crops, no --images, no paper figures
    crops = []
    for p in pairs:
        for f in (p.first, p.second):
            crop, _ = canonical_with_path(imageio.decode_rgb(f.read()), False)
            crops.append(cv2.imencode(".png", crop[:, :, ::-1])[1].tobytes())
    (tmp_path / "lfw.bin").write_bytes(pickle.dumps((crops, [p.same for p in pairs])))
    run_cli("eval", "--protocol", "bin", "--pairs", tmp_path / "lfw.bin", *models, "--out", tmp_path / "report-bin")
    binary = json.loads((tmp_path / "report-bin" / "report.json").read_text())
    assert binary["paper"] is None and binary["alignment"] == {"aligned": 2 * len(pairs)}
    # the same faces, so the same clean verification, pair by pair
    import pyarrow.parquet as pq

    a = pq.read_table(tmp_path / "report-cplfw" / "pairs.parquet").to_pandas()
    b = pq.read_table(tmp_path / "report-bin" / "pairs.parquet").to_pandas()
    assert list(a["same"]) == list(b["same"])
    assert np.allclose(a["t1_0_distance"], b["t1_0_distance"], atol=1e-3)


def test_eval_follows_the_measure_of_the_apdcs_training_scenes_and_warns_when_told_otherwise():
    from occgen.evaluation.probes import EvalConfig, measure_of

    cfg = EvalConfig(protocol="lfw", pairs="p", objects="o")
    region = {"scene_distribution": {"occlusion_of": "region", "gain": [1.5, 4.0]}}
    assert cfg.occlusion_of is None
    assert measure_of(cfg, None) == ("image", None)  # no APDC: every stage's default
    assert measure_of(cfg, region) == ("region", None)  # the APDC's scenes say
    assert measure_of(cfg, {"scene_distribution": None}) == ("image", None)  # its scenes were gone: unknown
    measure, warning = measure_of(cfg.replace(occlusion_of="image"), region)
    assert measure == "image" and "differs from the measure the APDC's training scenes were composed under (region)" in warning
    assert measure_of(cfg.replace(occlusion_of="region"), region) == ("region", None)


def test_the_plots_error_bars_are_never_negative_when_the_fold_mean_leaves_the_interval():
    """The 10-fold mean and the pairs' Wilson interval differ when folds are of unequal size
    (``--max-pairs 60`` gave a mean above the interval's top): matplotlib refused the negative bar
    with a traceback, after every figure had been computed."""
    from occgen.evaluation.figures import _interval

    low, high = _interval([{"mean": 0.99, "ci95": [0.90, 0.985]}, {"mean": 0.5, "ci95": [0.55, 0.7]},
                           {"mean": 0.8, "ci95": [0.7, 0.9]}])
    assert min(low + high) >= 0
    assert low[2] == pytest.approx(10) and high[2] == pytest.approx(10) and high[0] == 0 and low[1] == 0


def test_a_registered_method_is_scored_and_named_in_every_table_ii(tmp_path, small_models, sample_objects,
                                                                    monkeypatch):
    """Adding a Table II method is its registration: eval scores it at every step, and the report,
    its per-pair columns and its names follow."""
    pytest.importorskip("torch")
    pytest.importorskip("dlib")
    import occgen
    from occgen.evaluation import active, methods

    def half_oracle(trial, step):  # half the true move: a method no one would ship
        o = active.run_oracle(trial.probes, trial.move_set)
        return {"half_oracle": active.Outcome(o.offsets / 2, o.moves, o.travel / 2)}

    monkeypatch.setitem(methods.METHODS._entries, "half_oracle",
                        methods.Method("half_oracle", "half the oracle's move", "half", 80, half_oracle))
    pairs = tmp_path / "pairs.txt"
    write_lfw_pairs(str(pairs), str(LFW), ["George_W_Bush", "Tony_Blair", "Colin_Powell"])
    apdc, mr = small_models
    report = occgen.run(occgen.EvalConfig(protocol="lfw", pairs=str(pairs), images=str(LFW),
                                          objects=str(sample_objects), object_split="train", apdc=apdc, mr=mr,
                                          levels=(0.5,), steps=(4, 8), max_pairs=40), tmp_path / "report")
    for rows in report["table2"].values():
        assert list(rows)[-3:] == ["half_oracle", "oracle", "clean"]  # in its declared place
        assert rows["half_oracle"]["travel"] == pytest.approx(rows["oracle"]["travel"] / 2)
    text = (tmp_path / "report" / "report.md").read_text()
    for step in ("4", "8"):  # its row in the step's table, and in the breakdowns after
        table = text.split(f"### step {step} camera units")[1].split("###")[0]
        assert "| half the oracle's move |" in table
    assert text.count("| half the oracle's move |") > 2
    import pyarrow.parquet as pq

    columns = pq.read_schema(tmp_path / "report" / "pairs.parquet").names
    assert {"t2_s4_half_oracle_correct", "t2_s8_half_oracle_travel"} <= set(columns)
