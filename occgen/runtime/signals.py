"""Every signal a run handles, in one place: how Ctrl-C, SIGTERM and SIGHUP end a run alike.

* :func:`quiet_while_starting`: before a command starts (while the CLI's modules load, while click
  parses), an ending signal ends the process at once and quietly: nothing is open yet.
* :func:`endings_as_ctrl_c`: once a command runs, SIGINT is KeyboardInterrupt again, and SIGTERM
  and SIGHUP raise :class:`Terminated` (a KeyboardInterrupt) where Ctrl-C would, so that a run
  ends the same way whatever ended it: workers stopped, finished shards kept.  A watcher thread
  turns the first ending signal into a stop request for native work
  (:func:`occgen.core.stopping.request_stop`) and exits at once at a second signal, or when the
  run has not ended ``OCCGEN_STOP_GRACE`` seconds after the first.
* :func:`deferred` holds the ending signals back while a pool starts its processes, and
  :func:`sighup_ignored` keeps SIGHUP away from what a block starts.
* :func:`for_fork_server` (imported first in the fork server, by
  :mod:`occgen.runtime.worker_preload`) and :func:`for_worker` (in each worker): Ctrl-C and a
  closed terminal are for the main process alone, which stops the workers itself; the main
  process ends a worker with SIGTERM.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import threading
from contextlib import contextmanager

from ..core import stopping

#: the signals that end a run
ENDINGS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP (a scheduler's kill, a preemption, a closed terminal), raised where Ctrl-C
    would be, so that a run ends the same way: workers stopped, finished shards kept."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def signal_of(error: KeyboardInterrupt) -> int:
    """The signal that ended a run, from the KeyboardInterrupt it raised."""
    return error.signum if isinstance(error, Terminated) else signal.SIGINT


# ------------------------------------------------------------------------------ before a command

def _interrupted_while_starting(signum, frame):
    # nothing is open yet, so the process ends at once: an exception raised here could surface
    # wrapped in another (Python 3.11 wraps those raised while a class body is set up)
    sys.stderr.write("\ninterrupted; run the same command again to resume\n")
    sys.stderr.flush()
    os._exit(128 + signum)


def quiet_while_starting() -> None:
    """An ending signal before a command starts ends the process at once, in one line (where the
    process has not set a handler of its own)."""
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _interrupted_while_starting)
    for ending in (signal.SIGTERM, signal.SIGHUP):
        if signal.getsignal(ending) is signal.SIG_DFL:
            signal.signal(ending, _interrupted_while_starting)


# ------------------------------------------------------------------------------ while a command runs

def _terminated(signum, frame):
    raise Terminated(signum)


_watching = False
_wakeup: list = []


def _exit_now(signum: int, why: str) -> None:
    name = signal.Signals(signum).name
    sys.stderr.write(f"\nstopped by {name}: {why}; exiting now (run the same command again to resume)\n")
    sys.stderr.flush()
    os._exit(128 + signum)


def _watch_endings() -> None:
    """A first SIGINT, SIGTERM or SIGHUP asks for a clean stop (KeyboardInterrupt in the main
    thread, and :func:`occgen.core.stopping.request_stop` for native work a signal cannot interrupt);
    if the run has not ended ``OCCGEN_STOP_GRACE`` seconds later, or at a second signal, the
    process exits at once.  Python's C-level handler writes each signal's number to a wakeup
    socket as the signal arrives, so this thread hears it even while the main thread is held in
    native code or in a call to a store that does not answer."""
    global _watching
    if _watching:
        return
    grace = stopping.stop_grace()  # checked before any work: a bad value is one line
    ours, theirs = socket.socketpair()
    theirs.setblocking(False)
    signal.set_wakeup_fd(theirs.fileno(), warn_on_full_buffer=False)
    _watching = True

    def watch():
        first = None
        while True:
            data = ours.recv(64)
            for signum in data:
                if signum not in ENDINGS:
                    continue
                if first is not None:
                    _exit_now(signum, "a second signal")
                first = signum
                stopping.request_stop()
                timer = threading.Timer(grace, _exit_now, (signum, f"the run did not stop within {grace:g} s of it"))
                timer.daemon = True
                timer.start()

    threading.Thread(target=watch, name="occgen-signals", daemon=True).start()
    _wakeup.extend((ours, theirs))  # kept open for the life of the process


def endings_as_ctrl_c() -> None:
    """From here on Ctrl-C is KeyboardInterrupt, SIGTERM and SIGHUP raise :class:`Terminated`
    (where the process has not set a handler of its own), and the watcher of ending signals runs."""
    if signal.getsignal(signal.SIGINT) is _interrupted_while_starting:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    for ending in (signal.SIGTERM, signal.SIGHUP):
        if signal.getsignal(ending) in (_interrupted_while_starting, signal.SIG_DFL):
            signal.signal(ending, _terminated)
    _watch_endings()


# ------------------------------------------------------------------------------ processes started

@contextmanager
def deferred():
    """Hold Ctrl-C back while the block starts processes; raise it once the block is over.

    A KeyboardInterrupt in the middle of starting a worker would leave that worker unknown to the
    pool, so nothing would stop it.  During the block SIGINT is only noted; the processes started
    inherit it blocked, so none is interrupted during its start-up, before it ignores SIGINT for
    good (:func:`for_fork_server`)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    noted = []
    previous = {}
    for signum in ENDINGS:
        handler = signal.getsignal(signum)
        if signum == signal.SIGINT or callable(handler):  # a signal the process handles itself
            previous[signum] = signal.signal(signum, lambda signum, frame: noted.append(signum))
    previous_mask = signal.pthread_sigmask(signal.SIG_BLOCK, set(previous))
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous_mask)
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    if noted:
        handler = previous[noted[0]]
        if callable(handler):
            handler(noted[0], None)
        elif handler == signal.SIG_DFL:
            raise KeyboardInterrupt


@contextmanager
def sighup_ignored():
    """SIGHUP ignored while the block runs (in the main thread; elsewhere the block runs as it
    is), so that what the block starts inherits it ignored: a closed terminal (SIGHUP to the whole
    group) then does not end it before the main process has stopped the workers."""
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGHUP, signal.SIG_IGN) if in_main else None
    try:
        yield
    finally:
        if in_main:
            signal.signal(signal.SIGHUP, previous)


def for_fork_server() -> None:
    """In the fork server that local workers come from, before any other module loads: neither
    the server nor a worker forked from it ever prints a KeyboardInterrupt traceback of its own."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)  # a closed terminal: the main process stops the workers


def for_worker() -> None:
    """In each worker: Ctrl-C reaches the whole process group, and the main process alone handles
    it (it stops the workers); the main process ends a worker with SIGTERM."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})  # held back while it was started
