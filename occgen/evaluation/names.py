"""The names of the evaluation's methods (declared in :mod:`occgen.evaluation.methods`) and of
its pairs.parquet columns, in one place: the tables, the report and its figures read them here."""

from __future__ import annotations

from . import methods


def method_name(name: str) -> str:
    """A method's name in the report (:func:`occgen.evaluation.methods.title`)."""
    return methods.title(name)


def short_name(name: str) -> str:
    """A method's name in a few characters, for a plot's axis or a preview's tile."""
    return methods.short(name)


def _token(x: float) -> str:
    """A level or step as it appears in a column name: 30 (percent), 4, 2p5."""
    return f"{x:g}".replace(".", "p")


def level_prefix(level: float) -> str:
    """The pairs.parquet columns of Table I at ``level`` (a fraction) start with this."""
    return f"t1_{_token(100 * float(level))}"


def method_prefix(step: float, name: str) -> str:
    """The pairs.parquet columns of Table II method ``name`` at ``step`` start with this (the clean
    probe's, the same at every step, with ``t2_clean``)."""
    return "t2_clean" if name == "clean" else f"t2_s{_token(float(step))}_{name}"
