"""Evaluation policy fitted at training time and kept in the APDC's checkpoint: the closed loop's
stopping rule and the verification threshold a deployed robot uses."""

from __future__ import annotations

import numpy as np

#: thresholds tried on the squared distance of unit vectors (0..4), as insightface does
THRESHOLDS = np.arange(0.0, 4.0, 0.01)


def best_threshold(dist: np.ndarray, same: np.ndarray, thresholds: np.ndarray = THRESHOLDS) -> float:
    """The threshold of ``thresholds`` with the highest balanced accuracy (the mean of the true
    accept and true reject rates) on pairs of distances ``dist``: one threshold, chosen once."""
    dist, same = np.asarray(dist, np.float64), np.asarray(same, bool)
    # by counts over the sorted distances: memory of the pairs, not of pairs x thresholds
    genuine, impostor = np.sort(dist[same]), np.sort(dist[~same])
    tar = np.searchsorted(genuine, thresholds, side="left") / len(genuine)
    trr = 1 - np.searchsorted(impostor, thresholds, side="left") / len(impostor)
    return float(thresholds[int(np.argmax((tar + trr) / 2))])


#: the longest move after a trial, in trial moves: a ratio near 0 asks for no more than this
MAX_MOVE_IN_TRIALS = 10


def loop_direction(log_probs: np.ndarray, rule: dict | None, first_round: bool) -> np.ndarray:
    """The move the full method makes from the APDC's log-probabilities (N, moves): its pick, and,
    after the first round of a closed loop with ``rule`` (:func:`fit_loop_rule`), none where its
    log-probability of none is not below the rule's threshold (eval's Table II and the robot's
    policy decide by this one function)."""
    d = np.asarray(log_probs).argmax(1)
    if not first_round and rule is not None:
        d = np.where(np.asarray(log_probs)[:, 0] < rule["log_threshold"], d, 0)
    return d


def move_after_trial(step, ratio, max_travel) -> np.ndarray:
    """The whole move of the full method along the trial's direction, from where the camera
    started, once the MR has read the trial: ``step / ratio``, at most ``max_travel`` and at least
    the trial ``step`` already made.  A negative ratio (a signed MR's: the way out is back along the
    trial's axis) gives a negative move: back past the start, at most ``max_travel`` the other way."""
    ratio = np.asarray(ratio, np.float64)
    length = np.minimum(step / np.maximum(np.abs(ratio), 1e-3), max_travel)
    return np.where(ratio < 0, -length, np.maximum(length, step))


def travel_after_trial(step, total) -> np.ndarray:
    """The camera's travel for a trial of ``step`` and a whole move of ``total``
    (:func:`move_after_trial`): the trial, then the rest, on or back."""
    return step + np.abs(np.asarray(total, np.float64) - step)


#: a signed MR's probability that the trial's axis does not clear, above which the APDC is asked
#: again, for a checkpoint without a fitted rule
OFF_AXIS_AT = 0.5
#: the share of its validation pairs on which a signed MR's fitted rule may act wrongly, per output:
#: sending back a trial whose way is on, asking again after one whose axis clears
TRIAL_FALSE_RATE = 0.01


def share_of(mask) -> float | None:
    """The share of a boolean array that is true (None for an empty one)."""
    return float(np.mean(mask)) if len(mask) else None


def fit_trial_rule(pred: np.ndarray, signed: np.ndarray, off_axis: np.ndarray, rate: float = TRIAL_FALSE_RATE,
                   held_out: str = "people") -> dict:
    """A signed MR's rule, fitted on its validation pairs only: go back only where the signed ratio
    is below ``back_below``, the ``rate`` quantile of it over the pairs whose way is on (at most 0);
    ask the APDC again only where the probability that the axis does not clear is above
    ``off_axis_above``, its ``1 - rate`` quantile over the pairs whose axis clears (at least 0.5).
    Each output then errs on about ``rate`` of the pairs it should leave alone: a right call the
    rule turns wrong costs what a wrong call it rights wins, and right calls are the many.
    ``held_out`` says what the validation pairs hold out of the MR's training, for the record."""
    pred = np.asarray(pred, np.float64).reshape(-1, 2)
    on, clears = np.asarray(signed) > 0, np.asarray(off_axis) < 0.5
    back_below = min(0.0, float(np.quantile(pred[on, 0], rate))) if on.any() else 0.0
    off_axis_above = max(OFF_AXIS_AT, float(np.quantile(pred[clears, 1], 1 - rate))) if clears.any() else OFF_AXIS_AT
    return {"rule": "go back only where the signed ratio is below back_below; ask the APDC again off the trial's "
                    "axis only where the probability that it does not clear is above off_axis_above",
            "back_below": back_below, "off_axis_above": off_axis_above, "false_rate": rate,
            "back_found": share_of(pred[~on, 0] < back_below), "back_false": share_of(pred[on, 0] < back_below),
            "off_axis_found": share_of(pred[~clears, 1] > off_axis_above),
            "off_axis_false": share_of(pred[clears, 1] > off_axis_above),
            "fitted_on": f"the MR's validation pairs ({held_out} held out of its training)"}


