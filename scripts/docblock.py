"""One generated block of a doc: the text between ``<!-- NAME -->`` and ``<!-- /NAME -->``,
written again by the script that measures it."""

from __future__ import annotations

import re
from pathlib import Path


def _marker(name: str) -> re.Pattern:
    return re.compile(rf"(<!-- {re.escape(name)} -->\n?)(.*?)(<!-- /{re.escape(name)} -->)", re.S)


def block(doc: Path, name: str) -> str | None:
    """The text between the ``name`` markers of ``doc``, or None where it has none."""
    m = _marker(name).search(doc.read_text())
    return m.group(2) if m else None


def replace_block(doc: Path, name: str, text: str) -> None:
    """Put ``text`` between the ``name`` markers of ``doc`` (the one pair of them it must hold)."""
    new, count = _marker(name).subn(lambda m: m.group(1) + text + m.group(3), doc.read_text())
    if count != 1:
        raise SystemExit(f"{doc.name} has no <!-- {name} --> ... <!-- /{name} --> markers")
    doc.write_text(new)

