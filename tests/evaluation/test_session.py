"""The evaluation's session: the APDC's first call and its wrong calls by kind, the mirrored read,
and what it keeps of thousands of probes."""

import numpy as np
import pytest

from occgen.evaluation import active, direction
from occgen.sim import moves


def test_wrong_calls_by_kind_on_axis_and_diagonal_moves():
    axis = moves.AXIS
    names = list(axis.names)
    left, right, up, down = (names.index(n) for n in ("left", "right", "up", "down"))
    assert direction.kind_of(left, left, axis.vectors) is None
    assert direction.kind_of(left, 0, axis.vectors) == "none_for_a_move"
    assert direction.kind_of(0, up, axis.vectors) == "move_for_none"
    assert direction.kind_of(left, right, axis.vectors) == "opposite_side"
    assert direction.kind_of(up, down, axis.vectors) == "opposite_side"
    assert direction.kind_of(left, down, axis.vectors) == "other_axis"
    labels = np.array([left, left, left, right, up, 0, 0])
    chosen = np.array([left, right, down, right, 0, 0, left])
    got = direction.from_confusion(direction.confusion(labels, chosen, len(axis)), axis)
    assert got["calls"] == 7 and got["wrong"] == 4 and got["accuracy"] == pytest.approx(3 / 7)
    assert got["wrong_by_kind"] == {"none_for_a_move": 1, "move_for_none": 1, "opposite_side": 1, "other_axis": 1}
    assert got["by_way_out"]["left"] == pytest.approx(1 / 3) and got["by_way_out"]["down"] is None
    diagonal = moves.move_set("diagonal")
    d = list(diagonal.names)
    assert direction.kind_of(d.index("up-left"), d.index("down-right"), diagonal.vectors) == "opposite_side"
    assert direction.kind_of(d.index("up-left"), d.index("up"), diagonal.vectors) == "other_axis"
    # how much longer the chosen direction's own way out is than the shortest, for the wrong moves
    distances = [(4.0, 5.0, 8.0, 20.0)] * 7  # left, right, up, down
    other = direction.other_ways_out(labels, chosen, distances)
    assert other["calls"] == 2  # right for left (5/4), down for left (20/4); none, and a move for none, are not
    assert other["within"] == {"1.25": 0.5, "1.5": 0.5} and other["median_factor"] == pytest.approx((1.25 + 5) / 2)
    # the checkpoint's validation confusion gives the same figures; a matrix of another shape none
    assert direction.validation({"confusion": direction.confusion(labels, chosen, len(axis)).tolist()}, axis) == got
    assert direction.validation({"confusion": [[1]]}, axis) is None and direction.validation(None, axis) is None


class _Recognizer:
    """A recognizer whose map is the crop, coarsened: what the APDC reads moves with the pixels."""

    id = "fake:coarse"

    def __call__(self, faces, maps=()):
        faces = np.asarray(faces, np.float32) / 255
        return faces.reshape(len(faces), -1)[:, :16] + 1, {m: faces[:, ::8, ::8, :] for m in maps}


