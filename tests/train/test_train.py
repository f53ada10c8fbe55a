"""embed, the two training loops and their checkpoints."""

import json

import numpy as np
import pytest

from conftest import run_cli, shard_bytes

torch = pytest.importorskip("torch")
pytest.importorskip("dlib")

from occgen import formats  # noqa: E402
from occgen.core.errors import ConfigError  # noqa: E402
from occgen.stages.embed import EmbedConfig, embed  # noqa: E402
from occgen.stages.render import RenderConfig, render  # noqa: E402
from occgen.train import (  # noqa: E402
    ApdcConfig,
    CheckpointError,
    MrConfig,
    load_apdc,
    load_checkpoint,
    load_mr,
    train_apdc,
    train_mr,
)


@pytest.fixture()
def pairs(small_pairs):
    return small_pairs


@pytest.fixture()
def features(small_features):
    return small_features


def test_embed_keeps_one_row_per_scene_with_the_map_described(pairs, features, tmp_path):
    manifest = formats.read_manifest(features)
    assert manifest["config"]["recognizer_id"] == "dlib:resnet_v1"
    assert manifest["config"]["feature_map"] == "level3" and manifest["config"]["map_shape"] == [128, 8, 8]
    table = formats.read_table(features)
    scene_ids = set(formats.read_table(pairs, ["sample_id"]).column("sample_id").to_pylist())
    assert sorted(table.column("sample_id").to_pylist()) == sorted(scene_ids)
    first = table.slice(0, 1).to_pylist()[0]
    assert len(first["feature_map"]) == 128 * 8 * 8 and len(first["embedding"]) == 128
    assert first["mirror_feature_map"] != first["feature_map"]
    # a second run resumes with the same bytes
    before = shard_bytes(features)
    embed(EmbedConfig(data=str(pairs)), str(features))
    assert shard_bytes(features) == before


def test_embed_other_map_without_mirror(pairs, tmp_path):
    out = tmp_path / "f"
    run_cli("embed", "--pairs", pairs, "--out", out, "--feature-map", "level4", "--no-mirror")
    table = formats.read_table(out, ["feature_map", "mirror_feature_map"])
    assert len(table.column("feature_map")[0]) == 256 * 4 * 4
    assert table.column("mirror_feature_map").null_count == table.num_rows
    bad = run_cli("embed", "--pairs", pairs, "--out", tmp_path / "g", "--feature-map", "level9", check=False)
    assert bad.returncode != 0 and "no feature map 'level9'" in bad.stderr


def test_apdc_learns_and_beats_the_embedding_head(pairs, features, tmp_path):
    m = train_apdc(ApdcConfig(data=str(pairs), features=str(features), epochs=12), str(tmp_path / "apdc.pt"))
    assert m["loss_per_epoch"][-1] < 0.5 * m["loss_per_epoch"][0]
    assert m["val_accuracy"] > m["constant_accuracy"] + 0.3
    assert m["val_accuracy"] > m["embedding_head"]["val_accuracy"]
    assert not set(m["val_identities"]) & set(m["train_identities"])
    confusion = np.array(m["confusion"])
    assert confusion.shape == (5, 5) and confusion.sum() == m["val_size"]
    written = json.loads((tmp_path / "apdc.metrics.json").read_text())
    assert written["val_accuracy"] == m["val_accuracy"]
    model, ck = load_apdc(str(tmp_path / "apdc.pt"), recognizer_id="dlib:resnet_v1")
    assert ck["feature_map"] == "level3" and ck["input_shape"] == [128, 8, 8]
    assert model(torch.zeros(2, 128 * 8 * 8)).shape == (2, 5)


def test_apdc_training_reproduces(pairs, features, tmp_path):
    cfg = ApdcConfig(data=str(pairs), features=str(features), epochs=2)
    a = train_apdc(cfg, str(tmp_path / "a.pt"))
    b = train_apdc(cfg, str(tmp_path / "b.pt"))
    assert a["loss_per_epoch"] == b["loss_per_epoch"] and a["confusion"] == b["confusion"]


