"""The uncertainty of the evaluation's figures: each accuracy's interval, and paired tests between
methods on the same pairs.

Every method is scored on the same pairs with the same 10-fold protocol, so two methods can be
compared pair by pair: a pair is *correct* for a method when its distance falls on the right side
of the threshold that its fold's other nine folds chose for that method.  McNemar's exact test
then asks whether the pairs on which exactly one of the two methods is right split evenly.
"""

from __future__ import annotations

import math

import numpy as np

from .verification import THRESHOLDS, fold_indices, verify


def correct_per_pair(dist: np.ndarray, same: np.ndarray, valid: np.ndarray, folds: int = 10,
                     thresholds: np.ndarray = THRESHOLDS) -> np.ndarray:
    """Whether each pair is called right at its fold's threshold (chosen on the other folds, as
    :func:`occgen.evaluation.verification.verify` chooses it); a pair whose face was not found is
    never right."""
    return verify(dist, same, valid, folds, thresholds)["right"]


def mcnemar_exact(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sided exact McNemar p-value for per-pair correctness ``a`` and ``b`` of two methods on
    the same pairs: a binomial test of the discordant pairs against an even split."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    only_a, only_b = int(np.sum(a & ~b)), int(np.sum(~a & b))
    n = only_a + only_b
    if n == 0:
        return 1.0
    k = min(only_a, only_b)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return float(min(1.0, 2.0 * tail))


def pairwise(right: dict[str, np.ndarray]) -> dict:
    """McNemar's exact test between every two methods on the same pairs (``right``: method ->
    per-pair correctness): ``p[i][j]`` is the p-value of methods i and j, and ``only_right[i][j]``
    the number of pairs that method i calls right and method j wrong (the discordant counts the
    test rests on, so a reader can recompute it)."""
    names = list(right)
    p = [[mcnemar_exact(right[a], right[b]) for b in names] for a in names]
    only = [[int(np.sum(np.asarray(right[a], bool) & ~np.asarray(right[b], bool))) for b in names] for a in names]
    return {"methods": names, "p": p, "only_right": only}


def wilson_interval(correct: np.ndarray, z: float = 1.959963984540054) -> tuple[float, float]:
    """The 95% Wilson score interval of the accuracy over pairs (``correct`` per pair)."""
    correct = np.asarray(correct, bool)
    n = len(correct)
    if n == 0:
        return (0.0, 1.0)
    p = float(correct.mean())
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def balanced_subset(same: np.ndarray, n: int, folds: int = 10) -> np.ndarray:
    """Indices of ``n`` pairs, half matched and half mismatched, taken evenly from the protocol's
    folds in file order (the first pairs of each kind in each fold), so that the subset's own
    10 folds line up with the full list's."""
    same = np.asarray(same, bool)
    per_fold = [n // folds + (1 if f < n % folds else 0) for f in range(folds)]
    chosen = []
    for f, test in enumerate(fold_indices(len(same), folds)):
        want_same = per_fold[f] // 2 + (per_fold[f] % 2 if f % 2 == 0 else 0)
        matched = [i for i in test if same[i]][:want_same]
        mismatched = [i for i in test if not same[i]][:per_fold[f] - len(matched)]
        if len(matched) + len(mismatched) < per_fold[f]:  # a fold short of one kind: top up from it
            rest = [i for i in test if i not in set(matched) | set(mismatched)]
            mismatched += rest[:per_fold[f] - len(matched) - len(mismatched)]
        chosen += sorted(matched + mismatched)
    return np.asarray(chosen, dtype=np.int64)
