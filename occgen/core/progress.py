"""How long work tells its progress: one protocol for every command.

A command that runs long takes ``progress``, an object with one method::

    task = progress.plan(total, unit, desc)   # a piece of work whose size is known: `total` units
    task.advance(n)                           # n more units done
    task.note(epoch=3, loss="0.0412")         # figures to show beside it (optional)
    task.close()                              # the piece is over

``plan`` may be called several times in one command (the evaluation aligns, then runs each
step; the demo runs every stage), once for each piece, in order.  A task needs ``advance``; a
``note`` or ``close`` it lacks is skipped.  ``None`` shows nothing.  The CLI's bars, log lines and
silence (``occgen --progress``) are one such object; a notebook can pass its own.
"""

from __future__ import annotations

from typing import Protocol


class Task(Protocol):
    def advance(self, n: int) -> None: ...


class Progress(Protocol):
    def plan(self, total: int | None, unit: str, desc: str) -> Task: ...


class _Quiet:
    def advance(self, n: int) -> None:
        pass


class _Shown:
    """A task as the library drives it: ``note`` and ``close`` only when the task has them."""

    def __init__(self, task):
        self._task = task

    def advance(self, n: int) -> None:
        self._task.advance(n)

    def note(self, **values) -> None:
        if hasattr(self._task, "note"):
            self._task.note(**values)

    def close(self) -> None:
        if hasattr(self._task, "close"):
            self._task.close()


def plan(progress: Progress | None, total: int | None, unit: str, desc: str) -> _Shown:
    """``progress.plan(total, unit, desc)``, as a task with ``advance``, ``note`` and ``close``;
    one that shows nothing when ``progress`` is None."""
    return _Shown(_Quiet() if progress is None else progress.plan(total, unit, desc))


class _Named:
    def __init__(self, progress: Progress, desc: str):
        self.progress, self.desc = progress, desc

    def plan(self, total: int | None, unit: str, desc: str) -> Task:
        return self.progress.plan(total, unit, self.desc)


def named(progress: Progress | None, desc: str) -> Progress | None:
    """``progress`` with every piece of work it is planned for shown as ``desc`` (the demo names
    each piece by its step)."""
    return None if progress is None else _Named(progress, desc)
