"""Validation held out by identity: which people a seeded draw sets apart.

Training (``occgen train``) validates on the people this draw holds out, and ``occgen hub`` puts
the same people in its validation split: the same identities, fraction and seed give the same
people, in every table."""

from __future__ import annotations

import numpy as np


def held_out(identities, val_fraction: float, seed: int) -> set[str]:
    """A seeded draw of ``val_fraction`` of the distinct ``identities`` (at least one, and never
    all: one person at least is left to train on; none of one person)."""
    people = sorted(set(identities))
    n_val = min(len(people) - 1, max(1, round(val_fraction * len(people))))
    order = np.random.default_rng([seed, 7]).permutation(len(people))
    return {people[i] for i in order[:max(n_val, 0)]}
