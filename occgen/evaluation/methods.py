"""The methods of Table II, declared once: each a way of moving the camera from the probe's pose,
with its names in the report and the models it needs.  Table II runs every method of
:data:`METHODS` whose models are given, in the declared order, and the report, the plots, the
per-pair columns and the docs take their names from here.

Adding a method is one module (or one entry here) and its registration::

    from occgen.evaluation import methods

    def far_left(trial, step):          # -> {name: Outcome}
        ...
    methods.METHODS.register("far_left", methods.Method("far_left", "always far to the left", "far-left",
                                                         order=50, outcomes=far_left))

An installed package adds one through the ``occgen.eval_methods`` entry-point group.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..core.registry import Registry
from ..models.policy import MAX_MOVE_IN_TRIALS
from . import active


@dataclass(frozen=True)
class Trial:
    """What a method moves with: the evaluation's session (networks and view cache), the Table II
    probes, their move set, the models (``apdc``, ``mr``, ``compare_mr``: each None when not
    given), the APDC-only step counts, the closed loop's rounds and its stopping rule."""

    session: active.Session
    probes: list
    move_set: object
    models: dict
    apdc_steps: tuple[int, ...] = (1, 2, 3)
    mr_rounds: int = 1
    loop_rule: dict | None = None


@dataclass(frozen=True)
class Method:
    """A Table II method.  ``name`` is its key in the tables and the per-pair columns; a family
    of methods (one per step count) writes ``{k}`` where the count goes (``apdc_{k}``), and its
    ``title`` and ``short`` may too (``{s}``: an ``s`` when k is not 1).  ``outcomes(trial, step)``
    gives each of its names' :class:`~occgen.evaluation.active.Outcome` at a step (None: scored
    apart, as the clean probe is); ``fixed`` ones do not depend on the step and are run once.
    ``needs`` names the models it runs on."""

    name: str
    title: str
    short: str
    order: int
    outcomes: Callable[[Trial, float], dict] | None = None
    needs: tuple[str, ...] = ()
    fixed: bool = False

    def matches(self, name: str) -> re.Match | None:
        return re.fullmatch(re.escape(self.name).replace(re.escape("{k}"), r"(?P<k>\d+)"), name)

    def runs_with(self, models: dict) -> bool:
        return self.outcomes is not None and all(models.get(m) is not None for m in self.needs)


def _baseline(trial: Trial, step: float) -> dict:
    return {"baseline": active.stay(len(trial.probes))}


def _apdc_steps(trial: Trial, step: float) -> dict:
    return {f"apdc_{k}": active.run_apdc(trial.session, trial.probes, "t2", k, step) for k in trial.apdc_steps}


def _full_method(trial: Trial, step: float) -> dict:
    return {"apdc_mr": active.run_apdc_mr(trial.session, trial.probes, "t2", step, max_travel=MAX_MOVE_IN_TRIALS * step)}


def _closed_loop(trial: Trial, step: float) -> dict:
    if trial.mr_rounds <= 1:
        return {}
    return {f"apdc_mr_{trial.mr_rounds}": active.run_apdc_mr(trial.session, trial.probes, "t2", step,
                                                             max_travel=MAX_MOVE_IN_TRIALS * step, rounds=trial.mr_rounds,
                                                             rule=trial.loop_rule)}


def _compare_mr(trial: Trial, step: float) -> dict:
    return {"apdc_mr_compare": active.run_apdc_mr(trial.session, trial.probes, "t2", step, max_travel=MAX_MOVE_IN_TRIALS * step,
                                                  mr=trial.models["compare_mr"])}


def _oracle(trial: Trial, step: float) -> dict:
    return {"oracle": active.run_oracle(trial.probes, trial.move_set)}


#: every method, by name; ``ordered()`` gives them in Table II's order
METHODS = Registry("evaluation method", "occgen.eval_methods", {
    "baseline": Method("baseline", "no active perception", "none", 0, _baseline, fixed=True),
    "apdc_k": Method("apdc_{k}", "APDC, {k} step{s}", "APDC-{k}", 10, _apdc_steps, needs=("apdc",)),
    "apdc_mr": Method("apdc_mr", "APDC + MR (full method)", "APDC+MR", 20, _full_method, needs=("apdc", "mr")),
    "apdc_mr_k": Method("apdc_mr_{k}", "APDC + MR, up to {k} rounds (closed loop)", "loop-{k}", 30, _closed_loop,
                        needs=("apdc", "mr")),
    "apdc_mr_compare": Method("apdc_mr_compare", "APDC + the second MR (--compare-mr)", "APDC+MR'", 40,
                              _compare_mr, needs=("apdc", "mr", "compare_mr")),
    "oracle": Method("oracle", "oracle (true direction and distance)", "oracle", 90, _oracle, fixed=True),
    "clean": Method("clean", "clean (no occlusion)", "clean", 100),
})


def ordered() -> list[Method]:
    """Every method, in Table II's order."""
    return sorted((METHODS.get(n) for n in METHODS.names()), key=lambda m: m.order)


def runnable(trial: Trial) -> list[Method]:
    """The methods the trial's models allow, in Table II's order."""
    return [m for m in ordered() if m.runs_with(trial.models)]


def outcomes(trial: Trial, step: float, fixed: dict, done: Callable[[Method], None] = lambda m: None) -> dict:
    """Every method's outcomes at ``step`` that its models allow, in Table II's order (``fixed``
    keeps the outcomes of the methods that do not depend on the step, across steps); ``done(method)``
    is called as each one has run."""
    found = {}
    for method in runnable(trial):
        if method.fixed:
            if method.name not in fixed:
                fixed[method.name] = method.outcomes(trial, step)
            found.update(fixed[method.name])
        else:
            found.update(method.outcomes(trial, step))
        done(method)
    return found


def _named(name: str, field: str) -> str:
    for method in ordered():
        match = method.matches(name)
        if match:
            k = match.groupdict().get("k")
            text = getattr(method, field)
            return text.format(k=k, s="" if k == "1" else "s") if k is not None else text
    return name


def title(name: str) -> str:
    """A method's name in the report: ``apdc_2`` -> ``APDC, 2 steps``."""
    return _named(name, "title")


def short(name: str) -> str:
    """A method's name in a few characters, for a plot's axis or a preview's tile."""
    return _named(name, "short")


def first_choice(trial: Trial) -> np.ndarray:
    """The APDC's first pick for every probe, from the probe's own pose (what the full method and
    the first step of every APDC-only method act on)."""
    return active.directions_at_start(trial.session, trial.probes, "t2")
