"""The trained policy on a robot (occgen.robot.ActivePolicy, occgen act): from a frame to a move, the
same computation as eval's full method."""

import json

import cv2
import numpy as np
import pytest

from conftest import SAMPLE, run_cli

pytest.importorskip("torch")
pytest.importorskip("dlib")

from occgen.core import imageio
from occgen.evaluation import active
from occgen.evaluation.config import EvalConfig
from occgen.evaluation.probes import Objects, probe_distribution
from occgen.models.checkpoints import apdc_model, load_checkpoint, load_mr
from occgen.robot import ActivePolicy
from occgen.sim import camera


def _faces(n):
    return [imageio.decode_rgb(p.read_bytes()) for p in sorted((SAMPLE / "faces").glob("*/*.jpg"))[:n]]


def _policy_probes_and_eval(small_models, sample_objects, seed: int, levels: list, mr=None):
    """The policy of the small models (``mr``: another MR); probes of the sample faces at ``levels``,
    drawn as eval draws them; and eval's own session of the same checkpoints, with the APDC's
    checkpoint."""
    apdc, mr = small_models[0], mr or small_models[1]
    policy = ActivePolicy(str(apdc), str(mr))
    cfg = EvalConfig(protocol="lfw", pairs=str(apdc), images=str(SAMPLE / "faces"), objects=str(sample_objects))
    settings, _ = probe_distribution(cfg, None, policy.move_set)
    objects = Objects(str(sample_objects), "train")
    rng = np.random.default_rng(seed)
    probes = [active.make_probe(f, level, rng, settings, objects, policy.move_set)
              for f, level in zip(_faces(len(levels)), levels)]
    ck = load_checkpoint(str(apdc), "apdc")
    session = active.Session(policy.recognizer, ck["feature_map"], apdc_model(ck), load_mr(str(mr))[0],
                             move_set=policy.move_set)
    return policy, probes, session, ck


def test_the_policy_moves_the_camera_where_evals_full_method_does(small_models, sample_objects):
    """Probes drawn as eval draws them: from each one's first view the policy's move, then from the
    trial's two views its distance, land the camera where eval's full method (one round, its own
    session of the same checkpoints) puts it, probe for probe."""
    apdc, mr = small_models
    policy, probes, session, ck = _policy_probes_and_eval(small_models, sample_objects, 5, [0.0, 0.3, 0.5, 0.6] * 4)
    step = 8.0
    want = active.run_apdc_mr(session, probes, "t", step, max_travel=10 * step).offsets
    moved = 0
    for probe, expected in zip(probes, want):
        first = camera.view(probe.scene, (0.0, 0.0), with_mask=False)[0]
        decision = policy.decide(first)
        assert decision.face and decision.found_by == "aligned" and decision.box == [0, 0, 112, 112]
        assert abs(sum(decision.probabilities.values()) - 1) < 1e-5
        assert decision.probability == max(decision.probabilities.values())
        if decision.stop:
            offset = np.zeros(2)
        else:
            vector = policy.move_set.vectors[policy.move_set.names.index(decision.move)]
            after = camera.view(probe.scene, tuple(vector * step), with_mask=False)[0]
            distance = policy.after_trial(first, after)
            assert distance.move >= 1 and distance.remaining == pytest.approx(distance.move - 1)
            offset = vector * step * distance.move
            moved += 1
        np.testing.assert_allclose(offset, expected, atol=1e-5)
    assert moved  # the comparison covered trials, not only stops


def test_a_frame_is_found_and_aligned_and_a_frame_without_a_face_is_answered(small_models, tmp_path):
    apdc, mr = small_models
    policy = ActivePolicy(str(apdc.parent))  # the folder occgen train wrote both into
    face = _faces(1)[0]
    frame = np.zeros((480, 640, 3), np.uint8) + 90  # a VGA frame with the face somewhere in it
    frame[100:324, 300:524] = cv2.resize(face, (224, 224), interpolation=cv2.INTER_LINEAR)
    decision = policy.decide(frame)
    assert decision.face and decision.found_by in ("hog", "cnn")
    left, top, right, bottom = decision.box
    assert 280 <= left < right <= 544 and 80 <= top < bottom <= 344  # the box lies on the face
    assert decision.verification_threshold == load_checkpoint(str(apdc), "apdc")["verification_threshold"]["value"]
    empty = policy.decide(np.zeros((240, 320, 3), np.uint8))
    assert not empty.face and "no face" in empty.why and empty.move is None
    assert not policy.after_trial(frame, np.zeros((240, 320, 3), np.uint8)).face

    (tmp_path / "frames").mkdir()
    cv2.imwrite(str(tmp_path / "frames" / "a.png"), frame[:, :, ::-1])
    cv2.imwrite(str(tmp_path / "frames" / "b.png"), np.zeros((240, 320, 3), np.uint8))
    lines = [json.loads(x) for x in run_cli("act", tmp_path / "frames", "--models", apdc.parent).stdout.splitlines()]
    assert [line["frame"].endswith(n) for line, n in zip(lines, ("a.png", "b.png"))] == [True, True]
    assert lines[0]["face"] and lines[0]["move"] == decision.move and not lines[1]["face"]
    trial = json.loads(run_cli("act", tmp_path / "frames" / "a.png", "--after", tmp_path / "frames" / "a.png",
                               "--models", apdc.parent).stdout)
    assert trial["face"] and trial["move"] >= 1
    mismatch = run_cli("act", tmp_path / "frames", "--after", tmp_path / "frames" / "a.png", "--models", apdc.parent,
                       check=False)
    assert mismatch.returncode != 0 and "one after each" in mismatch.stderr
    with pytest.raises(ValueError, match="RGB image"):
        policy.decide(np.zeros((10, 10), np.float32))


