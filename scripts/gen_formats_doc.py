"""Write docs/formats.md from the table schemas in occgen/schemas/.  Run: python scripts/gen_formats_doc.py"""

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the package's own tables: the moves, the report's columns

HEADER = """# Formats

Generated from the files in `occgen/schemas/` by `scripts/gen_formats_doc.py`; those files are the source of
truth (the shard writer builds its Arrow schema from them and `occgen inspect --verify` checks shards
against them).

Every output folder holds `part-NNNNN.parquet` shards and a `_manifest.json` (folders written
before occgen 0.2 call it `manifest.json`; they are still read, and renamed when a run resumes
them). Every side file starts with `_` or `.` (the manifest, the lock `.occgen.lock`, the dataset card
`_README.md` and `.huggingface.yaml`, temporary files while a shard is written), so pyarrow,
pandas, Spark and Hugging Face `datasets` open a folder as it is; polars and duckdb take the glob `DIR/*.parquet`. Columns are compressed
with zstd, except image bytes that are already JPEG or deflated PNG. compose and render write
each shard as row groups of 64 samples (a sample's pair rows stay in one row group); extract and
embed write row groups of up to 1,024 rows. Image columns are
Hugging Face `Image` structs `struct<bytes: binary, path: string>`; the features are stored in the
Parquet schema metadata under the key `huggingface`, so
`datasets.load_dataset("parquet", data_files="DIR/*.parquet")` returns decoded PIL images (RGBA stays
RGBA) and `label` columns as `ClassLabel`. With pyarrow, `pq.read_table(...)` gives the raw bytes.

## _manifest.json

| key | meaning |
|---|---|
| `table`, `schema_version` | which table the shards hold, and the version of its schema file |
| `occgen_version` | the package version that wrote the folder |
| `command` | the command line that made it |
| `config` | every setting that affects the output; a run with another config is refused unless `--overwrite` |
| `config.scene` (pairs, features) | the scene spec, as the scenes folder's config records it and carried on unchanged: the occluders' settings (`gain`, `scale`, `across`, `soften`, `tolerance`, `max_rescales`, `max_redraws`, `occlusion`), the measure (`occlusion_of`), the move set (`moves`) and the occluders per scene (`occluders`); folders made before it lack it, and their scenes folder's config says the same |
| `seed` | the seed of stages that draw random numbers |
| `num_shards`, `complete` | how many shards the run has, and whether all are written |
| `rows`, `bytes` | totals over the finished shards |
| `counters` | the stage's counters, summed over the shards (what was read, kept, dropped and why) |
| `shards` | one entry per finished shard: `index`, `file`, `rows`, `bytes`, `sha256`, `counters` |
"""  # noqa: E501 - a row of a Markdown table is one line


def table_doc(spec: dict) -> str:
    lines = [f"## `{spec['table']}` (schema version {spec['version']})", "", spec.get("description", ""), ""]
    if spec.get("extends") and spec.get("slim_keeps"):
        keeps = ", ".join(f"`{k}`" for k in spec["slim_keeps"])
        lines += [f"Slim rows (the default) have these columns of {', '.join('`%s`' % e for e in spec['extends'])}: "
                  f"{keeps}; full rows have every column of it. Then:", ""]
    elif spec.get("extends"):
        lines += [f"Has every column of {', '.join('`%s`' % e for e in spec['extends'])}, then:", ""]
    if spec.get("label_names"):
        names = ", ".join(f"{i} `{n}`" for i, n in enumerate(spec["label_names"]))
        lines += [f"Label names: {names}.", ""]
    lines += ["| column | type | meaning |", "|---|---|---|"]
    for c in spec["columns"]:
        t = c["type"] + (" (png)" if c.get("format") == "png" else " (jpeg)" if c.get("format") == "jpeg" else "")
        t += ", nullable" if c.get("nullable") else ""
        lines.append(f"| `{c['name']}` | {t} | {c.get('description', '')} |")
    return "\n".join(lines) + "\n"


def render() -> str:
    order = ["objects", "scenes", "pairs", "features"]
    specs = {p.stem: json.loads(p.read_text()) for p in sorted((ROOT / "occgen" / "schemas").glob("*.json"))
             if "columns" in json.loads(p.read_text())}
    names = [n for n in order if n in specs] + sorted(set(specs) - set(order))
    return (HEADER + "\n" + moves_doc() + "\n" + "\n".join(table_doc(specs[n]) for n in names) + "\n"
            + pairs_report_doc())


def moves_doc() -> str:
    """The move sets, from the table every stage takes them from (occgen.sim.moves)."""
    from occgen.sim import moves

    lines = ["## Moves", "",
             "A folder's `config.moves` names its move set (`compose --moves`; a folder without it is `axis`); "
             "every later stage, model and evaluation follows it. A label is a move's id; the `label` and "
             "`trial_direction` columns are `ClassLabel`s named after the folder's set, and `needed_distances` "
             "holds one entry per move but none, in label order. An axis label means the same in both sets.", "",
             "| label | move | camera vector (dx, dy) | clears an occluder from | mirror image | sets |",
             "|---|---|---|---|---|---|"]
    for m in moves.ALL.moves:
        sets = ", ".join(name for name, s in moves.MOVE_SETS.items() if m in s.moves)
        lines.append(f"| {m.label} | `{m.name}` | ({m.vector[0]:.4g}, {m.vector[1]:.4g}) | {m.side or '-'} | "
                     f"`{m.mirror}` | {sets} |")
    return "\n".join(lines) + "\n"


def pairs_report_doc() -> str:
    """report/pairs.parquet, from the column list the evaluation writes it by."""
    from occgen.evaluation.report import PAIR_COLUMNS

    lines = ["## `pairs.parquet` of an evaluation report", "",
             "`occgen eval` writes one row per pair of the protocol (see [eval](eval.md#outputs)), so that any "
             "figure of `report.json` can be recomputed: a method's accuracy is the mean over the folds of the "
             "mean of its `_correct` column in each fold, and McNemar's test between two methods rests on the "
             "pairs where exactly one of their `_correct` columns is true. One plain Parquet file (zstd), no "
             "manifest; `pd.read_parquet`, `pq.read_table` and `datasets.load_dataset(\"parquet\", ...)` open it.",
             "", "| column | type | meaning |", "|---|---|---|"]
    lines += [f"| `{name}` | {kind} | {meaning} |" for name, kind, meaning in PAIR_COLUMNS]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    (ROOT / "docs" / "formats.md").write_text(render())
    print("wrote docs/formats.md")
