"""The camera moves: one table, from which every stage, schema, model and policy takes them.

A move is a camera translation in the image plane.  Each records:

``name``    its label name (``none``, ``left``, ... ``down-right``);
``label``   its class id: the label of a scene it clears, the APDC's output index;
``vector``  the unit camera vector ``(dx, dy)`` (image x right, y down);
``side``    the side of the image an occluder it clears comes from (the occluder slides the
            opposite way to the camera, so it leaves by the side it came from);
``mirror``  the name of its mirror image under a left-right flip of the view.

A move set is the moves a folder, a model and an evaluation use.  ``axis`` is the paper's four
(and the default); ``diagonal`` adds the four diagonals as unit vectors.  A folder records its
set in its config (``moves``); one written before the choice existed reads as ``axis``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np


@dataclass(frozen=True)
class Move:
    name: str
    label: int
    vector: tuple[float, float]
    side: str
    mirror: str

    @property
    def pixel_step(self) -> tuple[int, int]:
        """The occluder's whole-pixel step in the image along this move: the sign of each component
        of the occluder's displacement (opposite to the camera's)."""
        return (-int(np.sign(self.vector[0])), -int(np.sign(self.vector[1])))

    @property
    def pixels_per_unit(self) -> float:
        """Occluder pixels along each moving axis per unit of camera move, at parallax gain 1."""
        return max(abs(self.vector[0]), abs(self.vector[1]))


_D = 1 / math.sqrt(2)
#: every side an occluder can come from, in the order scenes draw them
SIDES = ("left", "right", "top", "bottom", "top-left", "top-right", "bottom-left", "bottom-right")
NONE = Move("none", 0, (0.0, 0.0), "", "none")
_AXIS = (Move("left", 1, (-1.0, 0.0), "right", "right"),
         Move("right", 2, (1.0, 0.0), "left", "left"),
         Move("up", 3, (0.0, -1.0), "bottom", "up"),
         Move("down", 4, (0.0, 1.0), "top", "down"))
_DIAGONAL = (Move("up-left", 5, (-_D, -_D), "bottom-right", "up-right"),
             Move("up-right", 6, (_D, -_D), "bottom-left", "up-left"),
             Move("down-left", 7, (-_D, _D), "top-right", "down-right"),
             Move("down-right", 8, (_D, _D), "top-left", "down-left"))


@dataclass(frozen=True)
class MoveSet:
    """The moves of one set, ``none`` first, in label order."""

    name: str
    moves: tuple[Move, ...]

    def __len__(self) -> int:
        return len(self.moves)

    @property
    def names(self) -> tuple[str, ...]:
        """The label names, in label order (the ClassLabel names of a folder of this set)."""
        return tuple(m.name for m in self.moves)

    @property
    def occluding(self) -> tuple[Move, ...]:
        """The moves that clear something: every move but none, in label order."""
        return self.moves[1:]

    @property
    def sides(self) -> tuple[str, ...]:
        """The sides an occluder comes from: the edges, then (diagonal) the corners."""
        return tuple(side for side in SIDES if any(m.side == side for m in self.occluding))

    @cached_property
    def vectors(self) -> np.ndarray:
        """(len, 2) float64 camera vectors by label (none is zero)."""
        return np.array([m.vector for m in self.moves], np.float64)

    @cached_property
    def mirror_labels(self) -> np.ndarray:
        """The label of each label's mirror image under a left-right flip."""
        index = {m.name: m.label for m in self.moves}
        return np.array([index[m.mirror] for m in self.moves], np.int64)

    @cached_property
    def opposite_labels(self) -> np.ndarray:
        """The label of each label's opposite move, the way back along its axis (none's is none)."""
        index = {tuple(np.round(m.vector, 9)): m.label for m in self.moves}
        return np.array([index[tuple(np.round(-np.asarray(m.vector, np.float64), 9) + 0.0)] for m in self.moves],
                        np.int64)

    def label_of_side(self, side: str) -> int:
        for m in self.occluding:
            if m.side == side:
                return m.label
        raise KeyError(f"move set {self.name!r} has no move that clears an occluder from {side!r}")

    def side_of(self, label: int) -> str:
        return self.moves[label].side

    def shortest(self, distances, drawn: int) -> int:
        """The label of the shortest way out, given the needed distance of every occluding move in
        label order; a tie goes to ``drawn``."""
        return min((m.label for m in self.occluding), key=lambda k: (distances[k - 1], k != drawn))


MOVE_SETS = {"axis": MoveSet("axis", (NONE, *_AXIS)), "diagonal": MoveSet("diagonal", (NONE, *_AXIS, *_DIAGONAL))}
AXIS = MOVE_SETS["axis"]
#: every move any set knows, by label
ALL = MOVE_SETS["diagonal"]


def move_set(name: str | None) -> MoveSet:
    """The move set called ``name``; None (a folder or checkpoint from before sets existed): axis."""
    if name is None:
        return AXIS
    try:
        return MOVE_SETS[name]
    except KeyError:
        raise ValueError(f"unknown move set {name!r}: one of {', '.join(MOVE_SETS)}") from None


def of_config(config: dict | None) -> MoveSet:
    """The move set a folder's (or checkpoint's) config records; axis where it records none."""
    return move_set((config or {}).get("moves"))


def of_names(names) -> MoveSet:
    """The move set whose label names are ``names`` (a checkpoint's class names)."""
    for s in MOVE_SETS.values():
        if tuple(names) == s.names:
            return s
    raise ValueError(f"no move set has the classes {list(names)}")
