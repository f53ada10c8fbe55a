"""The dataset card of an output folder: what made it, from what, and how to read it.

A finished run writes two files beside its shards, just before its final manifest:

* ``.huggingface.yaml``: the YAML that Hugging Face ``datasets`` reads from a folder (the same
  keys as a card's header): ``configs`` with the shards as ``data_files`` (named after the table,
  so ``load_dataset(DIR)`` shows it took them), ``dataset_info.features`` from the table's schema,
  and a place for the license, which is the user's to fill in;
* ``_README.md``: the card itself: that YAML as its header, then the command and config that made
  the folder, its inputs and their fingerprints, its counters, the schema version and its columns.

The card is not named ``README.md`` inside the folder: pyarrow, pandas and Spark open a folder as
a dataset by reading every file whose name does not start with ``_`` or ``.``, and a
``README.md`` among the shards stops them ("Could not open Parquet input source").  To publish the
folder on the Hugging Face Hub, upload ``_README.md`` as the repository's ``README.md``.
"""

from __future__ import annotations

import json
import re

from .. import __version__
from . import schema as schemas

CARD = "_README.md"
HF_YAML = ".huggingface.yaml"
NAMES = (CARD, HF_YAML)

#: what the Hub files the data under: the APDC is an image classifier (the direction of the move)
TASK_CATEGORIES = ("image-classification",)
TAGS = ("occgen", "face-recognition", "occlusion", "active-perception")
#: the terms of the objects' source, which bind every table made from it
COCO_TERMS = ("COCO: annotations CC BY 4.0 (cocodataset.org/#termsofuse); each photo under its own "
              "Flickr licence, listed in the annotation file")

_INPUT_KEYS = ("inputs", "objects_sha256", "scenes_sha256", "features_sha256", "data_sha256", "apdc_sha256",
               "annotations_sha256", "images_files", "faces_files", "faces_count", "faces_format")


def _yaml_feature(name: str, feature: dict) -> dict:
    """One column as ``dataset_info.features`` lists it in a card."""
    kind = feature["_type"]
    if kind == "Image":
        return {"name": name, "dtype": "image"}
    if kind == "ClassLabel":
        return {"name": name, "dtype": {"class_label": {"names": {str(i): n for i, n in enumerate(feature["names"])}}}}
    if kind == "List":
        return {"name": name, "sequence": feature["feature"]["dtype"]}
    return {"name": name, "dtype": feature["dtype"]}


def header(manifest: dict) -> dict:
    """The card's YAML keys for the folder of ``manifest``."""
    table = manifest["table"]
    tschema = schemas.load(table).of_folder(manifest)
    features = json.loads(tschema.arrow_schema().metadata[b"huggingface"])["info"]["features"]
    return {
        "license": "other",
        "license_name": "occgen-derived",
        "task_categories": list(TASK_CATEGORIES),
        "size_categories": [size_category(int(manifest.get("rows") or 0))],
        "pretty_name": f"occgen {table}",
        "tags": list(TAGS),
        "configs": [{"config_name": table, "default": True,
                     "data_files": [{"split": "train", "path": "part-*.parquet"}]}],
        "dataset_info": {"config_name": table,
                         "features": [_yaml_feature(n, f) for n, f in features.items()],
                         "splits": [{"name": "train", "num_examples": manifest["rows"],
                                     "num_bytes": manifest["bytes"]}]},
    }


