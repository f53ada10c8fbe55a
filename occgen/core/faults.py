"""Kill points for the kill-and-resume tests.

With ``OCCGEN_KILL_AT=POINT:N`` in the environment, the process kills itself with SIGKILL the
N-th time it reaches ``POINT`` (N defaults to 1); ``POINT:N:TERM`` (or ``INT``, ``HUP``) sends that
signal instead, as a scheduler or a terminal would, at that very moment.  The points are named
where the stages and the store call :func:`reached`: ``extract_photo``, ``compose_sample``,
``render_scene`` and ``embed_batch`` inside a shard's work, ``shard_written`` after a shard's
temporary file is whole, ``shard_renamed`` after its rename and before the manifest records it,
``manifest_written`` after a manifest's temporary file is whole, before its rename, and
``export_part`` as an export hands its writer a part (from the writer's own threads, for Lance).
Without the variable this costs one dictionary lookup; a value that is not of that form is
refused in one line (:class:`~occgen.core.errors.ConfigError`).
"""

from __future__ import annotations

import os
import re
import signal

from .errors import ConfigError

_counts: dict[str, int] = {}
#: the signals a kill point can send
SIGNALS = {"KILL": signal.SIGKILL, "TERM": signal.SIGTERM, "INT": signal.SIGINT, "HUP": signal.SIGHUP}


def parse(spec: str) -> tuple[str, int, int]:
    """(point, n, signal) of an ``OCCGEN_KILL_AT`` value."""
    found = re.fullmatch(r"([a-z_]+)(?::(\d{1,9}))?(?::([A-Z]+))?", spec)
    if not found or (found.group(2) is not None and int(found.group(2)) < 1) or \
            (found.group(3) is not None and found.group(3) not in SIGNALS):
        raise ConfigError("OCCGEN_KILL_AT", spec, "must be POINT, POINT:N or POINT:N:SIGNAL (N at least 1, SIGNAL "
                          f"one of {', '.join(SIGNALS)})")
    return found.group(1), int(found.group(2) or 1), SIGNALS[found.group(3) or "KILL"]


def reached(point: str) -> None:
    spec = os.environ.get("OCCGEN_KILL_AT")
    if not spec:
        return
    name, n, signum = parse(spec)
    if name != point:
        return
    _counts[point] = _counts.get(point, 0) + 1
    if _counts[point] == n:
        os.kill(os.getpid(), signum)
