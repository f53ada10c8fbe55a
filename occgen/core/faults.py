"""Kill points for the kill-and-resume tests.

With ``OCCGEN_KILL_AT=POINT:N`` in the environment, the process kills itself with SIGKILL the
N-th time it reaches ``POINT`` (N defaults to 1).  The points are named where the stages and the
store call :func:`reached`: ``extract_photo``, ``compose_sample``, ``render_scene`` and
``embed_batch`` inside a shard's work, ``shard_written`` after a shard's temporary file is whole,
``shard_renamed`` after its rename and before the manifest records it, and ``manifest_written``
after a manifest's temporary file is whole, before its rename.  Without the variable this costs
one dictionary lookup.
"""

from __future__ import annotations

import os
import signal

_counts: dict[str, int] = {}


def reached(point: str) -> None:
    spec = os.environ.get("OCCGEN_KILL_AT")
    if not spec:
        return
    name, _, n = spec.partition(":")
    if name != point:
        return
    _counts[point] = _counts.get(point, 0) + 1
    if _counts[point] == int(n or 1):
        os.kill(os.getpid(), signal.SIGKILL)
