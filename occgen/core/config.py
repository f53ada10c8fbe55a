"""Configs that validate themselves, and carry each field's help, range and default.

Every stage's config is a dataclass built on :class:`Config` whose fields are declared with
:func:`setting`.  The field's metadata says what kind of value it holds, its bounds and its help
text; :meth:`Config.__post_init__` checks every field against it (and then the config's own
cross-field checks), so a notebook user and the CLI get the same :class:`ConfigError` naming the
field.  The CLI generates its options from the same metadata (``occgen.cli.options``), so the
defaults live in one place.

Kinds of field:

* ``int``, ``float``: a number (``float`` refuses NaN and inf) within ``min``/``max``;
* ``bool``; ``str`` (with ``choices``, a regular expression ``pattern`` it must match, or ``nonempty``);
* ``path``: a ``str`` or ``os.PathLike``, stored as ``str``;
* ``range``: a pair ``(a, b)`` of finite numbers with ``a <= b``, each within the bounds (the CLI
  writes it ``a:b``);
* ``names``: a list or tuple of non-empty strings, stored as a tuple (the CLI reads it from a
  file, one name per line);
* ``floats``: a list or tuple of finite numbers within the bounds, stored as a tuple;
* ``dict``, ``record``: free-form values that the config's own check looks after.

A field whose default is ``None`` also takes ``None``.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
import re
from dataclasses import MISSING, asdict
from typing import ClassVar

from .. import storage
from .errors import ConfigError, InputError

KINDS = ("int", "float", "bool", "str", "path", "range", "counts", "names", "floats", "dict", "record")


def setting(default=MISSING, help: str = "", *, kind: str, min=None, max=None, min_open: bool = False,
            max_open: bool = False, choices: tuple | None = None, nonempty: bool = False, pattern: str | None = None,
            option: str | None = None,
            aliases: tuple[str, ...] = (), cli: bool = True, metavar: str | None = None, factory=MISSING):
    """A config field: its default, help text and the values it admits (see the module doc).

    ``option`` names the CLI option when it is not ``--field-name`` (``aliases``: other names it
    answers to); ``cli=False`` keeps the
    field out of the CLI (set by the library itself, e.g. input fingerprints).
    """
    if kind not in KINDS:
        raise TypeError(f"unknown setting kind {kind!r}")
    if kind in ("int", "counts") and max is None:  # a number past what the code below can hold fails there, not here
        raise TypeError("an integer setting needs an upper bound (max)")
    meta = {"help": help, "kind": kind, "min": min, "max": max, "min_open": min_open, "max_open": max_open,
            "choices": tuple(choices) if choices else None, "nonempty": nonempty, "pattern": pattern, "option": option,
            "aliases": tuple(aliases), "cli": cli,
            "metavar": metavar}
    if factory is not MISSING:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


#: the most worker processes (or CPUs in flight, on Ray) and the most threads a run takes
WORKERS_MAX = 4096
THREADS_MAX = 4096
#: the most samples an output shard or an exported file holds
SHARD_SAMPLES_MAX = 1_000_000

#: the largest seed: every stage that takes one accepts it (numpy's generators take any
#: non-negative integer, torch's at most 2**64 - 1, and a reader of a manifest in int64)
SEED_MAX = 2 ** 63 - 1


def seed_setting(help: str):
    """The ``seed`` field of a config: an integer in [0, :data:`SEED_MAX`], the same in every stage."""
    return setting(0, help, kind="int", min=0, max=SEED_MAX)


def bounds_text(meta: dict) -> str:
    """The admitted range of a numeric setting in words, e.g. 'at least 1', 'in [0, 1]'."""
    lo, hi = meta["min"], meta["max"]
    if lo is not None and hi is not None:
        return f"in {'(' if meta['min_open'] else '['}{lo}, {hi}{')' if meta['max_open'] else ']'}"
    if lo is not None:
        return f"{'above' if meta['min_open'] else 'at least'} {lo}"
    if hi is not None:
        return f"{'below' if meta['max_open'] else 'at most'} {hi}"
    return ""


def _number(name: str, value, meta: dict, integer: bool, shown=None):
    shown = value if shown is None else shown
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ConfigError(name, shown, "must be " + ("a whole number" if integer else "a number"))
    if integer:
        if not isinstance(value, numbers.Integral):
            if not float(value).is_integer():
                raise ConfigError(name, shown, "must be a whole number")
        value = int(value)
    else:
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(name, shown, "must be a finite number")
    lo, hi = meta["min"], meta["max"]
    if (lo is not None and (value < lo or (meta["min_open"] and value == lo))) or \
            (hi is not None and (value > hi or (meta["max_open"] and value == hi))):
        raise ConfigError(name, shown, "must be " + bounds_text(meta))
    return value


def _pair(name: str, value, meta: dict, integer: bool, what: str) -> tuple:
    """``value`` as an ordered pair (a, b) of numbers within the field's bounds."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise ConfigError(name, value, what)
    a, b = (_number(name, v, meta, integer, shown=tuple(value)) for v in value)
    if a > b:
        raise ConfigError(name, tuple(value), "the start must not be after the end")
    return (a, b)