def test_the_mirrored_read_sees_a_mirrored_view_as_the_view_with_left_and_right_swapped():
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    apdc = torch.nn.Linear(14 * 14 * 3, len(moves.AXIS))
    views = np.random.default_rng(1).integers(0, 256, (6, 112, 112, 3), dtype=np.uint8)
    mirrored = np.ascontiguousarray(views[:, :, ::-1])
    swap = moves.AXIS.mirror_labels
    plain = active.Session(_Recognizer(), "map", apdc, move_set=moves.AXIS)
    both = active.Session(_Recognizer(), "map", apdc, move_set=moves.AXIS, apdc_mirror=True)
    _, one = plain.read(views)
    _, one_mirrored = plain.read(mirrored)
    _, read = both.read(views)
    _, read_mirrored = both.read(mirrored)
    assert not np.allclose(one_mirrored, one[:, swap], atol=1e-3)  # a plain APDC is not symmetric
    np.testing.assert_allclose(read_mirrored, read[:, swap], atol=1e-5)
    np.testing.assert_allclose(np.exp(read).sum(1), 1.0, atol=1e-5)  # still log-probabilities
    # the average of the two reads, in probability
    np.testing.assert_allclose(np.exp(read), (np.exp(one) + np.exp(one_mirrored[:, swap])) / 2, atol=1e-5)
    # the session's cache serves the combined read to every method
    got = both.features([("v", i) for i in range(len(views))], lambda key: views[key[1]])[1]
    np.testing.assert_allclose(got, read, atol=1e-6)
    # a view embedded for its embedding alone is read in the mirror only when the APDC is asked about it
    late = active.Session(_Recognizer(), "map", apdc, move_set=moves.AXIS, apdc_mirror=True)
    keys = [("v", i) for i in range(len(views))]
    assert late.features(keys, lambda key: views[key[1]], reads=False)[1] is None
    np.testing.assert_allclose(late._cache[keys[0]][1], one[0], atol=1e-6)  # the plain read, for now
    np.testing.assert_allclose(late.features(keys, lambda key: views[key[1]])[1], read, atol=1e-6)
    assert late.computed == len(views)  # embedded once


def test_a_session_keeps_the_float_layers_of_its_latest_scenes_only(monkeypatch):
    torch = pytest.importorskip("torch")
    from occgen.evaluation.protocols import Face, Pair

    monkeypatch.setattr(active, "LAYERS_KEPT", 5)
    faces, probes = _random_probes(12, 0.3)
    assert all(p.placed for p in probes)
    assert not any("layer" in p.scene.__dict__ or "alpha_layer" in p.scene.__dict__ for p in probes)  # let go
    torch.manual_seed(0)
    session = active.Session(_Recognizer(), "map", torch.nn.Linear(14 * 14 * 3, 5))
    before = [camera_view(p) for p in probes]
    active.run_apdc(session, probes, "t", 3, 4.0)
    kept = [p for p in probes if "layer" in p.scene.__dict__]
    assert 0 < len(kept) <= 5
    # a view after its layer was let go is the same, to the byte
    assert all(np.array_equal(camera_view(p), b) for p, b in zip(probes, before))
    # a probe's own face is one view, whatever role asks for it
    pairs = [Pair(Face("a"), Face("b"), True)]
    clear = [active.Probe(active.Scene(faces[0], None, 0.0, 0.0, 2.0), 0, 0.0, 0.0, face="b")]
    session.features([active.face_key(p.second.key) for p in pairs], lambda key: faces[0])
    computed = session.computed
    active.final_embeddings(session, clear, ("t1", 0), active.stay(1))
    assert session.computed == computed and session.reused >= 1


def _random_probes(n: int, level: float) -> tuple[np.ndarray, list]:
    """``n`` random faces, and each occluded to ``level`` by one random opaque object, as eval draws probes."""
    from occgen.sim.scene import DEFAULTS, SCALES, SceneSettings

    rng = np.random.default_rng(0)
    objects = [np.dstack([rng.integers(0, 256, (60, 50, 3)), np.full((60, 50), 255)]).astype(np.uint8)]
    settings = SceneSettings(**{k: DEFAULTS[k] for k in ("gain", "across", "soften", "tolerance", "max_rescales",
                                                         "max_redraws")}, scale=SCALES["image"], occlusion_of="image")
    faces = rng.integers(0, 256, (n, 112, 112, 3), dtype=np.uint8)
    return faces, [active.make_probe(f, level, np.random.default_rng(i), settings, objects) for i, f in enumerate(faces)]


def camera_view(probe):
    from occgen.sim import camera

    return camera.view(probe.scene, (3.0, -2.0), with_mask=False)[0]


