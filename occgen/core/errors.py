"""The errors occgen raises on purpose, under one root.

Every failure that a user's input or environment can cause (a bad option, a malformed annotation
file, an output folder held by another run, a disk that is full) is an :class:`OccgenError`.  The
CLI prints those as one line; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import os
import re


class OccgenError(Exception):
    """Root of every error that occgen raises about its inputs, options or outputs."""


class InputError(OccgenError, ValueError):
    """An input folder or file that a stage cannot use (wrong table, incomplete run, ...)."""


class ConfigError(OccgenError, ValueError):
    """A config field with a value it cannot take.  ``field`` is the field's name (the CLI shows
    the option it comes from), ``value`` the value given, ``reason`` what is wrong with it."""

    def __init__(self, field: str, value, reason: str):
        self.field, self.value, self.reason = field, value, reason
        super().__init__(self.message(field))

    def message(self, name: str) -> str:
        """The error's one line, with the field called ``name`` (its option, in the CLI)."""
        return f"{name}: {self.reason} (got {self.value!r})"

    def __reduce__(self):  # travels back from worker processes intact
        return (type(self), (self.field, self.value, self.reason))


class OccgenWarning(UserWarning):
    """Something a run can go on with but a user should hear of (the CLI prints it as one line)."""


def first_line(error: BaseException, limit: int = 160) -> str:
    """An error's message as one line (a library's message over several is joined), at most
    ``limit`` characters; its type's name when the message is empty (as a library's error may be)."""
    lines = [line.strip() for line in str(error).strip().splitlines() if line.strip()]
    return (" ".join(lines) if lines else type(error).__name__)[:limit]


def printable(value, limit: int = 120) -> str:
    """``value`` as one line of at most ``limit`` characters that a terminal shows as it is: a
    control character, a newline or an escape sequence is written as its escape (``\\n``,
    ``\\x1b``), never emitted.  For text that comes from outside (a lock's owner, a setting)."""
    text = "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in str(value))
    return text if len(text) <= limit else text[:limit - 3] + "..."


# ----------------------------------------------------------------------------------------------
# storage: one vocabulary, one root.  Every error about where data lives is a StorageError, one line
# naming the location; its class says what went wrong.

class StorageError(OccgenError):
    """A store that cannot be reached or used: no such bucket, refused credentials, a server that
    does not answer (and, through the classes below, everything else storage can refuse)."""


class NotFound(StorageError):
    """No object of that name (in a bucket that exists)."""


class NotReadable(StorageError):
    """A folder is not a readable occgen output (no manifest, a damaged or replaced shard, ...)."""


#: the old name of :class:`NotReadable`, kept for one release
StoreError = NotReadable


def os_reason(error: OSError) -> str:
    """What the system said, in its words: the error's own text, or, for a library that wraps the
    system's error in its own message (Lance: ``LanceError(IO): File too large (os error 27), at
    ...``), the system's text for the number it names."""
    if error.strerror:
        return error.strerror
    found = re.search(r"os error (\d+)", str(error))
    return os.strerror(int(found.group(1))) if found else first_line(error)


class WriteFailed(StorageError):
    """A shard or manifest could not be written (disk full, no permission, ...); nothing partial
    is left behind, and what was written before stays as it was."""

    def __init__(self, path, error: OSError | str):
        reason = error if isinstance(error, str) else os_reason(error)
        super().__init__(f"cannot write {path}: {reason}")
        self.path, self.reason = str(path), reason

    def __reduce__(self):  # travels back from worker processes intact
        return (type(self), (self.path, self.reason))


class OutputConflict(OccgenError):
    """The output folder holds something that this run must not overwrite."""


class OutputLocked(OutputConflict):
    """Another run holds the output folder."""