def test_apdc_holds_objects_out_of_validation_as_well_as_people(pairs, features, tmp_path):
    """--val-objects: no scene of the training set shows a held-out object or person, every
    occluded validation scene shows held-out objects only, and the mixed scenes are in neither."""
    from occgen.train.apdc import scene_objects

    cfg = ApdcConfig(data=str(pairs), features=str(features), epochs=1, val_objects=0.3)
    m = train_apdc(cfg, str(tmp_path / "apdc.pt"))
    people_only = train_apdc(cfg.replace(val_objects=0.0), str(tmp_path / "people.pt"))
    assert m["val_identities"] == people_only["val_identities"] and not people_only["val_objects"]
    held = set(m["val_objects"])
    table = formats.read_table(pairs, ["sample_id", "identity", "label", "object_id"]).to_pylist()
    scenes = {r["sample_id"]: r for r in table}
    every = {r["object_id"].split("#")[0] for r in scenes.values() if r["object_id"]}
    assert held and held < every
    val_people = set(m["val_identities"])
    ids = np.array(sorted(scenes))
    objects = dict(zip(ids, scene_objects(str(pairs), ids)))
    expect_val = [s for s in ids if scenes[s]["identity"] in val_people
                  and (scenes[s]["label"] == 0 or (objects[s] and objects[s] <= held))]
    expect_train = [s for s in ids if scenes[s]["identity"] not in val_people and not objects[s] & held]
    assert m["val_size"] == len(expect_val) < people_only["val_size"]
    assert m["train_scenes"] == len(expect_train) < people_only["train_scenes"]
    assert np.array(m["confusion"]).sum() == len(expect_val)
    assert set(m["train_identities"]) & val_people == set()
    # the held-out objects are a seeded draw: the same seed holds out the same, another seed others
    assert train_apdc(cfg, str(tmp_path / "again.pt"))["val_objects"] == m["val_objects"]
    assert train_apdc(cfg.replace(seed=1), str(tmp_path / "seed1.pt"))["val_objects"] != m["val_objects"]
    bad = run_cli("train", "apdc", "--pairs", pairs, "--features", features, "--out", tmp_path / "x",
                  "--val-objects", "1", check=False)
    assert bad.returncode != 0 and "--val-objects: must be in [0, 1)" in bad.stderr


def test_held_out_objects_count_every_occluder_of_a_scene(sample_objects, tmp_path):
    """With several occluders a scene's objects are all of them, read from the scenes folder where
    the slim pairs keep the first only, and from the pairs themselves where they keep full rows;
    a variant is its object."""
    import shutil

    from occgen.train import TrainError
    from occgen.train.apdc import scene_objects

    from conftest import compose_sample

    scenes = compose_sample(sample_objects, tmp_path / "scenes", num=40, seed=5, samples_per_shard=20,
                            occluders=(2, 3), object_variants=2)
    truth = {r["sample_id"]: frozenset(o.split("#")[0] for o in r["occluder_ids"])
             for r in formats.read_table(scenes, ["sample_id", "occluder_ids"]).to_pylist()}
    assert any(len(v) > 1 for v in truth.values())
    assert any("#" in o for r in formats.read_table(scenes, ["occluder_ids"]).to_pylist() for o in r["occluder_ids"])
    ids = np.array(sorted(truth))
    for rows in ("slim", "full"):
        render(RenderConfig(scenes=str(scenes), seed=5, rows=rows), str(tmp_path / rows))
        assert scene_objects(str(tmp_path / rows), ids) == [truth[i] for i in ids]
    shutil.rmtree(scenes)
    assert scene_objects(str(tmp_path / "full"), ids) == [truth[i] for i in ids]
    with pytest.raises(TrainError, match="keeps the first only"):
        scene_objects(str(tmp_path / "slim"), ids)


