"""The paper's own figures (Dimaridou, Passalis, Tefas, ArcFace R50), to print beside ours.

Accuracy in percent.  Table I: the second image occluded at each level, no movement.  Table II:
occlusion spread over 20-60 percent; no movement, APDC alone for 1, 2 and 3 steps, the full method
(APDC + MR).  The clean upper bound of Table II is Table I's 0 percent figure.
"""

from __future__ import annotations

FIGURES = {
    "lfw": {"table1": {0.0: 99.81, 0.3: 99.49, 0.4: 97.68, 0.5: 89.75, 0.6: 81.68},
            "table2": {"baseline": 95.04, "apdc_1": 98.23, "apdc_2": 99.41, "apdc_3": 99.59, "apdc_mr": 99.8}},
    "cplfw": {"table1": {0.0: 92.23, 0.3: 90.28, 0.4: 85.64, 0.5: 72.46, 0.6: 63.50},
              "table2": {"baseline": 81.61, "apdc_1": 87.43, "apdc_2": 89.93, "apdc_3": 90.91, "apdc_mr": 92.05}},
}

#: the paper's claim, that two moves of its full method beat the APDC's three fixed steps: the
#: two methods of Table II it compares
CLAIM = {"method": "apdc_mr", "against": "apdc_3"}


def figures(protocol: str) -> dict | None:
    """The paper's figures for ``protocol`` (lfw, cplfw), with the share of the gap between no
    movement and a clean probe that each Table II method recovers; None for other protocols."""
    found = FIGURES.get(protocol)
    if found is None:
        return None
    t2 = dict(found["table2"], clean=found["table1"][0.0])
    base, clean = t2["baseline"], t2["clean"]
    gap = {name: (acc - base) / (clean - base) for name, acc in t2.items()}
    return {"table1": {f"{k:g}": v for k, v in found["table1"].items()}, "table2": t2, "gap_recovered": gap}
