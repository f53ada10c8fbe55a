"""The tables' schemas and the face template, as data: one JSON file each, read by
:mod:`occgen.formats.schema` (the tables) and :mod:`occgen.sim.template` (the face template)."""

from importlib import resources


def text(name: str) -> str:
    """The raw text of ``occgen/schemas/<name>.json``."""
    return resources.files(__name__).joinpath(f"{name}.json").read_text()