def size_category(rows: int) -> str:
    """The Hub's ``size_categories`` value for a table of ``rows`` rows."""
    bounds = [(1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"), (1_000_000, "100K<n<1M"),
              (10_000_000, "1M<n<10M"), (100_000_000, "10M<n<100M"), (1_000_000_000, "100M<n<1B")]
    return next((name for bound, name in bounds if rows < bound), "n>1B")


def yaml_lines(value, indent: int = 0) -> list[str]:
    """``value`` (dicts, lists, strings, numbers, booleans) as block YAML lines; strings are
    JSON-quoted, which YAML reads as they are."""
    pad = " " * indent
    lines = []
    if isinstance(value, dict):
        for key, item in value.items():
            key = str(key) if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", str(key)) else json.dumps(str(key))
            if isinstance(item, (dict, list)) and item:
                lines.append(f"{pad}{key}:")
                lines += yaml_lines(item, indent + 2)
            else:
                lines.append(f"{pad}{key}: {json.dumps(item)}")
    elif isinstance(value, list):
        for item in value:
            inner = yaml_lines(item, indent + 2)
            lines.append(f"{pad}- {inner[0].lstrip()}" if inner else f"{pad}- {json.dumps(item)}")
            lines += inner[1:]
    else:
        lines.append(pad + json.dumps(value))
    return lines


LICENSE_NOTE = ("# license: other: the terms of the inputs bind this data (COCO: annotations CC BY 4.0, photos "
                "their Flickr licences; faces: their source's terms); occgen hub --license sets another id")


def yaml_text(manifest: dict) -> str:
    return "\n".join(yaml_lines(header(manifest))) + "\n" + LICENSE_NOTE + "\n"


def fenced(text: str, info: str = "") -> list[str]:
    """``text`` as a fenced code block whose fence is longer than any run of backticks in it, so
    that nothing in the text (a path holding a newline and a fence, say) can close the block and
    be read as markdown or HTML."""
    runs = [len(r) for r in re.findall(r"`+", text)]
    fence = "`" * max(3, max(runs, default=0) + 1)
    return [fence + info, text, fence]


def card_text(manifest: dict) -> str:
    """The card, ``_README.md``, for the finished folder of ``manifest``."""
    table, config = manifest["table"], manifest.get("config") or {}
    tschema = schemas.load(table).of_folder(manifest)
    inputs = {k: config[k] for k in _INPUT_KEYS if k in config and config[k] not in ("", None, {})}
    lines = ["---", yaml_text(manifest).rstrip("\n"), "---", "",
             f"# occgen {table}", "",
             f"{manifest['rows']:,} rows in {manifest['num_shards']} Parquet shards ({manifest['bytes']:,} bytes), made "
             f"by occgen {manifest.get('occgen_version', __version__)}. Table `{table}`, schema version "
             f"{manifest.get('schema_version')}: its columns are described in occgen's `docs/formats.md` "
             f"(section `{table}`) and below. `_manifest.json` lists every shard with its rows, bytes and sha256.",
             "", "## Made by", "", *fenced(str(manifest.get("command") or "")), "",
             "## Inputs and their fingerprints", ""]
    if inputs:
        lines += fenced(json.dumps(inputs, indent=2, sort_keys=True), "json")
    else:
        lines.append("None recorded.")
    lines += ["", "## Counters", "", *fenced(json.dumps(manifest.get("counters") or {}, indent=2), "json"), "",
              "## Columns", "", "| column | type | meaning |", "|---|---|---|"]
    for c in tschema.columns:
        lines.append(f"| `{c['name']}` | {c['type']} | {c.get('description', '').replace('|', '/')} |")
    lines += ["", "## Config", "", *fenced(json.dumps(config, indent=2, sort_keys=True), "json"), "",
              "## Reading it", "",
              "`pyarrow.parquet.read_table(DIR)`, `pandas.read_parquet(DIR)`, `datasets.load_dataset(DIR)` "
              "(which reads `.huggingface.yaml`), `occgen.ShardDataset(DIR)`.", "",
              "## License", "",
              "`other`: this data is derived from its inputs, and their terms apply:", "",
              f"- {COCO_TERMS};",
              "- faces: the terms of the face photos' source.", "",
              "`occgen hub` lays a pipeline's tables out as one Hub repository, with the licence id and the faces' "
              "terms you give it.", ""]
    return "\n".join(lines)


def files(manifest: dict) -> dict[str, bytes]:
    """The card's files for the finished folder of ``manifest``, by name."""
    return {HF_YAML: yaml_text(manifest).encode(), CARD: card_text(manifest).encode()}