def test_a_signed_mr_sends_the_camera_back_or_asks_the_apdc_again_off_the_axis():
    """The full method with a signed MR: a negative ratio moves the camera back past its start; a
    trial whose axis the MR says does not clear is followed, from the trial's view, by the APDC's pick
    off that axis, a second trial and its move (unless axis_retry is off); the paper's MR as before."""
    torch = pytest.importorskip("torch")
    from occgen.models import policy

    np.testing.assert_allclose(policy.move_after_trial(1.0, [-0.25, 0.5, -1e-4, 2.0], 10.0), [-4, 2, -10, 1])
    np.testing.assert_allclose(policy.travel_after_trial(1.0, [-4.0, 2.0, 1.0]), [6, 2, 1])

    class Fixed(torch.nn.Module):  # an MR that reads every trial the same way
        def __init__(self, out):
            super().__init__()
            self.out, self.signed = torch.tensor(out, dtype=torch.float32), len(out) == 2

        def predict(self, x_t, x_next):
            return self.out.expand(len(x_t), *self.out.shape) if self.signed else self.out.expand(len(x_t))

    _, probes = _random_probes(10, 0.4)
    torch.manual_seed(3)
    apdc = torch.nn.Linear(14 * 14 * 3, 5)
    with torch.no_grad():
        apdc.bias[0] = -50.0  # it always picks a move
    vectors, opposite = moves.AXIS.vectors, moves.AXIS.opposite_labels
    step = 4.0

    def run(out, axis_retry=True):
        session = active.Session(_Recognizer(), "map", apdc, Fixed(out), axis_retry=axis_retry)
        first = active.directions_at_start(session, probes, "t")
        return active.run_apdc_mr(session, probes, "t", step, max_travel=10 * step), first, session

    paper, first, _ = run([0.5])
    np.testing.assert_allclose(paper.offsets, vectors[first] * 8.0)
    back, _, _ = run([-0.5, 0.1])
    np.testing.assert_allclose(back.offsets, vectors[first] * -8.0)
    np.testing.assert_allclose(back.travel, 16.0)
    np.testing.assert_allclose(back.moves, 2)
    kept, _, _ = run([0.5, 0.9], axis_retry=False)
    np.testing.assert_allclose(kept.offsets, paper.offsets)
    again, _, session = run([0.5, 0.9])
    trial = vectors[first] * step
    logp = session.features([("t", i, round(float(t[0]), 6), round(float(t[1]), 6)) for i, t in enumerate(trial)],
                            active._view(probes, session))[1]
    second = policy.off_axis_direction(logp, first, opposite)
    assert (second != 0).all() and (second != first).all() and (second != opposite[first]).all()
    np.testing.assert_allclose(again.offsets, trial + vectors[second] * 8.0)
    np.testing.assert_allclose(again.travel, 12.0)
    np.testing.assert_allclose(again.moves, 3)


def test_a_signed_mrs_rule_is_fitted_to_err_on_one_in_a_hundred_of_the_pairs_it_should_leave_alone():
    from occgen.models import policy

    rng = np.random.default_rng(0)
    n = 4000
    signed = np.where(rng.uniform(size=n) < 0.1, -0.5, 0.5)
    off = (rng.uniform(size=n) < 0.2).astype(float)
    pred = np.stack([signed + rng.normal(0, 0.3, n), np.clip(0.3 + 0.4 * off + rng.normal(0, 0.15, n), 0, 1)], 1)
    rule = policy.fit_trial_rule(pred, signed, off)
    assert rule["back_below"] <= 0 and rule["off_axis_above"] >= policy.OFF_AXIS_AT
    assert rule["back_false"] == pytest.approx(0.01, abs=0.002) and rule["off_axis_false"] == pytest.approx(0.01, abs=0.002)
    assert 0 < rule["back_found"] < 1 and 0 < rule["off_axis_found"] < 1
    ratio, again = policy.read_trial(pred, rule)
    np.testing.assert_array_equal(ratio < 0, pred[:, 0] < rule["back_below"])  # a negative it does not trust is on
    np.testing.assert_allclose(np.abs(ratio), np.abs(pred[:, 0]))
    np.testing.assert_array_equal(again, pred[:, 1] > rule["off_axis_above"])
    # without a rule: back below 0, again above 0.5; the paper's MR: the ratio alone
    ratio, again = policy.read_trial(pred)
    np.testing.assert_array_equal(ratio, pred[:, 0])
    np.testing.assert_array_equal(again, pred[:, 1] > 0.5)
    assert policy.read_trial(np.array([0.5, 0.25]))[1] is None
