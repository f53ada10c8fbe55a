"""Where a location is: a local path or an object-store URL, parsed, joined and compared.

A location is a URL when it has a scheme (``s3://bucket/prefix``); ``file://`` URLs and plain
paths are local folders.  This is the one module of occgen that tells the two apart: everything
else is handed a :class:`~occgen.storage.Folder`.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from ..core.errors import InputError

_SCHEME = re.compile(r"^([a-zA-Z][a-zA-Z0-9+.-]*)://")
#: the extra that installs each scheme's filesystem
EXTRAS = {"s3": "s3", "s3a": "s3", "gs": "gcs", "gcs": "gcs"}


def is_url(location) -> bool:
    """Whether ``location`` names an object-store prefix (a URL with a scheme other than ``file``)."""
    if not isinstance(location, str):
        return False
    match = _SCHEME.match(location)
    return match is not None and match.group(1).lower() != "file"


def check_spelling(location) -> None:
    """Refuse a path or URL that is not valid UTF-8 text (a byte such as ``\\xff`` in a file name):
    occgen records the paths it reads and writes in its manifests and locks, which are UTF-8 JSON."""
    text = os.fspath(location)
    if isinstance(text, str):
        try:
            text.encode("utf-8")
        except UnicodeEncodeError:
            shown = os.fsencode(text).decode("utf-8", "backslashreplace")
            raise InputError(f"{shown}: not valid UTF-8 text; occgen records every path in its manifests, as "
                             "UTF-8: rename it, or choose another") from None


def check_prefix(location) -> None:
    """Refuse an output that cannot be one: a path that is not UTF-8 text (:func:`check_spelling`),
    an output URL with a query or a fragment (``s3://b/out?versionId=1``, which a store would write
    as one odd key), or with an empty path segment (``s3://b/out//x``, whose objects a listing of
    ``s3://b/out/x`` does not see)."""
    check_spelling(location)
    if not is_url(location):
        return
    _, _, rest = location.partition("://")
    if "?" in rest or "#" in rest:
        raise InputError(f"{location}: an output URL is a plain prefix, without a query or a fragment "
                         "('?' or '#')")
    if "//" in rest.rstrip("/"):
        raise InputError(f"{location}: an output URL has no empty path segment ('//')")


def local_only(location, reason: str, error=InputError) -> None:
    """Refuse, before any work, a URL where only a local path will do: ``reason`` says why (what is
    read or written on a local disk only); ``error`` makes the exception from the message."""
    if is_url(location):
        raise error(f"{location} is a URL; {reason} (docs/pipeline.md#object-storage lists what takes URLs)")


def unless_url(location, check):
    """``check(location)`` for a local path; a URL as it is (its store checks it when reached)."""
    return location if is_url(location) else check(location)


def canonical(location) -> str:
    """One spelling of a location, as a config records it: a URL without its trailing slash; a path
    absolute, with ``~`` expanded and its symlinks resolved (a trailing slash, a relative path or a
    link is the same input)."""
    if is_url(location):
        return location.rstrip("/")
    return os.path.realpath(os.path.expanduser(location))


def spelled(location, resolve: bool = False) -> str:
    """A location as occgen records and shows it: a URL as given; a path normalised, and with
    ``resolve`` made absolute with its symlinks resolved."""
    if is_url(location):
        return location
    return os.path.realpath(location) if resolve else str(Path(location))


def local_path(location) -> Path:
    """The local path of a location that is not a URL (``file://`` stripped)."""
    text = os.fspath(location)
    if text.startswith("file://"):
        text = text[len("file://"):]
    return Path(text)


def join(location, name: str):
    """The location of ``name`` inside the folder ``location``: a URL string for a URL, a
    :class:`~pathlib.Path` for a local folder."""
    if is_url(location):
        return location.rstrip("/") + "/" + name
    return local_path(location) / name


def member_name(name: str) -> str:
    """A user's relative name of a member (a COCO ``file_name``) as a name inside a folder or
    prefix: backslashes read as slashes; ValueError when it is absolute or climbs out of it."""
    parts = name.replace("\\", "/").split("/")
    if name.startswith("/") or any(p in ("", ".", "..") for p in parts):
        raise ValueError(f"file name {name!r} escapes its folder")
    return "/".join(parts)


def split(location) -> tuple[str, str]:
    """A member's location as (its folder's location, its name)."""
    if is_url(location):
        head, _, name = location.rstrip("/").rpartition("/")
        return head, name
    path = local_path(location)
    return str(path.parent), path.name


def same_or_inside(a, b) -> str | None:
    """How location ``a`` stands to ``b``: ``"same"``, ``"inside"`` (a lies inside b),
    ``"contains"`` (a contains b), or None when they are apart.  A URL and a local path are
    always apart."""
    if is_url(a) != is_url(b):
        return None
    if is_url(a):
        x, y = _normal_url(a), _normal_url(b)
        if x == y:
            return "same"
        if x.startswith(y + "/"):
            return "inside"
        if y.startswith(x + "/"):
            return "contains"
        return None
    x, y = local_path(a).resolve(), local_path(b).resolve()
    if x == y:
        return "same"
    if y in x.parents:
        return "inside"
    if x in y.parents:
        return "contains"
    return None


def _normal_url(url: str) -> str:
    scheme, _, rest = url.partition("://")
    scheme = {"s3a": "s3", "gcs": "gs"}.get(scheme.lower(), scheme.lower())
    return scheme + "://" + re.sub("/+", "/", rest).strip("/")
