"""The ``occgen`` command line (installed as ``occgen.cli``)."""

import os as _os
import signal as _signal
import sys as _sys


def _interrupted_while_starting(signum, frame):
    # nothing is open yet, so the process ends at once: an exception raised here could surface
    # wrapped in another (Python 3.11 wraps those raised while a class body is set up)
    _sys.stderr.write("\ninterrupted; run the same command again to resume\n")
    _sys.stderr.flush()
    _os._exit(128 + signum)


# Ctrl-C, SIGTERM or SIGHUP before a command starts (while the CLI's modules load, while click
# parses) ends quietly too; each command installs its own handlers as it starts (``friendly_errors``).
if _signal.getsignal(_signal.SIGINT) is _signal.default_int_handler:
    _signal.signal(_signal.SIGINT, _interrupted_while_starting)
for _ending in (_signal.SIGTERM, _signal.SIGHUP):
    if _signal.getsignal(_ending) is _signal.SIG_DFL:
        _signal.signal(_ending, _interrupted_while_starting)
