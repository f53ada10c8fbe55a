"""The insightface verification protocol: 10 folds in file order; for each, the threshold on the
squared L2 distance of normalised embeddings that is most accurate on the other 9 folds is
scored on it.  Pairs the system could not process (no face found) count as errors."""

from __future__ import annotations

import numpy as np

#: thresholds tried on the squared distance of unit vectors (0..4), as insightface does
THRESHOLDS = np.arange(0.0, 4.0, 0.01)


def squared_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared L2 distance between rows of two sets of (normalised) embeddings."""
    return np.sum((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2, axis=1)


def fold_indices(n: int, folds: int = 10) -> list[np.ndarray]:
    """Consecutive folds in file order, the first ``n % folds`` one longer."""
    if n < folds:
        raise ValueError(f"{n} pairs cannot make {folds} folds")
    return np.array_split(np.arange(n), folds)


def ten_fold_accuracy(dist: np.ndarray, same: np.ndarray, valid: np.ndarray | None = None, folds: int = 10,
                      thresholds: np.ndarray = THRESHOLDS) -> dict:
    """Mean and std of the per-fold accuracy, the per-fold figures and thresholds."""
    dist = np.asarray(dist, np.float64)
    same = np.asarray(same, bool)
    valid = np.ones(len(dist), bool) if valid is None else np.asarray(valid, bool)
    # correct[t, i]: pair i is called right at threshold t
    correct = ((dist[None, :] < thresholds[:, None]) == same[None, :]) & valid[None, :]
    accs, chosen = [], []
    for test in fold_indices(len(dist), folds):
        train = np.ones(len(dist), bool)
        train[test] = False
        best = int(np.argmax(correct[:, train].mean(axis=1)))
        chosen.append(float(thresholds[best]))
        accs.append(float(correct[best, test].mean()))
    return {"mean": float(np.mean(accs)), "std": float(np.std(accs)), "folds": accs, "thresholds": chosen}
