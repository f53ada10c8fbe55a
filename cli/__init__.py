"""The ``occgen`` command line (installed as ``occgen.cli``)."""

import signal as _signal
import sys as _sys


def _interrupted_while_starting(signum, frame):
    _sys.stderr.write("\ninterrupted; run the same command again to resume\n")
    raise SystemExit(130)


# Ctrl-C before the commands are ready (while the CLI's modules load) ends quietly too;
# ``main`` hands SIGINT back to Python's own handler once it is loaded.
if _signal.getsignal(_signal.SIGINT) is _signal.default_int_handler:
    _signal.signal(_signal.SIGINT, _interrupted_while_starting)