def read_trial(out, rule: dict | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """The MR's answer for trial pairs as (ratio, whether to ask the APDC again off the trial's
    axis): the paper's MR gives the ratio alone (None for the second); a signed one (N, 2) is read
    by its fitted ``rule`` (:func:`fit_trial_rule`; without one, back below 0 and again above
    :data:`OFF_AXIS_AT`): a negative ratio it does not trust is taken as on."""
    out = np.asarray(out, np.float64)
    if out.ndim != 2:
        return out, None
    back_below = rule["back_below"] if rule else 0.0
    again_above = rule["off_axis_above"] if rule else OFF_AXIS_AT
    ratio = np.where(out[:, 0] < back_below, out[:, 0], np.abs(out[:, 0]))
    return ratio, out[:, 1] > again_above


def off_axis_direction(log_probs: np.ndarray, directions, opposite: np.ndarray) -> np.ndarray:
    """The APDC's pick among the moves off each trial's axis (neither ``directions`` nor their
    ``opposite``, nor none): where a signed MR says the trial's axis does not clear the face."""
    log_probs = np.array(log_probs, np.float64)
    directions = np.asarray(directions, np.int64)
    rows = np.arange(len(directions))
    log_probs[:, 0] = -np.inf
    log_probs[rows, directions] = -np.inf
    log_probs[rows, np.asarray(opposite)[directions]] = -np.inf
    return log_probs.argmax(1)


#: the share of the APDC's occluded validation scenes on which the closed loop would still move again
LOOP_KEEP_RATE = 0.95


def fit_loop_rule(log_none: np.ndarray, labels: np.ndarray, rate: float = LOOP_KEEP_RATE) -> dict:
    """The closed loop's stopping rule, fitted on the APDC's validation scenes only (``log_none``:
    the APDC's log-probability of none on each, natural log; in logs, since a confident softmax
    saturates to 0 and 1 in float32).

    After the full method's moves, the camera moves again only when the APDC picks a direction
    *and* its log-probability of none is below ``log_threshold``: the ``rate`` quantile of it over
    the occluded validation scenes (so the APDC must be as sure of an occlusion as it is on
    ``rate`` of the occluded scenes it was validated on; at most log 0.5).  And such a further move
    is kept only when the APDC's probability of none rises after it; otherwise the camera goes back
    to where it was and stops.  ``false_move_rate`` is the share of the clear validation scenes
    from which the rule would move, ``miss_rate`` that of the occluded ones at which it would stop."""
    log_none, labels = np.asarray(log_none, np.float64), np.asarray(labels)
    clear, occluded = log_none[labels == 0], log_none[labels != 0]
    half = float(np.log(0.5))
    threshold = min(half, float(np.quantile(occluded, rate))) if len(occluded) else half
    return {"rule": "after the full method's moves, move again only when the APDC picks a direction and its "
                    "log-probability of none is below log_threshold; keep such a move only when that probability "
                    "rises after it, else go back and stop",
            "log_threshold": threshold, "keep_rate": rate, "accept_only_if_none_rises": True,
            "false_move_rate": float((clear < threshold).mean()) if len(clear) else None,
            "miss_rate": float((occluded >= threshold).mean()) if len(occluded) else None,
            "val_clear_scenes": int(len(clear)), "val_occluded_scenes": int(len(occluded)),
            "fitted_on": "the APDC's validation scenes (people held out of its training)"}


#: scenes the verification threshold is chosen on, at most (a seeded draw beyond it)
THRESHOLD_SCENES = 2000


def fit_verification_threshold(embeddings: np.ndarray, identities: np.ndarray, labels: np.ndarray,
                               seed: int = 0) -> dict:
    """One verification threshold, chosen once on the APDC's training scenes, as a deployed robot
    uses one (``occgen eval --threshold train``).

    Every two of the scenes whose view is clear (label none; all the scenes when fewer than 20 are,
    or they show fewer than two people) make a pair, matched when they show the same person.  The
    threshold on the squared distance of the unit embeddings is the one with the highest balanced
    accuracy over those pairs (matched and mismatched pairs weigh the same, since mismatched ones
    far outnumber them)."""
    emb = np.asarray(embeddings, np.float64)
    emb = emb / np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
    identities, labels = np.asarray(identities), np.asarray(labels)
    clear = labels == 0
    on = "the clear views (label none) of the APDC's training scenes"
    if clear.sum() < 20 or len(set(identities[clear])) < 2:
        clear, on = np.ones(len(labels), bool), "the APDC's training scenes (too few clear views to choose on)"
    rows = np.flatnonzero(clear)
    if len(rows) > THRESHOLD_SCENES:
        rows = np.sort(np.random.default_rng([seed, 11]).choice(rows, THRESHOLD_SCENES, replace=False))
    if len(set(identities[rows])) < 2:
        return {"value": None, "on": on, "why": "the training scenes show one person: no mismatched pair"}
    i, j = np.triu_indices(len(rows), 1)
    chosen = emb[rows]  # unit vectors: |a - b|^2 = 2 - 2 a.b, from one Gram matrix, not a row per pair
    dist = np.maximum(2.0 - 2.0 * (chosen @ chosen.T)[i, j], 0.0)
    same = identities[rows[i]] == identities[rows[j]]
    value = best_threshold(dist, same)
    accept = dist < value
    return {"value": value, "on": on, "scenes": int(len(rows)), "matched_pairs": int(same.sum()),
            "mismatched_pairs": int((~same).sum()), "true_accept_rate": float(accept[same].mean()),
            "true_reject_rate": float((~accept[~same]).mean()),
            "chosen_by": "the highest balanced accuracy over every two of those scenes"}
