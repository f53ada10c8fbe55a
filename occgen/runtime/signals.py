"""Every signal a run handles, in one place: how Ctrl-C, SIGTERM and SIGHUP end a run alike.

* :func:`quiet_while_starting`: before a command starts (while the CLI's modules load, while click
  parses), an ending signal ends the process at once and quietly: nothing is open yet.
* :func:`endings_as_ctrl_c`: once a command runs, SIGINT is KeyboardInterrupt again, and SIGTERM
  and SIGHUP raise :class:`Terminated` (a KeyboardInterrupt) where Ctrl-C would, so that a run
  ends the same way whatever ended it: workers stopped, finished shards kept.  The exit status is
  the first signal's (:func:`first_ending`), whatever came after it.  A watcher thread
  turns the first ending signal into a stop request for native work
  (:func:`occgen.core.stopping.request_stop`) and exits at once at a second signal, or when the
  run has not ended ``OCCGEN_STOP_GRACE`` seconds after the first.
* :func:`deferred` holds the ending signals back while a pool starts its processes,
  :func:`raised_after` raises them only once native work with threads of its own has returned, and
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

#: the first ending signal a run got: its exit status is 128 + that signal's number, whatever came
#: after it (a shell expects 130 from a Ctrl-C, even when a SIGTERM followed)
_first: list[int] = []


def _note(signum: int) -> None:
    if not _first:
        _first.append(signum)


def first_ending() -> int | None:
    """The first ending signal this process got since its command started, or None."""
    return _first[0] if _first else None


def ending() -> None:
    """The process is ending for a signal: any further ending signal is ignored, so that the exit
    status stays the first signal's (a signal that came during the exit would end the process by
    itself, with no status of occgen's)."""
    for signum in ENDINGS:
        signal.signal(signum, signal.SIG_IGN)


def _interrupted(signum, frame):
    _note(signum)
    raise KeyboardInterrupt


def _terminated(signum, frame):
    _note(signum)
    raise Terminated(signum)


_watching = False
_wakeup: list = []


def _exit_now(signum: int, why: str) -> None:
    name = signal.Signals(signum).name
    sys.stderr.write(f"\nstopped by {name}: {why}; exiting now (run the same command again to resume)\n")
    sys.stderr.flush()
    os._exit(128 + (first_ending() or signum))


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
                _note(signum)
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
    _first.clear()  # a command's own signals, not those of one before it in the same process
    if signal.getsignal(signal.SIGINT) in (_interrupted_while_starting, signal.default_int_handler):
        signal.signal(signal.SIGINT, _interrupted)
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
    with _noted(block=True):
        yield


@contextmanager
def raised_after():
    """An ending signal during the block is noted, and raised once the block is over, never in the
    middle of it; the watcher still hears it and asks native work to stop
    (:func:`occgen.core.stopping.request_stop`); the block's own code asks the function it is given
    (``with raised_after() as signalled``) whether one came, to end early.

    For native work that calls back into Python from threads of its own (a Lance write pulls its
    rows from a Python reader): an exception raised in the main thread would let the process end
    while those threads still hold Python objects, and the interpreter abort as it shuts down."""
    with _noted(block=False) as signalled:
        yield signalled


@contextmanager
def _noted(block: bool):
    """Yields a function that tells whether an ending signal came during the block (noted here, or
    heard by the watcher, which asks for a stop)."""
    noted = []

    def signalled() -> bool:
        return bool(noted) or stopping.stop_requested()

    if threading.current_thread() is not threading.main_thread():
        yield signalled
        return
    previous = {}

    def note(signum, frame):
        _note(signum)
        noted.append(signum)

    for signum in ENDINGS:
        handler = signal.getsignal(signum)
        if signum == signal.SIGINT or callable(handler):  # a signal the process handles itself
            previous[signum] = signal.signal(signum, note)
    previous_mask = signal.pthread_sigmask(signal.SIG_BLOCK, set(previous)) if block else None
    try:
        yield signalled
    finally:
        if block:
            signal.pthread_sigmask(signal.SIG_SETMASK, previous_mask)
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        # one that only the watcher heard (the main thread was held in native code) counts as well
        came = noted[0] if noted else first_ending() if stopping.stop_requested() else None
        if came in previous:
            handler = previous[came]
            if callable(handler):
                handler(came, None)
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