def check_field(name: str, value, meta: dict, default):
    """``value`` checked and normalised for the field ``name`` described by ``meta``."""
    kind = meta["kind"]
    if value is None and default is None:
        return None
    if kind == "int":
        return _number(name, value, meta, True)
    if kind == "float":
        return _number(name, value, meta, False)
    if kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(name, value, "must be true or false")
        return value
    if kind in ("str", "path"):
        if kind == "path" and isinstance(value, os.PathLike):
            value = os.fspath(value)
        if not isinstance(value, str):
            raise ConfigError(name, value, "must be a path" if kind == "path" else "must be text")
        if (kind == "path" or meta["nonempty"]) and not value.strip():
            raise ConfigError(name, value, "must not be empty")
        if kind == "path":
            try:
                storage.check_spelling(value)
            except InputError:
                raise ConfigError(name, value, "must be valid UTF-8 text (occgen records every path in its "
                                  "manifests)") from None
            if "\0" in value:
                raise ConfigError(name, value, "must not hold a NUL character")
            value = storage.canonical(value)
        if meta["choices"] and value not in meta["choices"]:
            raise ConfigError(name, value, f"must be one of {', '.join(meta['choices'])}")
        if meta.get("pattern") and not re.fullmatch(meta["pattern"], value):
            raise ConfigError(name, value, "must be one of " + meta["pattern"].replace("|", ", ")
                              .replace(r"(:\d+)?", "[:N]"))
        return value
    if kind == "range":
        return _pair(name, value, meta, False, "must be a pair (a, b)")
    if kind == "counts":  # a whole number N, or a range (a, b) of whole numbers
        if isinstance(value, numbers.Integral) and not isinstance(value, bool):
            value = (value, value)
        return _pair(name, value, meta, True, "must be a whole number N or a range A-B")
    if kind == "floats":
        if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
            raise ConfigError(name, value, "must be a list of numbers")
        out = tuple(_number(name, v, meta, False, shown=tuple(value)) for v in value)
        if not out:
            raise ConfigError(name, value, "must not be empty")
        return out
    if kind == "names":
        if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
            raise ConfigError(name, value, "must be a list of names")
        out = tuple(value)
        if meta["nonempty"] and not out:
            raise ConfigError(name, value, "must name at least one")
        for v in out:
            if not isinstance(v, str) or not v.strip():
                raise ConfigError(name, v, "every name must be non-empty text")
        return out
    if kind == "dict":
        if not isinstance(value, dict):
            raise ConfigError(name, value, "must be a mapping")
        return value
    return value  # "record": checked by the config itself


class Config:
    """Base of the stages' configs: checks every :func:`setting` field when the config is made,
    then :meth:`check` (the config's own rules between fields).  ``takes_urls``: the path
    fields that the stage reads through :mod:`occgen.storage` (object-store URLs); any other path
    field refuses a URL in one line, naming the field."""

    takes_urls: ClassVar[frozenset] = frozenset()

    def __post_init__(self):
        for f in dataclasses.fields(self):
            if "kind" not in f.metadata:
                continue
            default = f.default  # a field with no default (a required one) or a factory's takes no None
            if f.metadata["kind"] == "path" and f.name not in self.takes_urls:
                given = getattr(self, f.name)
                storage.local_only(given, "this command does not read object storage", error=lambda _, f=f, given=given: ConfigError(
                    f.name, given, "must be a local path: this command does not read object storage "
                    "(docs/pipeline.md#object-storage lists those that do)"))
            value = check_field(f.name, getattr(self, f.name), f.metadata, default)
            object.__setattr__(self, f.name, value)
        self.check()

    def check(self) -> None:
        """Rules that tie fields together; raise :class:`ConfigError` naming the field."""

    def to_dict(self) -> dict:
        return asdict(self)

    def replace(self, **changes):
        """A copy with ``changes``, checked again."""
        return dataclasses.replace(self, **changes)


def settings(cls) -> list[dataclasses.Field]:
    """The fields of config class ``cls`` declared with :func:`setting`."""
    return [f for f in dataclasses.fields(cls) if "kind" in f.metadata]
