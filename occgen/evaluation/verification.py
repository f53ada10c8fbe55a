"""The insightface verification protocol: 10 folds in file order; for each, the threshold on the
squared L2 distance of normalised embeddings that is most accurate on the other 9 folds is
scored on it.  Pairs the system could not process (no face found) count as errors.

A fixed threshold (a number, as a deployed robot uses one) replaces the per-fold choice: every
fold is then scored at it.  Operating-point figures (ROC AUC, EER, TAR at a FAR) are computed by
:func:`roc_figures` over the pairs whose faces were both found.
"""

from __future__ import annotations

import numpy as np

from ..models.policy import THRESHOLDS, best_threshold  # noqa: F401 - best_threshold: its old place

#: the false accept rates at which the true accept rate is reported
FARS = (1e-1, 1e-2, 1e-3)


def squared_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared L2 distance between rows of two sets of (normalised) embeddings."""
    return np.sum((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2, axis=1)


def fold_indices(n: int, folds: int = 10) -> list[np.ndarray]:
    """Consecutive folds in file order, the first ``n % folds`` one longer."""
    if n < folds:
        raise ValueError(f"{n} pairs cannot make {folds} folds")
    return np.array_split(np.arange(n), folds)


def fold_of(n: int, folds: int = 10) -> np.ndarray:
    """Each pair's fold (0-based), in file order."""
    out = np.zeros(n, np.int64)
    for f, test in enumerate(fold_indices(n, folds)):
        out[test] = f
    return out


def verify(dist: np.ndarray, same: np.ndarray, valid: np.ndarray | None = None, folds: int = 10,
           thresholds: np.ndarray = THRESHOLDS, fixed: float | None = None) -> dict:
    """The 10-fold protocol on one method's distances.

    Returns the per-fold accuracies and thresholds, their mean and std, and per pair: the
    threshold its fold used (``threshold``) and whether the pair was called right (``right``; a
    pair whose face was not found never is).  With ``fixed`` every fold uses that threshold."""
    dist = np.asarray(dist, np.float64)
    same = np.asarray(same, bool)
    valid = np.ones(len(dist), bool) if valid is None else np.asarray(valid, bool)
    if fixed is None:  # correct[t, i]: pair i is called right at threshold t
        correct = ((dist[None, :] < thresholds[:, None]) == same[None, :]) & valid[None, :]
    accs, chosen = [], []
    per_pair = np.zeros(len(dist))
    right = np.zeros(len(dist), bool)
    for test in fold_indices(len(dist), folds):
        if fixed is None:
            train = np.ones(len(dist), bool)
            train[test] = False
            t = float(thresholds[int(np.argmax(correct[:, train].mean(axis=1)))])
        else:
            t = float(fixed)
        right[test] = ((dist[test] < t) == same[test]) & valid[test]
        per_pair[test] = t
        chosen.append(t)
        accs.append(float(right[test].mean()))
    return {"mean": float(np.mean(accs)), "std": float(np.std(accs)), "folds": accs, "thresholds": chosen,
            "threshold": per_pair, "right": right}


def ten_fold_accuracy(dist: np.ndarray, same: np.ndarray, valid: np.ndarray | None = None, folds: int = 10,
                      thresholds: np.ndarray = THRESHOLDS, fixed: float | None = None) -> dict:
    """Mean and std of the per-fold accuracy, the per-fold figures and thresholds."""
    r = verify(dist, same, valid, folds, thresholds, fixed)
    return {k: r[k] for k in ("mean", "std", "folds", "thresholds")}


def roc_figures(dist: np.ndarray, same: np.ndarray, valid: np.ndarray | None = None,
                fars: tuple[float, ...] = FARS) -> dict:
    """ROC AUC, EER and TAR at each FAR of one method, over the pairs with both faces found.

    A pair is accepted as the same person when its distance is at most the threshold.  AUC is the
    chance that a matched pair is closer than a mismatched one (ties count half).  EER is where the
    false accept and false reject rates cross, interpolated between thresholds.  TAR at FAR f is
    the highest true accept rate at a threshold that accepts at most floor(f x impostors)
    impostor pairs; each figure gives the impostor count and how many false accepts it allows,
    so a TAR at 1e-3 from 300 impostors says that it allows none.  ``curve`` holds the ROC's
    points (FAR, TAR), one per distinct distance."""
    dist, same = np.asarray(dist, np.float64), np.asarray(same, bool)
    keep = np.ones(len(dist), bool) if valid is None else np.asarray(valid, bool)
    dist, same = dist[keep], same[keep]
    genuine, impostor = np.sort(dist[same]), np.sort(dist[~same])
    n_gen, n_imp = len(genuine), len(impostor)
    out = {"pairs": int(keep.sum()), "genuine": n_gen, "impostors": n_imp}
    if not n_gen or not n_imp:
        return dict(out, auc=None, eer=None, tar_at_far=[], curve={"far": [], "tar": []})
    # AUC: P(genuine distance < impostor distance) + half the ties
    below = np.searchsorted(impostor, genuine, side="left")
    not_above = np.searchsorted(impostor, genuine, side="right")
    auc = float(np.sum((n_imp - not_above) + 0.5 * (not_above - below)) / (n_gen * n_imp))
    cuts = np.unique(np.concatenate([genuine, impostor]))
    tar = np.searchsorted(genuine, cuts, side="right") / n_gen
    accepted = np.searchsorted(impostor, cuts, side="right")  # impostors accepted at each cut
    far = accepted / n_imp
    frr = 1 - tar
    # EER: the first cut where FAR >= FRR, interpolated with the one before it
    k = int(np.argmax(far >= frr))
    if k == 0:
        eer = float((far[0] + frr[0]) / 2)
    else:
        d0, d1 = far[k - 1] - frr[k - 1], far[k] - frr[k]
        w = d0 / (d0 - d1) if d1 != d0 else 0.0
        eer = float((far[k - 1] + w * (far[k] - far[k - 1]) + frr[k - 1] + w * (frr[k] - frr[k - 1])) / 2)
    points = []
    for f in fars:
        allowed = int(np.floor(f * n_imp + 1e-9))
        ok = accepted <= allowed
        best = float(tar[ok].max()) if ok.any() else 0.0
        threshold = float(cuts[ok][np.argmax(tar[ok])]) if ok.any() else None
        points.append({"far": f, "tar": best, "threshold": threshold, "impostors": n_imp,
                       "false_accepts_allowed": allowed})
    return dict(out, auc=auc, eer=eer, tar_at_far=points,
                curve={"far": [0.0, *far.round(6).tolist()], "tar": [0.0, *tar.round(6).tolist()]})
