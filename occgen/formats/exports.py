"""The formats ``occgen export`` writes, by name.

An export format is a module (or any object) with:

* ``SUMMARY``: one line for ``--help``;
* ``owns(name) -> bool``: whether a file of an output folder (its path under the folder, ``/``
  between folders) is one this format writes, so that an earlier export of it can be replaced;
* ``write(parts, target, options) -> dict``: write the rows into ``target`` (a
  :class:`~occgen.storage.Folder`, local or in a bucket, its lock held and empty of any earlier
  export) and return what ``_export.json`` records of them (``samples`` and ``bytes`` at least).
  ``parts`` yields Arrow tables, one part of the source folder at a time; ``options`` is an
  :class:`ExportOptions`.

``export`` writes ``_export.json`` last.  A new format is one module and its registration:
:data:`FORMATS` ``.register(name, "package.module")``, or the ``occgen.export_formats``
entry-point group of an installed package.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..core.registry import Registry

FORMATS = Registry("export format", "occgen.export_formats",
                   {"webdataset": "occgen.formats.webdataset", "lance": "occgen.formats.lance"})


@dataclass(frozen=True)
class ExportOptions:
    """What every export format is told: the source's table, its image columns (struct of bytes
    and path), and the samples in each file it writes."""

    table: str
    images: tuple[str, ...]
    samples_per_shard: int


def summaries() -> dict[str, str]:
    """Each format's name and its one line of help, without importing its library."""
    out = {}
    for name in FORMATS.names():
        try:
            out[name] = FORMATS.get(name).SUMMARY
        except Exception as e:  # noqa: BLE001 - a broken plug-in is listed, and refused when chosen
            out[name] = f"(cannot be loaded: {type(e).__name__})"
    return out
