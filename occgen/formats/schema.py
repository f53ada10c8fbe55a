"""Table schemas: read ``schemas/<table>.json`` and build the Arrow schema and HF features from it.

Each schema file lists the columns of one table with a type name and a description.  The type
names are:

``string``, ``bool``, ``int32``, ``int64``, ``float16``, ``float32``, ``float64``
    plain scalars;
``list<int32>``, ``list<float16>``, ``list<float32>``, ``list<float64>``
    variable-length lists;
``image``
    a Hugging Face ``Image`` struct ``{bytes: binary, path: string}``;
``label``
    an ``int64`` class index, exposed to Hugging Face ``datasets`` as a ``ClassLabel`` whose names
    are the schema's ``label_names``.

Columns marked ``"nullable": true`` may hold nulls; all others never do.  A column marked
``"since": N`` was added in schema version N (a table that extends another moves its version with
it); :meth:`TableSchema.at` gives the schema an older folder was written with.  A column may
list ``"types"`` it can also be written as (the first is its ``"type"``); a run picks one with
:meth:`TableSchema.with_types` and records the choice in its manifest's config.  A table that
extends others may name the inherited columns its *slim* rows keep (``"slim_keeps"``); a folder
whose config says ``rows: slim`` holds those and the table's own (:meth:`TableSchema.slim`).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from functools import lru_cache

import pyarrow as pa

from .. import schemas
from ..sim import moves

_SCALARS = {
    "string": (pa.string(), "string"),
    "bool": (pa.bool_(), "bool"),
    "int32": (pa.int32(), "int32"),
    "int64": (pa.int64(), "int64"),
    "float16": (pa.float16(), "float16"),
    "float32": (pa.float32(), "float32"),
    "float64": (pa.float64(), "float64"),
}

IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


@dataclass(frozen=True)
class TableSchema:
    """One table's columns, as read from its schema file."""

    table: str
    version: int
    columns: tuple[dict, ...]
    label_names: tuple[str, ...] = ()
    #: columns of the extended tables that slim rows leave out (a join gives them back)
    slim_drops: tuple[str, ...] = ()

    @property
    def names(self) -> list[str]:
        return [c["name"] for c in self.columns]

    def at(self, version: int | None) -> "TableSchema":
        """This table's schema as it was at ``version`` (the columns added since left out)."""
        if version is None or version >= self.version:
            return self
        return TableSchema(self.table, version, tuple(c for c in self.columns if c.get("since", 1) <= version),
                           self.label_names, self.slim_drops)

    def slim(self) -> "TableSchema":
        """The columns of slim rows: this table's own and the extended tables' ``slim_keeps``."""
        return TableSchema(self.table, self.version, tuple(c for c in self.columns if c["name"] not in self.slim_drops),
                           self.label_names)

    def of_folder(self, manifest: dict) -> "TableSchema":
        """The schema the shards of a folder with ``manifest`` were written with: its version's,
        slim where its config says ``rows: slim``."""
        version = manifest.get("schema_version")
        out = self.at(version if isinstance(version, int) else None)
        config = manifest.get("config")
        if not isinstance(config, dict):
            return out
        if out.label_names and isinstance(config.get("moves"), str):
            out = out.with_labels(moves.move_set(config["moves"]).names)
        return out.slim() if config.get("rows") == "slim" else out

    def with_labels(self, names: tuple[str, ...] | None) -> "TableSchema":
        """This schema with the ClassLabel names ``names`` (a folder's move set,
        :mod:`occgen.sim.moves`); None keeps the schema file's."""
        if names is None or tuple(names) == self.label_names:
            return self
        return dataclasses.replace(self, label_names=tuple(names))

    def with_types(self, types: dict[str, str] | None) -> "TableSchema":
        """This schema with the columns of ``types`` written as the type it names, one of the
        column's ``"types"``."""
        if not types:
            return self
        columns = []
        for c in self.columns:
            if c["name"] in types:
                if types[c["name"]] not in c.get("types", [c["type"]]):
                    raise ValueError(f"column {c['name']!r} of {self.table!r} cannot be {types[c['name']]}")
                c = dict(c, type=types[c["name"]])
            columns.append(c)
        return TableSchema(self.table, self.version, tuple(columns), self.label_names, self.slim_drops)

    def column(self, name: str) -> dict:
        for c in self.columns:
            if c["name"] == name:
                return c
        raise KeyError(f"table {self.table!r} has no column {name!r}")

    def arrow_schema(self) -> pa.Schema:
        # Every Arrow field is nullable, as Hugging Face datasets expects; the writer enforces
        # the schema's "nullable": false itself.
        fields = [pa.field(c["name"], _arrow_type(c["type"])) for c in self.columns]
        features = {c["name"]: self._hf_feature(c["type"]) for c in self.columns}
        meta = {
            b"huggingface": json.dumps({"info": {"features": features}}).encode(),
            b"occgen": json.dumps({"table": self.table, "schema_version": self.version}).encode(),
        }
        return pa.schema(fields, metadata=meta)

    def _hf_feature(self, type_name: str) -> dict:
        if type_name == "image":
            return {"_type": "Image"}
        if type_name == "label":
            return {"names": list(self.label_names), "_type": "ClassLabel"}
        if type_name.startswith("list<"):
            inner = type_name[5:-1]
            return {"feature": {"dtype": _SCALARS[inner][1], "_type": "Value"}, "_type": "List"}
        return {"dtype": _SCALARS[type_name][1], "_type": "Value"}

    def required(self) -> list[str]:
        """Columns that must never hold nulls."""
        return [c["name"] for c in self.columns if not c.get("nullable")]

    def mismatch(self, schema: pa.Schema) -> str | None:
        """Why ``schema`` (read from a shard) differs from this table's schema, or None."""
        if schema.names != self.names:
            return f"columns {schema.names} != expected {self.names}"
        for a, c in zip(schema, self.columns):
            allowed = [_arrow_type(t) for t in c.get("types", [c["type"]])]
            if not any(a.type.equals(t) for t in allowed):
                return f"column {a.name!r} has type {a.type}, expected {' or '.join(map(str, allowed))}"
        return None