def _weights(path) -> bytes:
    state = torch.load(path, map_location="cpu", weights_only=True)["state_dict"]
    return b"".join(state[k].contiguous().numpy().tobytes() for k in sorted(state))


@pytest.mark.skipif(len(__import__("os").sched_getaffinity(0)) < 2, reason="needs two cores to differ")
def test_training_computes_on_its_own_threads_whatever_the_process_did_before(pairs, features, tmp_path):
    """A float sum split over other threads adds in another order: a training after something
    that set PyTorch's threads (an in-process APDC, one-thread workers) gave other weights.  Each
    training sets its own count, gives the process its count back, and records it."""
    from occgen.models.device import cpu_capability, usable_cores

    cfg = ApdcConfig(data=str(pairs), features=str(features), epochs=2)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = train_apdc(cfg, str(tmp_path / "one.pt"))
        assert torch.get_num_threads() == 1  # given back
        torch.set_num_threads(usable_cores())
        full = train_apdc(cfg, str(tmp_path / "full.pt"))
    finally:
        torch.set_num_threads(before)
    assert _weights(tmp_path / "one.pt") == _weights(tmp_path / "full.pt")
    assert one["threads"] == full["threads"] == usable_cores() and one["cpu"] == cpu_capability()
    # an explicit count is used and recorded
    single = train_apdc(ApdcConfig(data=str(pairs), features=str(features), epochs=2, threads=1),
                        str(tmp_path / "single.pt"))
    assert single["threads"] == 1 and load_checkpoint(str(tmp_path / "single.pt"), "apdc")["config"]["threads"] == 1
    mr = train_mr(MrConfig(data=str(pairs), epochs=1, threads=1), str(tmp_path / "mr.pt"))
    assert mr["threads"] == 1 and torch.get_num_threads() == before


def test_mr_learns(pairs, tmp_path):
    m = train_mr(MrConfig(data=str(pairs), epochs=6), str(tmp_path / "mr.pt"))
    assert m["loss_per_epoch"][-1] < 0.7 * m["loss_per_epoch"][0]
    assert m["val_mae"] < 0.75 * m["constant"]["val_mae"]
    assert m["median_move_error"] < m["constant"]["median_move_error"]
    model, _ = load_mr(str(tmp_path / "mr.pt"))
    x = torch.zeros(3, 112, 112, 3, dtype=torch.uint8)
    out = model.predict(x, x)
    assert out.shape == (3,) and bool(((out > 0) & (out < 1)).all())


def test_mismatched_checkpoints_are_refused_with_the_reason(pairs, features, tmp_path):
    path = tmp_path / "apdc.pt"
    train_apdc(ApdcConfig(data=str(pairs), features=str(features), epochs=1), str(path))
    with pytest.raises(CheckpointError, match="is a apdc checkpoint, not mr"):
        load_mr(str(path))
    with pytest.raises(CheckpointError, match="trained on features of dlib:resnet_v1"):
        load_apdc(str(path), recognizer_id="onnx:r50.onnx:1234")
    ck = torch.load(path, weights_only=True)
    ck["checkpoint_version"] = 99
    torch.save(ck, tmp_path / "future.pt")
    with pytest.raises(CheckpointError, match="checkpoint format 99"):
        load_checkpoint(str(tmp_path / "future.pt"), "apdc")
    ck["checkpoint_version"] = 1
    ck["schema_version"] = 0
    torch.save(ck, tmp_path / "old_schema.pt")
    with pytest.raises(CheckpointError, match="pairs of schema version 0"):
        load_checkpoint(str(tmp_path / "old_schema.pt"), "apdc")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not an occgen checkpoint"):
        load_checkpoint(str(tmp_path / "junk.pt"), "apdc")
    proc = run_cli("train", "mr", "--pairs", features, "--out", tmp_path / "models", check=False)
    assert proc.returncode != 0 and "train mr reads pairs" in proc.stderr


