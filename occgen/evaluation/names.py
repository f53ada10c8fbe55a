"""The names of the evaluation's methods and of its pairs.parquet columns, in one place: the
tables, the report and its figures read them here."""

from __future__ import annotations

METHOD_NAMES = {"baseline": "no active perception", "apdc_1": "APDC, 1 step", "apdc_2": "APDC, 2 steps",
                "apdc_3": "APDC, 3 steps", "apdc_mr": "APDC + MR (full method)",
                "apdc_mr_compare": "APDC + the second MR (--compare-mr)",
                "oracle": "oracle (true direction and distance)", "clean": "clean (no occlusion)"}


def rounds(name: str) -> str | None:
    """K of the closed loop's name apdc_mr_K, else None."""
    last = name.rsplit("_", 1)[-1]
    return last if name.startswith("apdc_mr_") and last.isdigit() else None


def method_name(name: str) -> str:
    if rounds(name):
        return f"APDC + MR, up to {rounds(name)} rounds (closed loop)"
    return METHOD_NAMES.get(name, name)


def short_name(name: str) -> str:
    """A method's name in a few characters, for a plot's axis or a preview's tile."""
    return f"loop-{rounds(name)}" if rounds(name) else _SHORT.get(name, name)


_SHORT = {"baseline": "none", "apdc_1": "APDC-1", "apdc_2": "APDC-2", "apdc_3": "APDC-3", "apdc_mr": "APDC+MR",
          "apdc_mr_compare": "APDC+MR'", "oracle": "oracle", "clean": "clean"}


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
