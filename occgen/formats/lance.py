"""Lance datasets, the columnar format for random access to images in training
(``occgen export --format lance``, the ``lance`` extra: ``pip install 'occgen[lance]'``).

The output folder *is* the Lance dataset: ``lance.dataset(OUT)`` opens it (and
``lance.torch.data.LanceDataset`` streams it to PyTorch), with ``_export.json`` beside Lance's own
folders.  Every column keeps its Parquet type: an image column is the same struct of ``bytes``
(the stored JPEG or PNG, as it is) and ``path``, lists and numbers as they are.  A joined pairs
folder holds each pair's scene columns too.  Each data file holds at most ``samples_per_shard``
rows.

The dataset is written by Lance into a local staging folder (a hidden folder inside the output,
or ``$OCCGEN_STAGING_DIR`` for a bucket), then each of its files is committed through occgen's
storage (renamed, or uploaded whole): the data files first, then the transaction, then the
version manifest that makes the rows visible, and ``_export.json`` last.  An export of the same
folder holds the same rows in the same order; Lance names its data files and stamps its version
with a time of its own, so two exports differ in those bytes.
"""

from __future__ import annotations

import itertools
import re
import shutil

import pyarrow as pa

SUMMARY = "a Lance dataset, columnar with random access (the lance extra)"

#: what Lance writes for a new dataset, by folder: data files, the transaction, the version
_OWN = re.compile(r"(data/[A-Za-z0-9_-]+\.lance|_transactions/[A-Za-z0-9_-]+\.txn|"
                  r"_versions/([0-9]+\.manifest|latest_version_hint\.json))")
#: the order files are committed in: the version (what makes the rows visible) after the rest
_ORDER = ("data/", "_transactions/", "_versions/")


def owns(name: str) -> bool:
    return bool(_OWN.fullmatch(name))


def library():
    try:
        import lance
    except ImportError:
        raise ImportError("export --format lance needs the pylance library: pip install 'occgen[lance]'") from None
    return lance


def write(parts, target, options) -> dict:
    """Write the rows of ``parts`` as a Lance dataset whose files are committed into ``target``."""
    lance = library()
    parts = iter(parts)
    first = next(parts)  # the export gives at least one part, empty for an empty folder: its schema
    counted = [0]

    def batches():
        for part in itertools.chain([first], parts):
            counted[0] += part.num_rows
            yield from part.to_batches()

    staging = target.staging_folder("lance")
    try:
        reader = pa.RecordBatchReader.from_batches(first.schema, batches())
        lance.write_dataset(reader, str(staging), mode="create", max_rows_per_file=options.samples_per_shard)
        files = sorted((p.relative_to(staging).as_posix() for p in staging.rglob("*") if p.is_file()),
                       key=lambda n: (_rank(n), n))
        unknown = [n for n in files if not owns(n)]
        if unknown:
            raise ValueError(f"Lance wrote files occgen does not know ({', '.join(unknown[:3])}); "
                             "this version of pylance is not one occgen was tested with")
        sizes = {n: (staging / n).stat().st_size for n in files}
        for name in files:
            target.commit(staging / name, name)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return {"samples": counted[0], "rows_per_file": options.samples_per_shard, "files": files,
            "bytes": sum(sizes.values())}


def _rank(name: str) -> int:
    for k, prefix in enumerate(_ORDER):
        if name.startswith(prefix):
            return k + (1 if name.endswith("latest_version_hint.json") else 0)
    return len(_ORDER)
