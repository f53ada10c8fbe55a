"""Imported first in the fork server that local workers come from (``engine.PRELOAD``), and
nowhere else: Ctrl-C is for the main process alone, which stops the workers itself.  Ignoring
SIGINT here, before any other module loads, means neither the server nor a worker forked from it
ever prints a KeyboardInterrupt traceback of its own."""

import signal

signal.signal(signal.SIGINT, signal.SIG_IGN)
