"""click options generated from the library's config fields (``occgen.core.config.setting``).

A config field becomes ``--field-name`` (or the ``option`` its metadata names), with the field's
help, default and bounds.  The CLI only turns text into Python values (``a:b`` into a pair, a file
into a list of names); the config checks every value itself, so a bad value gets the same message
here as in Python, with the field called by its option.
"""

from __future__ import annotations

import dataclasses
from dataclasses import MISSING

import click

from occgen import storage
from occgen.core import userfiles
from occgen.core.config import bounds_text, settings
from occgen.core.errors import ConfigError, InputError

#: option names that stand for a config field everywhere, filled as options are generated
FLAGS: dict[str, str] = {}



class LocalPath(click.Path):
    """A local path; a URL is refused in one line (the command does not write object storage)."""

    def convert(self, value, param, ctx):
        try:
            storage.local_only(value, "this command reads and writes local paths only")
        except InputError as e:
            self.fail(str(e), param, ctx)
        return super().convert(value, param, ctx)


class Location(click.ParamType):
    """A local path (checked as ``click.Path`` checks it) or an object-store URL (``s3://bucket/prefix``,
    ``gs://...``: passed on as it is, and checked when the store is reached)."""

    name = "path"

    def __init__(self, **path_checks):
        self.path = click.Path(**path_checks)

    def convert(self, value, param, ctx):
        return storage.unless_url(value, lambda path: self.path.convert(path, param, ctx))


def flag(field: dataclasses.Field) -> str:
    return field.metadata["option"] or "--" + field.name.replace("_", "-")


def _shown(default, kind: str):
    if kind == "range":
        return f"{default[0]:g}:{default[1]:g}"
    if kind == "floats":
        return ",".join(f"{v:g}" for v in default)
    if kind == "counts":
        return str(default[0]) if default[0] == default[1] else f"{default[0]}-{default[1]}"
    return default


def _help(field: dataclasses.Field) -> str:
    meta = field.metadata
    text = meta["help"]
    extra = []
    if meta["choices"]:
        extra.append("one of " + ", ".join(meta["choices"]))
    if meta["kind"] in ("int", "float", "range", "counts", "floats") and bounds_text(meta):
        extra.append(("each " if meta["kind"] in ("range", "counts", "floats") else "") + bounds_text(meta))
    return text + (f" [{'; '.join(extra)}]" if extra else "")


def _range_text(ctx, param, value):
    """'a:b' as a pair of numbers; text that is not one goes to the config as it is, to be refused."""
    if value is None or isinstance(value, tuple):
        return value
    parts = value.split(":")
    try:
        return tuple(float(v) for v in parts) if len(parts) == 2 else value
    except ValueError:
        return value


def counts_text(ctx, param, value):
    """'N' or 'A-B' as a pair of whole numbers; other text goes to the config, to be refused."""
    if value is None or isinstance(value, tuple):
        return value
    parts = value.split("-")
    try:
        numbers = tuple(int(v) for v in parts)
    except ValueError:
        return value
    return (numbers[0], numbers[0]) if len(numbers) == 1 else numbers if len(numbers) == 2 else value


def _floats_text(ctx, param, value):
    if value is None or isinstance(value, tuple):
        return value
    try:
        return tuple(float(v) for v in value.split(","))
    except ValueError:
        return value


def read_names(path) -> tuple[str, ...] | None:
    """The names of a text file, one per line (blank lines skipped)."""
    if path is None:
        return None
    try:
        return tuple(line.strip() for line in userfiles.read_lines(path) if line.strip())
    except InputError as e:
        raise click.BadParameter(str(e)) from None


def _names_file(ctx, param, value):
    return read_names(value)


def _option(field: dataclasses.Field, required: bool | None, input_path: bool):
    meta, kind = field.metadata, field.metadata["kind"]
    default = field.default if field.default is not MISSING else None
    is_required = required if required is not None else (field.default is MISSING and
                                                         field.default_factory is MISSING)
    names = [flag(field)] + list(meta.get("aliases") or ())
    FLAGS[field.name] = names[0]
    common = dict(help=_help(field), required=is_required)
    if meta["metavar"]:
        common["metavar"] = meta["metavar"]
    if kind == "bool":
        if default:
            no = "--no-" + names[0][2:]
            return click.option(f"{names[0]}/{no}", field.name, default=True, show_default=True, **common)
        return click.option(names[0], field.name, is_flag=True, default=False, **common)
    if default is not None and not is_required:
        common.update(default=_shown(default, kind), show_default=True)
    if kind == "int":
        return click.option(*names, field.name, type=int, **common)
    if kind == "float":
        return click.option(*names, field.name, type=float, **common)
    if kind == "range":
        common.setdefault("metavar", "A:B")
        return click.option(*names, field.name, callback=_range_text, **common)
    if kind == "counts":
        common.setdefault("metavar", "N|A-B")
        return click.option(*names, field.name, callback=counts_text, **common)
    if kind == "floats":
        common.setdefault("metavar", "X,Y,...")
        return click.option(*names, field.name, callback=_floats_text, **common)
    if kind == "names":
        if meta["metavar"] == "FILE":
            common.pop("default", None), common.pop("show_default", None)
            return click.option(*names, field.name, type=click.Path(exists=True, dir_okay=False),
                                callback=_names_file, **common)
        common.pop("default", None), common.pop("show_default", None)
        return click.option(*names, field.name, multiple=True, **common)
    if kind == "path":
        return click.option(*names, field.name, type=Location(exists=input_path), **common)
    if meta["choices"] and "metavar" not in common:
        common["metavar"] = "[" + "|".join(meta["choices"]) + "]"
    return click.option(*names, field.name, **common)


def config_options(*classes, skip: tuple[str, ...] = (), required: dict[str, bool] | None = None):
    """Add an option for every CLI field of the config ``classes`` (in field order)."""
    required = required or {}

    def decorate(fn):
        fields = [f for cls in classes for f in settings(cls) if f.metadata["cli"] and f.name not in skip]
        for f in reversed(fields):
            fn = _option(f, required.get(f.name), input_path=True)(fn)
        return fn

    return decorate


def build(cls, values: dict, **fixed):
    """Make a ``cls`` from the command's ``values`` (popping the ones that are its fields) and
    ``fixed``; a :class:`ConfigError` propagates, for :func:`error_line` to show."""
    names = {f.name for f in settings(cls) if f.metadata["cli"]}
    defaults = {f.name: f.default for f in settings(cls)}
    kwargs = {k: values.pop(k) for k in list(values) if k in names}
    kwargs = {k: v for k, v in kwargs.items() if v is not None or defaults[k] is None}  # None: not given
    kwargs.update(fixed)
    return cls(**kwargs)


def error_line(error: ConfigError) -> str:
    """The config error's line with the field called by its option."""
    return error.message(FLAGS.get(error.field, error.field))
