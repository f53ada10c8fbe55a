"""Why the full method misses: every Table II pair that the oracle gets right and APDC + MR gets
wrong, put down to one cause, in this order:

``wrong_direction``
    the APDC's first choice was not the probe's shortest way out (none, when the probe was
    occluded, included): the camera never went the way the oracle goes;
``too_short``
    the right direction, but the camera ended short of the needed distance along it: the MR stopped
    it short (or a signed MR sent it back, or off the axis), and part of the occluder is still on
    the face region;
``recognizer``
    the right direction and at least the needed distance, yet the pair is still verified wrongly:
    what the recognizer makes of the view it was given.
"""

from __future__ import annotations

import numpy as np

CAUSES = ("wrong_direction", "too_short", "recognizer")


def breakdown(method_right: np.ndarray, oracle_right: np.ndarray, chosen: np.ndarray, way_out: np.ndarray,
              reached: np.ndarray, needed: np.ndarray) -> dict:
    """The misses of one step: their count, and the count and share of each cause (:data:`CAUSES`).
    ``reached`` is how far the camera ended along the way out (its final offset on the way's
    direction: the travel itself when it only went that way)."""
    miss = np.asarray(oracle_right, bool) & ~np.asarray(method_right, bool)
    wrong = miss & (np.asarray(chosen) != np.asarray(way_out))
    short = miss & ~wrong & (np.asarray(reached, float) < np.asarray(needed, float))
    rest = miss & ~wrong & ~short
    total = int(miss.sum())
    counts = {"wrong_direction": int(wrong.sum()), "too_short": int(short.sum()), "recognizer": int(rest.sum())}
    return {"misses": total, "counts": counts,
            "shares": {k: (v / total if total else None) for k, v in counts.items()}}


def markdown(block: dict | None) -> list[str]:
    """The breakdown as a table of the report, one row per step."""
    if not block or not block.get("steps"):
        return []
    lines = ["", f"Why {block['method']} misses (pairs the oracle gets right and it gets wrong), per step:", "",
             "| step | misses | wrong direction | right direction, too short | right and long enough (recognizer) |",
             "|---|---|---|---|---|"]
    for step, b in block["steps"].items():
        cells = [f"{b['counts'][k]} ({b['shares'][k]:.0%})" if b["misses"] else "0" for k in CAUSES]
        lines.append(f"| {step} | {b['misses']} | " + " | ".join(cells) + " |")
    return lines + [""]