def _arrow_type(type_name: str) -> pa.DataType:
    if type_name == "image":
        return IMAGE_TYPE
    if type_name == "label":
        return pa.int64()
    if type_name.startswith("list<") and type_name.endswith(">"):
        return pa.list_(_SCALARS[type_name[5:-1]][0])
    try:
        return _SCALARS[type_name][0]
    except KeyError:
        raise ValueError(f"unknown column type {type_name!r}") from None


def schema_text(name: str) -> str:
    """The raw text of ``occgen/schemas/<name>.json``."""
    return schemas.text(name)


@lru_cache(maxsize=None)
def load(table: str) -> TableSchema:
    """The schema of ``table`` (``objects``, ``scenes``, ``pairs``, ...)."""
    data = json.loads(schema_text(table))
    columns = list(data["columns"])
    label_names = tuple(data.get("label_names", ()))
    inherited: list[str] = []
    for extra in data.get("extends", []):
        base = load(extra)
        columns = list(base.columns) + columns
        inherited += base.names
        label_names = label_names or base.label_names
    keeps = data.get("slim_keeps")
    if keeps is not None and set(keeps) - set(inherited):
        raise ValueError(f"schema {table!r}: slim_keeps names columns it does not inherit")
    slim_drops = tuple(n for n in inherited if n not in keeps) if keeps is not None else ()
    names = [c["name"] for c in columns]
    if len(set(names)) != len(names):
        raise ValueError(f"schema {table!r} repeats a column name")
    for c in columns:
        for t in [c["type"], *c.get("types", [])]:
            _arrow_type(t)
        if "types" in c and c["types"][0] != c["type"]:
            raise ValueError(f"schema {table!r}: column {c['name']!r} must list its type first in types")
    return TableSchema(table=data["table"], version=int(data["version"]), columns=tuple(columns),
                       label_names=label_names, slim_drops=slim_drops)
