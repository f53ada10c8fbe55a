"""Formats: where each on-disk format occgen reads or writes lives, one module each.

* :mod:`.manifest`: ``_manifest.json``, what every output folder says of itself.
* :mod:`.parquet`: the Parquet shards of every stage (writer, readers, :func:`verify`).
* :mod:`.exports`: the formats ``occgen export`` writes (WebDataset, Lance, and any a plug-in
  registers), each a module with a writer; ``occgen export --format`` takes its choices from
  :data:`.exports.FORMATS`.

* :mod:`.inputs`: an occgen folder read as a stage's input (``open_input``,
  ``folder_fingerprint``, ``input_shards``).

The names of the shard folders' API are here too: ``formats.read_table(folder)``.
"""

from .inputs import folder_fingerprint, input_shards, open_input
from .manifest import (
                       LEGACY_MANIFEST,
                       MANIFEST,
                       MAX_SHARDS,
                       SHARD_NAME,
                       SHARD_PATTERN,
                       add_counters,
                       entry_problem,
                       read_manifest,
                       shard_entries,
                       shard_name,
                       table_schema,
)
from .parquet import (
                       PART_ROWS,
                       ShardWriter,
                       column_compression,
                       iter_rows,
                       open_shard,
                       read_table,
                       shard_errors,
                       shard_metadata,
                       shard_paths,
                       verify,
                       write_shard,
)

__all__ = ["add_counters", "column_compression", "entry_problem", "folder_fingerprint", "input_shards", "iter_rows",
           "LEGACY_MANIFEST", "MANIFEST", "MAX_SHARDS", "open_input", "open_shard", "PART_ROWS", "read_manifest",
           "read_table", "shard_entries", "shard_errors", "shard_metadata", "SHARD_NAME", "shard_name",
           "shard_paths", "SHARD_PATTERN", "ShardWriter", "table_schema", "verify", "write_shard"]