def test_the_simulated_loop_is_tables_closed_loop_and_draws_each_step(small_models, sample_objects, tmp_path):
    """play() from each probe's first view ends where eval's closed loop (three rounds, the APDC's
    fitted rule) ends; occgen simulate draws every step and records it."""
    from occgen.robot.simulate import play

    apdc, mr = small_models
    policy, probes, session, ck = _policy_probes_and_eval(small_models, sample_objects, 9, [0.3, 0.45, 0.6] * 4)
    step = 8.0
    want = active.run_apdc_mr(session, probes, "t", step, max_travel=10 * step, rounds=3, rule=ck["loop_rule"]).offsets
    for probe, expected in zip(probes, want):
        final, steps = play(policy, lambda off, p=probe: camera.view(p.scene, tuple(off), with_mask=False)[0], step, 3)
        np.testing.assert_allclose(final, expected, atol=1e-5)
        assert steps[0].what == "look" and all(s.what in ("look", "trial", "back") for s in steps)

    out = tmp_path / "sim"
    proc = run_cli("simulate", "--models", apdc.parent, "--faces", SAMPLE / "faces", "--objects", sample_objects,
                   "--split", "train", "--n", 3, "--out", out)
    assert "played 3 faces" in proc.stdout
    record = json.loads((out / "simulate.json").read_text())
    assert len(record["episodes"]) == 3 and all(e["steps"][0]["what"] == "look" for e in record["episodes"])
    sheet = cv2.imread(str(out / "simulate.png"))
    assert sheet is not None and sheet.shape[0] > 3 * 224


def test_a_signed_mr_on_the_robot_goes_back_or_decides_again_where_eval_does(small_models, small_signed,
                                                                             sample_objects):
    """With a signed MR, play() (one round) ends where eval's full method ends, probe for probe, on
    the trials whose axis the MR says does not clear (a second look off that axis, a second trial)
    and on the others; the rule's threshold is set so that both kinds occur."""
    from occgen.robot.simulate import play

    policy, probes, session, _ = _policy_probes_and_eval(small_models, sample_objects, 5, [0.3, 0.45, 0.6] * 4,
                                                         mr=small_signed[1])
    step = 8.0
    first = active.directions_at_start(session, probes, "t")
    views = [camera.view(p.scene, (0.0, 0.0), with_mask=False)[0] for p in probes]
    trials = [camera.view(p.scene, tuple(policy.move_set.vectors[d] * step), with_mask=False)[0]
              for p, d in zip(probes, first)]
    out = session.ratios(np.stack(views), np.stack(trials))
    assert out.shape == (len(probes), 2) and session.mr.trial_rule["fitted_on"]
    moved = first != 0
    rule = {**session.mr.trial_rule, "off_axis_above": float(np.median(out[moved, 1]))}
    session.mr.trial_rule = policy.trial_rule = rule
    want = active.run_apdc_mr(session, probes, "t", step, max_travel=10 * step)
    again = 0
    for probe, expected in zip(probes, want.offsets):
        final, steps = play(policy, lambda off, p=probe: camera.view(p.scene, tuple(off), with_mask=False)[0], step, 1)
        np.testing.assert_allclose(final, expected, atol=1e-5)
        again += sum(s.what == "trial" for s in steps) == 2
        if sum(s.what == "trial" for s in steps) == 2:
            assert steps[1].answer["ask_again"] and not steps[3].answer["ask_again"]
            assert steps[2].answer["move"] not in (steps[0].answer["move"], "none")
    assert 0 < again < moved.sum()
