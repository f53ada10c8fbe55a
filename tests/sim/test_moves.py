"""The move table, the needed moves along every move of a set, diagonal placement and scenes of
several occluders."""

import json
import math

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from occgen import formats
from occgen.sim import camera, moves, placement, template
from occgen.sim import scene as scenes
from occgen.sim.camera import Scene

from conftest import SAMPLE


def _blob(rng, soften: float = 0.8) -> np.ndarray:
    """A random occluder: an ellipse, sometimes with a hole bitten out, with softened edges."""
    h, w = (int(v) for v in rng.integers(20, 120, 2))
    m = np.zeros((h, w), np.uint8)
    cv2.ellipse(m, (w // 2, h // 2), (max(2, w // 2 - 2), max(2, h // 2 - 2)), float(rng.uniform(0, 180)), 0, 360,
                255, -1)
    if rng.random() < 0.5:
        cv2.circle(m, (int(rng.integers(0, w)), int(rng.integers(0, h))), int(rng.integers(3, 15)), 0, -1)
    rgba = np.dstack([rng.integers(0, 255, (h, w, 3)).astype(np.uint8), m])
    return camera.make_occluder(rgba, w, h, soften)


def _covered_by_numpy(occluder: np.ndarray, x: float, y: float, gain: float, vector, distance: float) -> int:
    """Face-region pixels at alpha >= 0.5 after a camera move of ``distance`` along ``vector``: the
    occluder's alpha shifted by plain NumPy bilinear sampling, independent of occgen's renderer."""
    a = occluder[..., 3].astype(np.float64)
    h, w = a.shape
    px, py = x - gain * distance * vector[0], y - gain * distance * vector[1]
    cy, cx = np.mgrid[0:112, 0:112]
    u, v = cx - px, cy - py
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - u0, v - v0

    def at(i, j):
        inside = (i >= 0) & (i < h) & (j >= 0) & (j < w)
        return np.where(inside, a[np.clip(i, 0, h - 1), np.clip(j, 0, w - 1)], 0.0)

    value = ((1 - fu) * (1 - fv) * at(v0, u0) + fu * (1 - fv) * at(v0, u0 + 1) + (1 - fu) * fv * at(v0 + 1, u0)
             + fu * fv * at(v0 + 1, u0 + 1))
    return int(((value >= 127.5) & template.face_region_bool()).sum())


def test_move_table_is_consistent():
    for s in moves.MOVE_SETS.values():
        assert s.moves[0].name == "none" and [m.label for m in s.moves] == list(range(len(s)))
        assert np.array_equal(s.mirror_labels[s.mirror_labels], np.arange(len(s)))  # mirroring twice: itself
        for m in s.occluding:
            assert math.isclose(math.hypot(*m.vector), 1.0)
            mirrored = s.moves[s.mirror_labels[m.label]]
            assert mirrored.vector == pytest.approx((-m.vector[0], m.vector[1]))
            # the occluder slides out towards the side it came from
            out = (-m.vector[0], -m.vector[1])
            assert ("left" in m.side) == (out[0] < 0) and ("right" in m.side) == (out[0] > 0)
            assert ("top" in m.side) == (out[1] < 0) and ("bottom" in m.side) == (out[1] > 0)
        assert s.names[:5] == moves.AXIS.names  # an axis label means the same in every set
    assert moves.move_set(None) is moves.AXIS and moves.of_config({}) is moves.AXIS
    with pytest.raises(ValueError, match="unknown move set"):
        moves.move_set("hexagonal")


@pytest.mark.parametrize("set_name", list(moves.MOVE_SETS))
def test_needed_distance_along_every_move_against_a_numpy_shift(set_name):
    """The stored distance clears the face just past it, and the face is still covered somewhere in
    the last 2 pixels of travel before it; the label is the shortest of them."""
    move_set = moves.move_set(set_name)
    rng = np.random.default_rng(5)
    checked = 0
    while checked < 40:
        occluder = _blob(rng)
        h, w = occluder.shape[:2]
        x, y = int(rng.integers(-w + 10, 100)), int(rng.integers(-h + 10, 100))
        gain = float(np.float32(rng.uniform(1.5, 4.0)))
        s = Scene(np.zeros((112, 112, 3), np.uint8), occluder, float(x), float(y), gain)
        if not camera.overlap_after(s, (0.0, 0.0)):
            continue
        checked += 1
        distances = scenes.stored_distances(s, move_set)
        assert len(distances) == len(move_set.occluding)
        for m, d in zip(move_set.occluding, distances):
            assert d > 0
            assert _covered_by_numpy(occluder, x, y, gain, m.vector, d * (1 + 1e-6)) == 0, (m.name, d)
            before = [d - k / gain for k in (1e-4, 0.01, 0.1, 0.5, 1.0, 1.5, 2.0) if d - k / gain >= 0]
            assert any(_covered_by_numpy(occluder, x, y, gain, m.vector, b) for b in before), (m.name, d)
        drawn = int(rng.integers(1, len(move_set)))
        label = scenes.way_out(distances, drawn, move_set)
        assert distances[label - 1] == min(distances)


def _brute_count(binary, x, y, area):
    h, w = binary.shape
    canvas = np.zeros((112 + 2 * h, 112 + 2 * w), np.uint8)
    if -w < x < 112 and -h < y < 112:
        canvas[y + h:y + 2 * h, x + w:x + 2 * w] = binary
    return int((canvas[h:h + 112, w:w + 112] & area).sum())


def test_diagonal_slide_counts_match_a_brute_force_count():
    rng = np.random.default_rng(2)
    area = template.measured_area("region")
    for side in ("top-left", "top-right", "bottom-left", "bottom-right"):
        binary = (_blob(rng)[..., 3] >= 128).astype(np.uint8)
        xs, ys, counts = placement.slide(binary, side, float(rng.uniform(-10, 10)))
        for k in rng.choice(len(xs), 25, replace=False):
            assert counts[k] == _brute_count(binary, int(xs[k]), int(ys[k]), area)


@pytest.mark.parametrize("of", ["region", "image", "covered"])
def test_edge_slide_counts_match_a_brute_force_count(of):
    """The edges' counts: the product over the region's box (region, or the crop less what an
    earlier occluder covers) and the running column sums over the whole crop (image)."""
    rng = np.random.default_rng(3)
    for side in placement.EDGES:
        binary = (_blob(rng)[..., 3] >= 128).astype(np.uint8)
        covered = None
        if of == "covered":
            covered = np.zeros((112, 112), bool)
            covered[int(rng.integers(0, 60)):int(rng.integers(60, 112)), int(rng.integers(0, 60)):] = True
        measure = "region" if of == "region" else "image"
        area = template.measured_area(measure).astype(bool) & (~covered if covered is not None else True)
        xs, ys, counts = placement.slide(binary, side, float(rng.uniform(-30, 30)), measure, covered)
        for k in rng.choice(len(xs), 40, replace=False):
            assert counts[k] == _brute_count(binary, int(xs[k]), int(ys[k]), area.astype(np.uint8))


def test_axis_last_reach_matches_the_reach_map_on_and_far_off_the_crop():
    """The axis moves' last whole step read from line ends gives what the per-direction reach map
    (and, off the map, the point-by-point walk) gives."""
    rng = np.random.default_rng(4)
    for _ in range(60):
        binary = _blob(rng)[..., 3] >= 128
        extents = camera._Extents(binary)
        h, w = binary.shape
        far = camera.REACH_MARGIN + 200
        x, y = (int(v) for v in rng.integers(-far, 112 + far, 2)) if rng.random() < 0.3 else \
            (int(rng.integers(-w, 112)), int(rng.integers(-h, 112)))
        for move in moves.AXIS.occluding:
            assert camera._axis_last_reach(extents, x, y, move.pixel_step) == \
                camera._last_reach(binary, x, y, move.pixel_step)


@pytest.mark.parametrize("side", ["top-left", "bottom-right", "left", "bottom"])
def test_placement_reaches_the_target_from_every_side(side):
    rng = np.random.default_rng(7)
    settings = scenes.SceneSettings(gain=(1.5, 4.0), scale=(0.9, 1.5), across=0.25, soften=0.8, tolerance=0.02,
                                    max_rescales=3, max_redraws=10)
    objects = [_blob(rng, soften=0) for _ in range(5)]
    for target in (0.25, 0.45):
        drawn = scenes.occlude(rng, settings, [side], target, len(objects), objects.__getitem__)
        assert drawn.placed
        occluder, x, y = drawn.layer()
        _, mask = camera.view(Scene(np.zeros((112, 112, 3), np.uint8), occluder, float(x), float(y), 2.0))
        assert abs(template.occlusion(mask) - target) <= settings.tolerance
        # the move that clears an occluder from this side slides it straight back out
        way = moves.ALL.moves[moves.ALL.label_of_side(side)]
        d = camera.needed_distance(Scene(np.zeros((112, 112, 3), np.uint8), occluder, float(x), float(y), 2.0), way)
        away = moves.ALL.moves[moves.ALL.mirror_labels[way.label]] if side in ("left",) else None
        assert d > 0 and (away is None or d < camera.needed_distance(
            Scene(np.zeros((112, 112, 3), np.uint8), occluder, float(x), float(y), 2.0), away))


def test_union_of_occluders_clears_when_the_last_one_does():
    """Several occluders move together: the union clears along a move exactly when the last of them
    does (binary alphas, so compositing adds nothing at the edges)."""
    rng = np.random.default_rng(11)
    settings = scenes.SceneSettings(gain=(1.5, 4.0), scale=(0.9, 1.5), across=0.25, soften=0.0, tolerance=0.02,
                                    max_rescales=3, max_redraws=10, occluders=(2, 3))
    objects = [_blob(rng, soften=0) for _ in range(6)]
    face = np.zeros((112, 112, 3), np.uint8)
    checked = 0
    for _ in range(20):
        sides = scenes.draw_sides(rng, settings, "left", moves.MOVE_SETS["diagonal"].sides)
        assert 2 <= len(sides) <= 3 and len(set(sides)) == len(sides) and sides[0] == "left"
        drawn = scenes.occlude(rng, settings, sides, 0.5, len(objects), objects.__getitem__)
        if not drawn.placed:
            continue
        checked += 1
        occluder, x, y = drawn.layer()
        union = Scene(face, occluder, float(x), float(y), 2.5)
        _, mask = camera.view(union)
        assert abs(template.occlusion(mask) - 0.5) <= 0.02 + 0.01  # the share the placement counted
        each = [camera.needed_distances(Scene(face, p.occluder, float(p.x), float(p.y), 2.5), moves.ALL.occluding)
                for p in drawn.placed]
        together = camera.needed_distances(union, moves.ALL.occluding)
        assert together == pytest.approx(np.max(each, axis=0), abs=1e-4)
    assert checked >= 10


@pytest.fixture(scope="module")
def diagonal_scenes(sample_objects, tmp_path_factory):
    from occgen.stages.compose import ComposeConfig, compose

    out = tmp_path_factory.mktemp("diagonal")
    compose(ComposeConfig(faces=str(SAMPLE / "faces"), objects=str(sample_objects), num=60, seed=4,
                          samples_per_shard=30, moves="diagonal", occluders=(1, 3)), str(out))
    return out


def test_a_diagonal_folder_records_its_moves_and_labels(diagonal_scenes):
    manifest = formats.read_manifest(diagonal_scenes)
    assert manifest["config"]["moves"] == "diagonal" and manifest["config"]["occluders"] == [1, 3]
    rows = formats.read_table(diagonal_scenes).to_pylist()
    names = moves.MOVE_SETS["diagonal"].names
    features = pq.ParquetFile(next(diagonal_scenes.glob("part-*.parquet"))).schema_arrow.metadata[b"huggingface"]
    assert list(names) == json.loads(features)["info"]["features"]["label"]["names"]
    counts = set()
    for r in rows:
        assert len(r["needed_distances"]) == 8
        assert len(r["occluder_ids"]) == len(r["occluder_sides"])
        counts.add(len(r["occluder_ids"]))
        if r["label"]:
            assert r["needed_distances"][r["label"] - 1] == min(r["needed_distances"])
            assert r["occluder_ids"][0] == r["object_id"] and r["occluder_sides"][0] == r["side"]
            s = scenes.from_row(r)
            m = moves.ALL.moves[r["label"]]
            d = r["needed_distances"][r["label"] - 1]
            assert camera.overlap_after(s, (m.vector[0] * d, m.vector[1] * d)) == 0
    assert counts >= {1, 2, 3}
    assert sum(r["label"] > 4 for r in rows) > 0  # some way out is diagonal


def test_render_and_train_follow_the_folders_moves(diagonal_scenes, tmp_path):
    from occgen.stages.render import RenderConfig, render

    render(RenderConfig(scenes=str(diagonal_scenes), seed=1, rows="full"), str(tmp_path / "pairs"))
    manifest = formats.read_manifest(tmp_path / "pairs")
    assert manifest["config"]["moves"] == "diagonal"
    rows = formats.read_table(tmp_path / "pairs", columns=["label", "trial_direction", "needed_distance",
                                                         "needed_distances"]).to_pylist()
    for r in rows:
        assert r["trial_direction"] in (0, r["label"]) and len(r["needed_distances"]) == 8
        if r["label"]:
            assert r["needed_distance"] == pytest.approx(r["needed_distances"][r["label"] - 1], rel=1e-6, abs=1e-6)


def test_older_scenes_folders_read_as_axis(tmp_path):
    assert moves.of_config({"seed": 0, "occlusion_of": "region"}) is moves.AXIS
    from occgen.formats.schema import load

    old = load("scenes").of_folder({"schema_version": 2, "config": {}})
    assert old.label_names == moves.AXIS.names and "occluder_ids" not in old.names
    new = load("scenes").of_folder({"schema_version": 4, "config": {"moves": "diagonal"}})
    assert new.label_names == moves.MOVE_SETS["diagonal"].names


def test_a_diagonal_apdc_has_nine_classes_and_render_follows_it(diagonal_scenes, small_models, tmp_path):
    """train apdc on a diagonal folder gets one output per move; render --apdc with it picks among
    the nine, and refuses scenes of the other set."""
    pytest.importorskip("torch")
    from occgen.core.errors import InputError
    from occgen.models import checkpoints
    from occgen.stages.embed import EmbedConfig, embed
    from occgen.stages.render import RenderConfig, render
    from occgen.train import ApdcConfig, train_apdc

    render(RenderConfig(scenes=str(diagonal_scenes), seed=1), str(tmp_path / "pairs"))
    embed(EmbedConfig(data=str(tmp_path / "pairs"), recognizer="dlib", precision="fp32"), str(tmp_path / "features"))
    assert formats.read_manifest(tmp_path / "features")["config"]["moves"] == "diagonal"
    metrics = train_apdc(ApdcConfig(data=str(tmp_path / "pairs"), features=str(tmp_path / "features"), epochs=2),
                         str(tmp_path / "apdc.pt"))
    diagonal = moves.MOVE_SETS["diagonal"]
    assert metrics["class_names"] == list(diagonal.names) and len(metrics["confusion"]) == 9
    model, ck = checkpoints.load_apdc(str(tmp_path / "apdc.pt"))
    assert checkpoints.move_set_of(ck) is diagonal and model.fc2.out_features == 9
    render(RenderConfig(scenes=str(diagonal_scenes), seed=1, apdc=str(tmp_path / "apdc.pt"),
                        features=str(tmp_path / "features")), str(tmp_path / "pairs_apdc"))
    picks = formats.read_table(tmp_path / "pairs_apdc", columns=["trial_direction"]).column(0).to_pylist()
    assert set(picks) <= set(range(9))
    # an axis APDC cannot pick the trial moves of diagonal scenes
    with pytest.raises(InputError, match="composed with the diagonal moves"):
        render(RenderConfig(scenes=str(diagonal_scenes), seed=1, apdc=str(small_models[0])), str(tmp_path / "bad"))
