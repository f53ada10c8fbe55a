"""Bounded waits and stopping: the time every network call and every model run may take, the grace
a stop request is given, and the hooks through which a stop request reaches native work.

Each limit is an environment setting, checked once where it is read, with its range stated, and
refused in one line (:class:`~occgen.core.errors.ConfigError`) when it is not a number in that range:

``OCCGEN_NETWORK_TIMEOUT``
    seconds a request to an object store may wait to connect, or between two reads of an answer
    (60 by default, 1 to 3600); a store that stops answering fails the run in one line, and a
    resume finishes it.
``OCCGEN_MODEL_TIMEOUT``
    seconds one call of an ONNX recognizer may run, its load-time probe included (600 by
    default, 1 to 86400); a graph that never ends is stopped there, in one line.
``OCCGEN_STOP_GRACE``
    seconds a run is given to stop cleanly after the first SIGINT, SIGTERM or SIGHUP (10 by
    default, 0 to 600); past it, or at a second signal, the process exits at once, leaving only what
    a kill leaves, which a resume handles (temporary files, and in a bucket a lock that expires).
"""

from __future__ import annotations

import math
import os
import threading
from typing import Callable

from .errors import ConfigError, printable


def seconds(name: str, default: float, low: float, high: float) -> float:
    """The environment setting ``name`` as seconds: ``default`` when unset, else a finite number
    from ``low`` to ``high``, or one :class:`ConfigError` line naming it and its range."""
    raw = os.environ.get(name)
    if raw is None or not raw.strip():
        return float(default)
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not (low <= value <= high):  # NaN fails both sides
        raise ConfigError(name, printable(raw, 40), f"must be a number of seconds from {low:g} to {high:g}")
    return value


def network_timeout() -> float:
    return seconds("OCCGEN_NETWORK_TIMEOUT", 60, 1, 3600)


def model_timeout() -> float:
    return seconds("OCCGEN_MODEL_TIMEOUT", 600, 1, 86400)


def stop_grace() -> float:
    return seconds("OCCGEN_STOP_GRACE", 10, 0, 600)


_hooks: set = set()
_guard = threading.Lock()
_requested = threading.Event()


def on_stop(hook: Callable[[], None]) -> Callable[[], None]:
    """Call ``hook`` (from another thread) when a stop is requested, for native work that a
    signal cannot interrupt (an ONNX run); returns the function that removes it again."""
    with _guard:
        _hooks.add(hook)
    if _requested.is_set():
        hook()
    return lambda: _remove(hook)


def _remove(hook) -> None:
    with _guard:
        _hooks.discard(hook)


def request_stop() -> None:
    """Ask every native call under way to stop (each :func:`on_stop` hook, once)."""
    _requested.set()
    with _guard:
        hooks = list(_hooks)
    for hook in hooks:
        try:
            hook()
        except Exception:  # noqa: BLE001 - a hook that fails must not keep the others from running
            pass


def stop_requested() -> bool:
    return _requested.is_set()
