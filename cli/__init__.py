"""The ``occgen`` command line (installed as ``occgen.cli``)."""

import os as _os
import signal as _signal
import sys as _sys


def _interrupted_while_starting(signum, frame):
    # nothing is open yet, so the process ends at once: an exception raised here could surface
    # wrapped in another (Python 3.11 wraps those raised while a class body is set up)
    _sys.stderr.write("\ninterrupted; run the same command again to resume\n")
    _sys.stderr.flush()
    _os._exit(130)


# Ctrl-C before a command starts (while the CLI's modules load, while click parses) ends quietly
# too; each command hands SIGINT back to Python's own handler as it starts (``friendly_errors``).
if _signal.getsignal(_signal.SIGINT) is _signal.default_int_handler:
    _signal.signal(_signal.SIGINT, _interrupted_while_starting)
