"""The APDC's direction as a figure of its own: how often its first call is the true way out,
and, when it is not, what kind of wrong it is.

The full method asks the APDC once, so it is as good as that first call; the kinds say which cure
fits which wrong call:

``none_for_a_move``  it said none where a move was needed (the camera stays);
``move_for_none``    it moved where none was needed;
``opposite_side``    the right axis, the wrong side (left for right): a trial that shows the
                     occluder's share growing can turn it round;
``other_axis``       a direction that is neither the way out nor its opposite (down for left).

The same figures come from the APDC's own validation scenes (the confusion matrix its checkpoint
records), so that the probes and validation can be read side by side.
"""

from __future__ import annotations

import numpy as np

from ..sim.moves import MoveSet

#: the kinds of wrong call, in the report's order
KINDS = ("none_for_a_move", "move_for_none", "opposite_side", "other_axis")


def kind_of(true: int, chosen: int, vectors: np.ndarray) -> str | None:
    """The kind of the call ``chosen`` for the way out ``true`` (None: the right call)."""
    if true == chosen:
        return None
    if chosen == 0:
        return "none_for_a_move"
    if true == 0:
        return "move_for_none"
    a, b = vectors[true], vectors[chosen]
    opposite = np.allclose(a / np.linalg.norm(a), -b / np.linalg.norm(b), atol=1e-9)
    return "opposite_side" if opposite else "other_axis"


def from_confusion(matrix, move_set: MoveSet) -> dict:
    """The direction accuracy of a confusion matrix (rows: the true way out, columns: the call),
    by true way out, and its wrong calls by kind (counts, and shares of the wrong calls)."""
    m = np.asarray(matrix, np.int64)
    names = list(move_set.names)
    total = int(m.sum())
    kinds = dict.fromkeys(KINDS, 0)
    for t in range(len(names)):
        for c in range(len(names)):
            kind = kind_of(t, c, move_set.vectors)
            if kind is not None:
                kinds[kind] += int(m[t, c])
    wrong = sum(kinds.values())
    rows = m.sum(1)
    return {"accuracy": float(np.trace(m) / total) if total else None, "calls": total, "wrong": wrong,
            "by_way_out": {names[t]: (float(m[t, t] / rows[t]) if rows[t] else None) for t in range(len(names))},
            "wrong_by_kind": kinds,
            "wrong_share_by_kind": {k: (v / wrong if wrong else None) for k, v in kinds.items()}}


#: how much longer than the shortest a wrong call's own way out may be and still count as nearly as short
NEARLY = (1.25, 1.5)


def other_ways_out(labels: np.ndarray, chosen: np.ndarray, distances: list) -> dict:
    """Of the wrong calls of a direction on an occluded probe, how long the chosen direction's
    own way out is against the shortest (``distances[i]``: probe i's needed move along each
    occluding move, in label order): the share within each factor of :data:`NEARLY`, and the
    median factor.  A call whose way out is nearly as short is wrong by the label, not by much:
    the trial and the MR clear it along that direction at a little more travel."""
    labels, chosen = np.asarray(labels, np.int64), np.asarray(chosen, np.int64)
    rows = [i for i in range(len(labels)) if labels[i] != 0 and chosen[i] not in (0, labels[i]) and len(distances[i])]
    factors = np.array([distances[i][chosen[i] - 1] / max(distances[i][labels[i] - 1], 1e-9) for i in rows])
    finite = factors[np.isfinite(factors)]
    return {"calls": len(rows),
            "within": {f"{f:g}": (float((factors <= f).mean()) if len(rows) else None) for f in NEARLY},
            "median_factor": float(np.median(finite)) if len(finite) else None,
            "never_clears": int((~np.isfinite(factors)).sum())}


def confusion(labels: np.ndarray, chosen: np.ndarray, classes: int) -> np.ndarray:
    """The (classes, classes) counts of each true way out (rows) against each call (columns)."""
    matrix = np.zeros((classes, classes), np.int64)
    np.add.at(matrix, (np.asarray(labels, np.int64), np.asarray(chosen, np.int64)), 1)
    return matrix


def validation(apdc_metrics: dict | None, move_set: MoveSet) -> dict | None:
    """The same figures on the APDC's validation scenes (held-out people), from the confusion
    its checkpoint records; None without one."""
    matrix = (apdc_metrics or {}).get("confusion")
    if not matrix or np.asarray(matrix).shape != (len(move_set), len(move_set)):
        return None
    return from_confusion(matrix, move_set)
