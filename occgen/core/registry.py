"""A registry: names of the things a user picks by name (an export format, an MR backbone, ...),
each with what makes it.  Built-in entries are given as ``"module:attribute"`` and imported on
first use, so that listing the names (for ``--help``) loads nothing heavy.  An installed package
adds entries through an entry-point group, e.g. in its ``pyproject.toml``::

    [project.entry-points."occgen.export_formats"]
    myformat = "mypackage.myformat"
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points

from .errors import InputError


def _load(spec):
    if not isinstance(spec, str):
        return spec
    module, _, attribute = spec.partition(":")
    value = importlib.import_module(module)
    return getattr(value, attribute) if attribute else value


class Registry:
    """``what`` (words for messages), the entry-point ``group`` plug-ins register in, and the
    built-in entries: a name and an object, or a ``"module[:attribute]"`` to import."""

    def __init__(self, what: str, group: str, builtins: dict):
        self.what, self.group = what, group
        self._entries = dict(builtins)
        self._installed: dict | None = None

    def register(self, name: str, value) -> None:
        """Add (or replace) ``name``: an object, or a ``"module[:attribute]"`` to import on first use."""
        self._entries[name] = value

    def _plugins(self) -> dict:
        # the installed packages' entries, read once a process: scanning every installed package's
        # metadata takes milliseconds, and a name is looked up for every row of a report
        if self._installed is None:
            self._installed = {ep.name: ep for ep in entry_points(group=self.group)}
        return {name: ep for name, ep in self._installed.items() if name not in self._entries}

    def names(self) -> list[str]:
        """Every name: the built-in ones, those registered, those installed packages add."""
        return sorted(set(self._entries) | set(self._plugins()))

    def get(self, name: str):
        """The entry ``name``, imported; :class:`InputError` naming the choices when there is none."""
        if name not in self._entries:
            plugin = self._plugins().get(name)
            if plugin is None:
                raise InputError(f"no {self.what} named {name!r} (there are: {', '.join(self.names())})")
            self._entries[name] = plugin.load()
        self._entries[name] = _load(self._entries[name])
        return self._entries[name]
