"""Describe an output folder: what ``occgen inspect`` shows."""

from __future__ import annotations

import json
import os
import re

from .. import formats, storage
from ..core.errors import InputError
from . import schema as schemas


def _short(value):
    if isinstance(value, dict) and "bytes" in value:
        data = value.get("bytes") or b""
        return f"<image {len(data)} bytes>"
    if isinstance(value, (bytes, bytearray)):
        return f"<{len(value)} bytes>"
    if isinstance(value, float):
        return round(value, 4)
    if isinstance(value, list) and len(value) > 8:
        return f"<list of {len(value)}>"
    return value


def describe(folder: str, n_rows: int = 3, verify: bool = False) -> dict:
    if not isinstance(folder, (str, os.PathLike)) or not os.fspath(folder).strip():
        raise InputError(f"describe takes an output folder's path or URL, not {folder!r}")
    if isinstance(n_rows, bool) or not isinstance(n_rows, int) or not 0 <= n_rows <= 1000:
        raise InputError(f"describe shows 0 to 1000 rows, not {n_rows!r}")
    manifest = formats.read_manifest(folder)
    try:
        columns = [{"name": c["name"], "type": c["type"], "description": c.get("description", "")}
                   for c in schemas.load(manifest["table"]).columns]
    except (OSError, ValueError, KeyError):
        columns = []
    samples = []
    try:
        for entry in formats.shard_entries(folder)[:1]:
            table = formats.open_shard(entry["path"]).read_row_group(0) if n_rows else None
            if table is not None:
                for row in table.slice(0, n_rows).to_pylist():
                    samples.append({k: _short(v) for k, v in row.items()})
    except Exception:  # noqa: BLE001 - a damaged folder still gets described; --verify says what is wrong
        samples = []
    return {
        "path": storage.spelled(folder),
        "table": manifest["table"],
        "schema_version": manifest.get("schema_version"),
        "command": manifest.get("command"),
        "config": manifest.get("config"),
        "rows": manifest.get("rows", 0),
        "bytes": manifest.get("bytes", 0),
        "shards": len(manifest.get("shards", [])),
        "num_shards": manifest.get("num_shards"),
        "complete": manifest.get("complete", False),
        "columns": columns,
        "counters": manifest.get("counters", {}),
        "sample_rows": samples,
        "problems": formats.verify(folder) if verify else None,
    }


def describe_records(folder: str, records: dict[str, tuple[str, tuple[str, ...]]]) -> dict:
    """A folder of files rather than shards (a report, checkpoints, an export, a repository): the
    records it holds of the commands that write them.  ``records`` maps each record's name to the
    command that writes it and the names of its other files (the stages' declarations); a JSON
    record, or a checkpoint's ``.metrics.json``, is summed up by its plain fields."""
    target = storage.folder(folder)
    found = []
    for name, (command, beside) in records.items():
        if target.entry(name) is None:
            continue
        data = target.read(name, "manifest" if name.endswith((".json", ".md")) else "checkpoint")
        entry = {"file": name, "command": command, "bytes": len(data), "fields": {}}
        plain = [re.sub(r"\\(.)", r"\1", b) for b in beside]  # the sidecars' patterns, where they are names
        for source in [name] + [b for b in plain if b.endswith(".json") and re.escape(b) in beside]:
            if source.endswith(".json") and (source == name or target.entry(source) is not None):
                try:
                    fields = json.loads(data if source == name else target.read(source, "manifest"))
                except ValueError:
                    continue
                if isinstance(fields, dict):
                    entry["fields"].update({k: _short(v) for k, v in fields.items()
                                            if isinstance(v, (str, int, float, bool)) or v is None})
        found.append(entry)
    if not found:
        known = ", ".join(sorted(records))
        raise storage.NotReadable(f"{storage.spelled(folder)} holds no _manifest.json and none of {known}: "
                                  "not an occgen output folder")
    return {"path": storage.spelled(folder), "records": found}


def records_text(info: dict) -> str:
    """What :func:`describe_records` gives, as ``occgen inspect`` prints it."""
    lines = []
    for entry in info["records"]:
        lines.append(f"{info['path']}: {entry['file']} ({entry['bytes']:,} bytes), made by occgen {entry['command']}")
        for key, value in entry["fields"].items():
            lines.append(f"  {key}: {value}")
    return "\n".join(lines)


def as_text(info: dict) -> str:
    """What :func:`describe` gives, as ``occgen inspect`` prints it."""
    if "records" in info:
        return records_text(info)
    lines = [f"{info['path']}: table {info['table']} (schema v{info['schema_version']}), "
             f"{info['rows']} rows in {info['shards']} of {info['num_shards']} shards, "
             f"{info['bytes'] / 1e6:.2f} MB, {'complete' if info['complete'] else 'INCOMPLETE'}",
             f"made by: {info['command']}", "", "columns:"]
    for col in info["columns"]:
        lines.append(f"  {col['name']:<20} {col['type']:<16} {col['description']}")
    lines += ["", "counters:"]
    lines += ["  " + line for line in json.dumps(info["counters"], indent=2).splitlines()]
    lines += ["", "sample rows:"]
    for row in info["sample_rows"]:
        lines.append("  " + ", ".join(f"{k}={v}" for k, v in row.items()))
    if info.get("problems") is not None:
        lines.append("")
        if info["problems"]:
            lines.append(f"verify: {len(info['problems'])} problem(s)")
            lines += ["  " + p for p in info["problems"]]
        else:
            lines.append("verify: every shard matches the manifest")
    return "\n".join(lines)