def test_training_needs_more_than_one_person(tmp_path, sample_objects):
    from occgen.stages.compose import ComposeConfig, compose

    from conftest import SAMPLE

    compose(ComposeConfig(faces=str(SAMPLE / "faces"), objects=str(sample_objects), num=20, seed=0,
                          identities=("Tony_Blair",)), str(tmp_path / "scenes"))
    render(RenderConfig(scenes=str(tmp_path / "scenes")), str(tmp_path / "pairs"))
    proc = run_cli("train", "mr", "--pairs", tmp_path / "pairs", "--out", tmp_path / "models", check=False)
    assert proc.returncode != 0 and "held out by identity" in proc.stderr


def test_an_installed_backbone_trains_and_evaluates_through_the_cli(pairs, small_models, sample_objects, tmp_path):
    """A package that declares an 'occgen.backbones' entry point adds an MR backbone by name;
    the checkpoint records it and eval rebuilds it, and says so when it is not installed."""
    import os
    import sys

    from occgen.evaluation.protocols import write_lfw_pairs

    from conftest import SAMPLE

    site = tmp_path / "site"
    (site / "tinynet-0.1.dist-info").mkdir(parents=True)
    (site / "tinynet.py").write_text(
        "from torch import nn\n\n"
        "class TinyNet(nn.Module):\n"
        "    def __init__(self, in_channels, size, width):\n"
        "        super().__init__()\n"
        "        self.net = nn.Sequential(nn.Conv2d(in_channels, 4, 3, stride=4), nn.ReLU(), nn.Flatten())\n"
        "        self.out_features = 4 * ((size - 3) // 4 + 1) ** 2\n\n"
        "    def forward(self, x):\n"
        "        return self.net(x)\n")
    (site / "tinynet-0.1.dist-info" / "METADATA").write_text("Metadata-Version: 2.1\nName: tinynet\nVersion: 0.1\n")
    (site / "tinynet-0.1.dist-info" / "entry_points.txt").write_text("[occgen.backbones]\ntiny = tinynet:TinyNet\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site)] + sys.path))
    proc = run_cli("train", "mr", "--pairs", pairs, "--out", tmp_path / "models", "--backbone", "tiny",
                   "--epochs", 1, env=env)
    assert "mr: val MAE" in proc.stdout
    ck = torch.load(tmp_path / "models" / "mr.pt", weights_only=True)
    assert ck["config"]["backbone"] == "tiny" and any(k.startswith("backbone.net.") for k in ck["state_dict"])

    eval_pairs = tmp_path / "pairs.txt"
    write_lfw_pairs(str(eval_pairs), str(SAMPLE / "faces"), ["George_W_Bush", "Tony_Blair"], seed=0)
    args = ["eval", "--protocol", "lfw", "--pairs", eval_pairs, "--images", SAMPLE / "faces", "--objects",
            sample_objects, "--split", "train", "--apdc", small_models[0], "--mr", tmp_path / "models",
            "--levels", "0", "--steps", "8", "--mr-rounds", "1", "--max-pairs", 20]
    proc = run_cli(*args, "--out", tmp_path / "report", env=env)
    assert "APDC + MR (full method)" in proc.stdout
    missing = run_cli(*args, "--out", tmp_path / "report2", check=False)  # without the package
    assert missing.returncode == 1 and "backbone 'tiny', which is not available here" in missing.stderr
    bad = run_cli("train", "mr", "--pairs", pairs, "--out", tmp_path / "m2", "--backbone", "nope", check=False)
    assert bad.returncode == 1 and "no MR backbone named 'nope' (there are: lean_cnn, patch_cnn, small_cnn" in bad.stderr


def test_a_lower_quantile_stops_short_less_often(small_pairs, tmp_path):
    """train mr --quantile: the pinball loss of a quantile of the ratio; a low one errs towards
    going further, so its moves stop short of the needed distance less often than a high one's."""
    from occgen.train import MrConfig, train_mr

    low = train_mr(MrConfig(data=str(small_pairs), epochs=4, quantile=0.15), str(tmp_path / "low" / "mr.pt"))
    high = train_mr(MrConfig(data=str(small_pairs), epochs=4, quantile=0.85), str(tmp_path / "high" / "mr.pt"))
    assert low["val_stops_short"] < high["val_stops_short"]
    paper = MrConfig(data=str(small_pairs))
    assert paper.quantile is None  # the paper's symmetric loss stays the default


def test_the_signed_targets_say_on_back_or_off_the_axis():
    """train mr --signed: from the trial's pose, the signed ratio points the shorter way along the
    trial's axis, and the axis is off when the way out is on neither of its sides."""
    from occgen.sim import moves
    from occgen.train.mr import trial_targets

    left, right, up = (moves.AXIS.names.index(n) for n in ("left", "right", "up"))
    opposite = moves.AXIS.opposite_labels
    # trial, needed along it, needed back the other way, the scene's way out, the trial's direction
    rows = [(4.0, 10.0, 30.0, right, right),   # the right way: 4 of 10
            (12.0, 10.0, 30.0, right, right),  # the trial cleared it: stay
            (4.0, 50.0, 10.0, left, right),    # the wrong side: 46 on against 14 back, so back 4 of 10
            (40.0, 50.0, 10.0, left, right),   # far the wrong way: 10 on against 50 back, so on
            (3.0, 12.0, 16.0, up, left)]       # the way out is up: the left-right axis does not clear
    signed, off = trial_targets(*map(np.array, zip(*rows)), opposite)
    np.testing.assert_allclose(signed, [0.4, 1.0, -0.4, 0.8, 0.25], rtol=1e-6)
    assert off.tolist() == [0, 0, 0, 0, 1]


def test_a_signed_mr_learns_from_trials_the_wrong_way(small_signed, small_pairs, tmp_path):
    from occgen.train.loop import TrainError

    pairs, path = small_signed
    manifest = formats.read_manifest(pairs)
    assert manifest["counters"]["wrong_trials"] > 0
    m = json.loads(path.with_name("mr.metrics.json").read_text())
    assert m["back_pairs"] > 0 and m["off_axis_pairs"] > 0  # the wrong trials reach validation
    assert m["val_mae"] < m["constant"]["val_mae"] and m["loss_per_epoch"][-1] < m["loss_per_epoch"][0]
    model, ck = load_mr(str(path))
    assert ck["config"]["signed"] and model.signed
    x = torch.randint(0, 256, (4, 112, 112, 3), dtype=torch.uint8)
    out = model.predict(x, x.flip(2))
    assert out.shape == (4, 2) and bool((out[:, 0].abs() < 1).all() & (out[:, 1] > 0).all() & (out[:, 1] < 1).all())
    # validation on objects it has not seen too: fewer pairs, and the rule fitted on them
    held = train_mr(MrConfig(data=str(pairs), signed=True, epochs=1, val_objects=0.3), str(tmp_path / "vo" / "mr.pt"))
    assert held["val_objects"] and held["val_size"] < m["val_size"] and held["train_size"] < m["train_size"]
    assert "objects held out" in held["trial_rule"]["fitted_on"]
    # the needed moves back come from the scenes the pairs were rendered from, and no others
    with pytest.raises(TrainError, match="is not the scenes folder"):
        train_mr(MrConfig(data=str(pairs), signed=True, epochs=1, scenes=str(small_pairs)), str(tmp_path / "mr.pt"))
    with pytest.raises(ConfigError, match="read only with signed"):
        MrConfig(data=str(pairs), scenes=str(small_pairs))
    with pytest.raises(ConfigError, match="does not combine with signed"):
        MrConfig(data=str(pairs), signed=True, quantile=0.2)
