import numpy as np
import pytest

from occgen import formats, storage
from occgen.core import imageio
from occgen.sim import camera, template
from occgen.sim.camera import Scene
from occgen.sim.moves import AXIS
from occgen.sim.scene import from_row as scene_from_row
from occgen.stages.render import RenderConfig, render
from occgen.stages.render import move as move_along

from conftest import compose_sample, run_cli, shard_bytes


@pytest.fixture(scope="module")
def scenes_dir(sample_objects, tmp_path_factory):
    return compose_sample(sample_objects, tmp_path_factory.mktemp("scenes"), 120, 11, 40)


@pytest.fixture(scope="module")
def pairs_dir(scenes_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("pairs")
    render(RenderConfig(scenes=str(scenes_dir), trials=3, seed=2, rows="full"), str(out))
    return out


def _occluded(rows):
    return [r for r in rows if r["label"] != 0 and r["occluder"] is not None]


def test_needed_distance_clears_and_97_percent_does_not(scenes_dir):
    rows = _occluded(formats.read_table(scenes_dir).to_pylist())
    assert len(rows) > 50
    for r in rows:
        scene = scene_from_row(r)
        d = camera.needed_distance(scene, r["label"])
        assert d > 0
        _, mask = camera.view(scene, move_along(AXIS, r["label"], d))
        assert template.occlusion(mask) == 0.0
        _, mask97 = camera.view(scene, move_along(AXIS, r["label"], 0.97 * d))
        assert template.occlusion(mask97) > 0.0


def test_target_image_is_the_view_at_the_needed_move(pairs_dir):
    rows = [r for r in formats.read_table(pairs_dir).to_pylist() if r["ratio"] is not None]
    for r in rows[:40]:
        scene = scene_from_row(r)
        view, _ = camera.view(scene, move_along(AXIS, r["label"], r["needed_distance"]))
        assert imageio.encode_jpeg(view, r["jpeg_quality"]) == r["target_image"]["bytes"]
        assert r["ratio"] == pytest.approx(min(1.0, r["trial_distance"] / r["needed_distance"]), rel=1e-6)


def test_ratio_and_pixels_do_not_depend_on_the_gain(scenes_dir):
    r = _occluded(formats.read_table(scenes_dir).to_pylist())[0]
    base = scene_from_row(r)
    results = []
    for g in (1.0, 2.5, 7.0):
        scene = Scene(face=base.face, occluder=base.occluder, x=base.x, y=base.y, gain=g)
        needed = camera.needed_distance(scene, r["label"])
        trial = 0.6 * needed
        image, _ = camera.view(scene, move_along(AXIS, r["label"], trial))
        results.append((min(1.0, trial / needed), image, needed * g))
    for ratio, image, pixels in results[1:]:
        assert ratio == pytest.approx(results[0][0], abs=1e-9)
        assert pixels == pytest.approx(results[0][2], abs=1e-4)  # the same move in image pixels
        assert np.abs(image.astype(int) - results[0][1].astype(int)).max() <= 1


def test_next_view_differs_only_where_the_occluder_was_or_is(scenes_dir):
    for r in _occluded(formats.read_table(scenes_dir).to_pylist())[:20]:
        scene = scene_from_row(r)
        d = camera.needed_distance(scene, r["label"])
        before, mask0 = camera.view(scene)
        after, mask1 = camera.view(scene, move_along(AXIS, r["label"], 0.5 * d))
        touched = (mask0 > 0) | (mask1 > 0)
        assert np.array_equal(before[~touched], after[~touched])
        assert np.array_equal(before[~touched], scene.face[~touched])
        assert not np.array_equal(before[touched], after[touched])


def test_subpixel_moves_are_not_rounded(scenes_dir):
    r = _occluded(formats.read_table(scenes_dir).to_pylist())[0]
    scene = scene_from_row(r)
    a = camera.occluder_alpha(scene, move_along(AXIS, r["label"], 0.1 / scene.gain))
    b = camera.occluder_alpha(scene, move_along(AXIS, r["label"], 0.2 / scene.gain))
    c = camera.occluder_alpha(scene, move_along(AXIS, r["label"], 0.0))
    assert not np.array_equal(a, b) and not np.array_equal(a, c)
    # bilinear: a tenth of a pixel is a tenth of the way to the whole-pixel shift
    whole = camera.occluder_alpha(scene, move_along(AXIS, r["label"], 1.0 / scene.gain))
    assert np.allclose(a, 0.9 * c + 0.1 * whole, atol=1e-3)


def test_pairs_rows(pairs_dir, scenes_dir):
    scenes = formats.read_table(scenes_dir).to_pylist()
    pairs = formats.read_table(pairs_dir).to_pylist()
    n_none = sum(1 for s in scenes if s["label"] == 0 or s["occluder"] is None)
    assert len(pairs) == n_none + 3 * (len(scenes) - n_none)
    nones = [p for p in pairs if p["ratio"] is None]
    assert len(nones) == n_none
    assert all(p["next_image"] is None and p["trial_distance"] is None for p in nones)
    ratios = np.array([p["ratio"] for p in pairs if p["ratio"] is not None])
    assert ratios.min() > 0 and ratios.max() == 1.0 and (ratios < 1).mean() > 0.5


def test_slim_rows_and_a_join_on_sample_id_give_back_the_full_rows(scenes_dir, pairs_dir, tmp_path):
    import pyarrow.parquet as pq

    from occgen.formats import schema

    slim = tmp_path / "slim"
    run_cli("render", "--scenes", scenes_dir, "--out", slim, "--trials", 3, "--seed", 2, "--workers", 2)
    manifest = formats.read_manifest(slim)
    assert manifest["config"]["rows"] == "slim" and formats.verify(slim) == []
    assert manifest["schema_version"] == schema.load("pairs").version == 4
    names = pq.read_schema(next(slim.glob("*.parquet"))).names
    assert "image" in names and "next_image" in names and not {"face", "mask", "occluder", "object_x"} & set(names)
    full = formats.read_table(pairs_dir).to_pylist()
    scenes = {r["sample_id"]: r for r in formats.read_table(scenes_dir).to_pylist()}
    joined = [{**scenes[r["sample_id"]], **r} for r in formats.read_table(slim).to_pylist()]
    assert len(joined) == len(full) and all(set(r) == set(schema.load("pairs").names) for r in joined)
    assert joined == full
    assert sum(e["bytes"] for e in manifest["shards"]) < 0.8 * sum(e["bytes"] for e in formats.read_manifest(pairs_dir)["shards"])
    # a slim folder claimed as full is reported
    path = slim / formats.MANIFEST
    path.write_text(path.read_text().replace('"rows": "slim"', '"rows": "full"'))
    assert any("schema mismatch" in p for p in formats.verify(slim))


def test_render_determinism_and_resume(scenes_dir, pairs_dir, tmp_path):
    run_cli("render", "--scenes", scenes_dir, "--out", tmp_path / "a", "--trials", 3, "--seed", 2, "--workers", 2,
            "--rows", "full")
    assert shard_bytes(tmp_path / "a") == shard_bytes(pairs_dir)
    (tmp_path / "a" / "part-00001.parquet").unlink()
    run_cli("render", "--scenes", scenes_dir, "--out", tmp_path / "a", "--trials", 3, "--seed", 2, "--rows", "full")
    assert shard_bytes(tmp_path / "a") == shard_bytes(pairs_dir)


def test_realism_options_are_recorded(scenes_dir, tmp_path):
    run_cli("render", "--scenes", scenes_dir, "--out", tmp_path / "r", "--noise", 3, "--recrop", 1.5,
            "--brightness", 10, "--contrast", 0.1, "--jpeg-quality", 80)
    rows = [p for p in formats.read_table(tmp_path / "r").to_pylist() if p["ratio"] is not None]
    assert all(p["jpeg_quality"] == 80 for p in rows)
    assert any(p["noise_sigma"] > 0 for p in rows) and any(abs(p["recrop_dx"]) > 0 for p in rows)
    assert max(abs(p["recrop_dx"]) for p in rows) <= 1.5


def test_preview_of_pairs(pairs_dir, tmp_path):
    run_cli("preview", pairs_dir, "--out", tmp_path, "--n", 8)
    assert (tmp_path / "preview.png").stat().st_size > 1000


@pytest.mark.parametrize("step", [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (-1, 1), (1, -1), (-1, -1)])
def test_last_overlapping_step_agrees_with_counting_every_step(step):
    """The last whole step along a move at which a binary occluder still overlaps the face region,
    read from the cached reach map, against counting the overlap at every step."""
    region = template.face_region().astype(bool)
    rng = np.random.default_rng(7)
    sx, sy = step
    for trial in range(120):
        h, w = int(rng.integers(2, 150)), int(rng.integers(2, 150))
        binary = rng.random((h, w)) < rng.uniform(0.05, 1.0)
        far = trial % 10 == 0  # now and then far off the crop, beyond the cached map
        x = int(rng.integers(-w - (500 if far else 0), 112))
        y = int(rng.integers(-h - (500 if far else 0), 112))
        ys, xs = np.nonzero(binary)
        last = -1
        for k in range(800):
            px, py = xs + x + k * sx, ys + y + k * sy
            inside = (px >= 0) & (px < 112) & (py >= 0) & (py < 112)
            if region[py[inside], px[inside]].any():
                last = k
        assert camera._last_reach(binary, x, y, step) == last


def test_scenes_from_before_schema_2_still_verify_and_render(scenes_dir, pairs_dir, tmp_path):
    """A scenes folder written before needed_distances existed: it verifies against the schema of
    its own version, and render makes the distances itself, the same as compose stores them."""
    import json
    import shutil

    import pyarrow.parquet as pq

    old = tmp_path / "old_scenes"
    shutil.copytree(scenes_dir, old)
    manifest = json.loads((old / formats.MANIFEST).read_text())
    for entry in manifest["shards"]:
        path = old / entry["file"]
        table = pq.read_table(path)
        table = table.drop_columns(["needed_distances", "occluder_ids", "occluder_sides"]).replace_schema_metadata(
            table.schema.metadata)
        pq.write_table(table, path)
        entry.update(bytes=path.stat().st_size, sha256=storage.file_sha256(path))
    manifest["schema_version"] = 1
    (old / formats.MANIFEST).write_text(json.dumps(manifest))
    assert not formats.verify(old)
    manifest["schema_version"] = 2  # the same shards claimed as version 2: their missing column is reported
    (old / formats.MANIFEST).write_text(json.dumps(manifest))
    assert any("schema mismatch" in p for p in formats.verify(old))
    manifest["schema_version"] = 1
    (old / formats.MANIFEST).write_text(json.dumps(manifest))
    render(RenderConfig(scenes=str(old), seed=0, rows="full"), str(tmp_path / "pairs"))
    got = formats.read_table(tmp_path / "pairs", ["sample_id", "needed_distances", "trial_direction", "label"])
    want = dict(zip(*(formats.read_table(scenes_dir, ["sample_id", "needed_distances"]).column(c).to_pylist()
                      for c in ("sample_id", "needed_distances"))))
    for sid, d, direction, label in zip(*(got.column(c).to_pylist() for c in got.column_names)):
        assert d == want[sid] and direction == label


def test_trials_go_where_the_frozen_apdc_points_wrong_ways_included(small_pairs, small_features, small_models,
                                                                    tmp_path):
    """render --apdc: every trial goes the way the APDC picks.  A wrong pick is stored with the
    needed move along it, checked here by shifting the occluder by whole pixels with NumPy (not by
    the camera module), and with the ratio of the trial to that move."""
    pytest.importorskip("torch")
    scenes = small_pairs.parent / "scenes"
    apdc = small_models[0]
    m = render(RenderConfig(scenes=str(scenes), seed=1, apdc=str(apdc), features=str(small_features), rows="full"),
               str(tmp_path / "with_features"))
    rows = formats.read_table(tmp_path / "with_features").to_pylist()
    assert m["counters"]["apdc_wrong"] > 0
    region = template.face_region().astype(bool)
    H, W = region.shape

    def overlaps(binary, x, y):
        h, w = binary.shape
        x0, y0, x1, y1 = max(0, x), max(0, y), min(W, x + w), min(H, y + h)
        return x1 > x0 and y1 > y0 and bool((binary[y0 - y:y1 - y, x0 - x:x1 - x] & region[y0:y1, x0:x1]).any())

    wrong = none_called = 0
    for r in rows:
        if r["label"] == 0:
            assert r["trial_direction"] == 0
            continue
        if r["trial_direction"] == 0:  # the APDC saw no occluder: no trial, the label's target
            none_called += 1
            assert r["ratio"] is None and r["next_image"] is None and r["trial_distance"] is None
            continue
        d = r["trial_direction"]
        assert abs(r["needed_distance"] - r["needed_distances"][d - 1]) <= 1e-5 * r["needed_distance"]
        assert abs(r["ratio"] - min(1.0, r["trial_distance"] / r["needed_distance"])) < 1e-6
        if d != r["label"]:
            wrong += 1
            binary = imageio.decode_any(r["occluder"]["bytes"])[..., 3] >= 128
            g, x, y = r["parallax_gain"], int(r["object_x"]), int(r["object_y"])
            ux, uy = {1: (1, 0), 2: (-1, 0), 3: (0, 1), 4: (0, -1)}[d]
            past, short = int(np.ceil(g * r["needed_distance"])) + 1, int(np.floor(g * r["needed_distance"])) - 2
            assert not overlaps(binary, x + ux * past, y + uy * past)
            assert short <= 0 or overlaps(binary, x + ux * short, y + uy * short)
            assert r["needed_distance"] >= r["needed_distances"][r["label"] - 1]  # the label is the shortest way
    assert wrong == 3 * m["counters"]["apdc_wrong"] and none_called == m["counters"]["apdc_none"]

    # the recognizer run in the stage picks the same directions as the embedded features
    render(RenderConfig(scenes=str(scenes), seed=1, apdc=str(apdc)), str(tmp_path / "in_stage"))
    again = formats.read_table(tmp_path / "in_stage", ["sample_id", "trial_index", "trial_direction"]).to_pylist()
    first = [{k: r[k] for k in ("sample_id", "trial_index", "trial_direction")} for r in rows]
    assert again == first
    # --apdc takes the folder train wrote, as eval's does
    render(RenderConfig(scenes=str(scenes), seed=1, apdc=str(apdc.parent), features=str(small_features)),
           str(tmp_path / "from_folder"))
    folder = formats.read_table(tmp_path / "from_folder", ["sample_id", "trial_index", "trial_direction"]).to_pylist()
    assert folder == first


def test_pairs_and_features_carry_the_scenes_spec_and_train_reads_it_there(scenes_dir, tmp_path):
    """One scene spec: the scenes manifest records it, render and embed carry it unchanged, and the
    APDC's training reads it from the pairs it trains on, without the scenes folder."""
    import shutil

    from occgen import train
    from occgen.sim import scene
    from occgen.stages.embed import EmbedConfig, embed

    scenes = tmp_path / "scenes"
    shutil.copytree(scenes_dir, scenes)
    composed = formats.read_manifest(scenes)["config"]
    want = {k: composed[k] for k in scene.SPEC}  # compose records every setting of the spec
    assert scene.spec(composed) == want
    render(RenderConfig(scenes=str(scenes)), str(tmp_path / "pairs"))
    embed(EmbedConfig(data=str(tmp_path / "pairs"), precision="fp32"), str(tmp_path / "features"))
    for folder in ("pairs", "features"):
        config = formats.read_manifest(tmp_path / folder)["config"]
        assert config["scene"] == want and scene.spec(config) == want
    shutil.rmtree(scenes)  # the pairs alone say how their scenes were drawn
    assert train.scene_distribution(str(tmp_path / "pairs")) == want


def test_wrong_trials_go_another_way_on_their_own_draws(small_pairs, tmp_path):
    """render --wrong-trials: that share of the occluded scenes has its trials along another move
    than the label, stored with the needed move along it; the trial moves are those of a render
    without it (the draws have their own stream), and so are the other scenes' rows."""
    scenes = small_pairs.parent / "scenes"
    plain = {(r["sample_id"], r["trial_index"]): r
             for r in formats.read_table(small_pairs, ["sample_id", "trial_index", "trial_direction", "trial_distance",
                                                       "needed_distance", "ratio"]).to_pylist()}
    m = render(RenderConfig(scenes=str(scenes), seed=3, wrong_trials=0.4, rows="full"), str(tmp_path / "wrong"))
    rows = formats.read_table(tmp_path / "wrong", ["sample_id", "trial_index", "label", "trial_direction",
                                                   "trial_distance", "needed_distance", "needed_distances",
                                                   "ratio"]).to_pylist()
    wrong = {r["sample_id"] for r in rows if r["trial_direction"] not in (0, r["label"])}
    assert len(wrong) == m["counters"]["wrong_trials"]
    assert 0.25 < len(wrong) / m["counters"]["occluded_scenes"] < 0.55
    for r in rows:
        before = plain[(r["sample_id"], r["trial_index"])]
        if r["sample_id"] not in wrong:
            assert r == {**r, **before}
            continue
        d = r["trial_direction"]
        assert abs(r["needed_distance"] - r["needed_distances"][d - 1]) <= 1e-5 * r["needed_distance"]
        assert abs(r["ratio"] - min(1.0, r["trial_distance"] / r["needed_distance"])) < 1e-6
        assert r["trial_distance"] == before["trial_distance"]  # the same trial move, another way
