"""``occgen hub``: a pipeline's tables laid out as one Hugging Face dataset repository.

Each table given (objects, scenes, pairs, features) becomes a config of the repository, so that
``datasets.load_dataset(REPO, "pairs")`` loads it, with a ``train`` and a ``validation`` split.
The validation split holds out whole identities, drawn as ``occgen train`` draws them
(:func:`occgen.core.splits.held_out`, the same fraction and seed give the same people): a
person is in the validation split of every table or of none.  Objects, which have no identity,
keep COCO's own split (``split``: train or val).

The repository::

    REPO/README.md                 the card: license, task categories, size category, one config a table
    REPO/pairs/train-00000.parquet
    REPO/pairs/validation-00000.parquet
    REPO/scenes/...

Each file holds at most ``samples_per_file`` rows, with the table's schema (and its Hugging Face
features) as the stage wrote it.  The files are written through the output shell like an export's
(each committed whole, renamed or uploaded); ``README.md`` is written last, so a repository
without it is incomplete, and is replaced by the next run.  Upload the folder as it is
(``huggingface-cli upload``, or ``HfApi().upload_folder``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .. import formats, storage
from ..core import splits as identity_splits
from ..core.config import SHARD_SAMPLES_MAX, Config, seed_setting, setting
from ..core.errors import InputError
from ..core.progress import Progress, plan
from ..formats import card, folder_fingerprint, open_input
from ..runtime.output import check_apart, committed_files
from ..runtime.stage import Stage

README = "README.md"
TABLES = ("objects", "scenes", "pairs", "features")
SPLITS = ("train", "validation")
#: a file of the repository: TABLE/SPLIT-NNNNN.parquet
_FILE = re.compile(rf"({'|'.join(TABLES)})/({'|'.join(SPLITS)})-[0-9]{{5}}\.parquet")
#: the same file while it is written: staged beside README.md, TABLE-SPLIT-NNNNN.parquet
_STAGED = re.compile(rf"({'|'.join(TABLES)})-({'|'.join(SPLITS)})-[0-9]{{5}}\.parquet")

@dataclass(frozen=True)
class HubConfig(Config):
    takes_urls = frozenset(TABLES)
    objects: str | None = setting(None, "An objects folder (extract's) to publish, split as COCO splits it.",
                                  kind="path", metavar="DIR")
    scenes: str | None = setting(None, "A scenes folder (compose's) to publish.", kind="path", metavar="DIR")
    pairs: str | None = setting(None, "A pairs folder (render's) to publish.", kind="path", metavar="DIR")
    features: str | None = setting(None, "A features folder (embed's) to publish.", kind="path", metavar="DIR")
    license: str = setting("other", "The Hub's licence id for the whole (cc-by-4.0, other, ...): the terms of "
                                    "your inputs bind it; 'other' names them in the card.",
                           kind="str", nonempty=True, pattern=r"[a-z0-9][a-z0-9.+-]*")
    faces_license: str = setting("", "The terms of the face photos, as their source gives them (e.g. "
                                     "'LFW: research use'); written into the card beside COCO's.", kind="str")
    val_fraction: float = setting(0.25, "Share of identities held out for the validation split (as training "
                                        "holds them out).", kind="float", min=0, max=1, max_open=True)
    seed: int = seed_setting("Seed of the draw of validation identities (training's --seed draws the same).")
    samples_per_file: int = setting(1000, "Rows per Parquet file of the repository.", kind="int", min=1,
                                    max=SHARD_SAMPLES_MAX)


def _ours(name: str) -> bool:
    """Whether ``name`` (a path under the repository) is a file ``hub`` writes, or a staged one."""
    if name == README or _FILE.fullmatch(name):
        return True
    base = storage.base_of_temporary(name)
    return base is not None and (base == README or bool(_STAGED.fullmatch(base)))


class _Files:
    """The Parquet files of one split of one table, each of at most ``limit`` rows, committed whole."""

    def __init__(self, target, table: str, split: str, schema: pa.Schema, limit: int):
        self.target, self.table, self.split, self.schema, self.limit = target, table, split, schema, limit
        self.names: list[str] = []
        self.rows = self.bytes = 0
        self._pending: list[pa.Table] = []
        self._held = 0

    def add(self, part: pa.Table) -> None:
        while part.num_rows:
            room = self.limit - self._held
            self._pending.append(part.slice(0, room))
            self._held += min(room, part.num_rows)
            part = part.slice(room)
            if self._held == self.limit:
                self._flush()

    def close(self, keep_empty: bool = False) -> None:
        """Write what is held.  A split with no rows gets no file (Hugging Face ``datasets`` cannot
        read an empty Parquet file) unless ``keep_empty``: a table with no rows keeps its schema."""
        if self._held or (keep_empty and not self.names):
            self._flush()

    def _flush(self) -> None:
        name = f"{self.table}/{self.split}-{len(self.names):05d}.parquet"
        staged = self.target.staging(name.replace("/", "-"))
        data = pa.concat_tables(self._pending) if self._pending else self.schema.empty_table()
        pq.write_table(data.cast(self.schema), staged, compression="zstd", row_group_size=min(max(data.num_rows, 1), 1024))
        self.bytes += staged.stat().st_size
        self.target.commit(staged, name)
        self.names.append(name)
        self.rows += data.num_rows
        self._pending, self._held = [], 0


def _validation_mask(table: str, part: pa.Table, held_out: set[str]) -> np.ndarray:
    if table == "objects":
        return np.asarray(pc.equal(part.column("split"), "val").fill_null(False))
    return np.asarray(pc.is_in(part.column("identity"), value_set=pa.array(sorted(held_out), pa.string()))
                      .fill_null(False))


def hub(cfg: HubConfig, out: str, *, overwrite: bool = False, progress: Progress | None = None) -> dict:
    """Lay out the tables of ``cfg`` as one Hugging Face dataset repository in ``out``; return
    what its card records (each config's splits, rows and bytes)."""
    given = {t: getattr(cfg, t) for t in TABLES if getattr(cfg, t)}
    if not given:
        raise InputError("hub needs at least one folder: --objects, --scenes, --pairs or --features")
    manifests = {t: open_input(path, [t]) for t, path in given.items()}
    check_apart(out, list(given.values()))
    people: set[str] = set()
    for t, path in given.items():
        if t != "objects":
            people |= {p for p in formats.read_table(path, ["identity"]).column("identity").to_pylist() if p is not None}
    held_out = identity_splits.held_out(people, cfg.val_fraction, cfg.seed) if cfg.val_fraction > 0 else set()
    total = sum(int(m.get("rows") or 0) for m in manifests.values())
    configs = {}
    with committed_files(out, STAGE, overwrite=overwrite, depth=2) as target:
        bar = plan(progress, total, "row", "hub")
        try:
            for t, path in given.items():
                schema = formats.table_schema(manifests[t], path).arrow_schema()
                splits = {s: _Files(target, t, s, schema, cfg.samples_per_file) for s in SPLITS}
                for entry in formats.shard_entries(path):
                    shard = formats.open_shard(entry["path"], entry["sha256"])
                    for batch in shard.iter_batches(batch_size=formats.PART_ROWS):
                        part = pa.Table.from_batches([batch])
                        val = _validation_mask(t, part, held_out)
                        splits["validation"].add(part.filter(pa.array(val)))
                        splits["train"].add(part.filter(pa.array(~val)))
                        bar.advance(part.num_rows)
                splits["validation"].close()
                splits["train"].close(keep_empty=not splits["validation"].names)
                configs[t] = {"source": storage.spelled(path, resolve=True), "source_sha256": folder_fingerprint(path),
                              "splits": {s: {"rows": f.rows, "bytes": f.bytes, "files": f.names}
                                         for s, f in splits.items() if f.names}}
        finally:
            bar.close()
        record = {"configs": configs, "validation_identities": len(held_out), "identities": len(people),
                  "license": cfg.license, "faces_license": cfg.faces_license, "val_fraction": cfg.val_fraction,
                  "seed": cfg.seed}
        target.put(README, card_text(record, manifests).encode())  # last: the repository is whole
    return record


def header(record: dict, manifests: dict) -> dict:
    """The YAML header of the repository's card."""
    configs, infos = [], []
    for k, (t, c) in enumerate(record["configs"].items()):
        configs.append({"config_name": t, **({"default": True} if k == 0 else {}),
                        "data_files": [{"split": s, "path": f"{t}/{s}-*.parquet"} for s in c["splits"]]})
        info = card.header(manifests[t])["dataset_info"]
        infos.append({"config_name": t, "features": info["features"],
                      "splits": [{"name": s, "num_examples": v["rows"], "num_bytes": v["bytes"]}
                                 for s, v in c["splits"].items()]})
    rows = max(sum(s["rows"] for s in c["splits"].values()) for c in record["configs"].values())
    out = {"license": record["license"]}
    if record["license"] == "other":
        out.update(license_name="occgen-derived", license_link="README.md")
    out.update(task_categories=list(card.TASK_CATEGORIES), size_categories=[card.size_category(rows)],
               pretty_name="occgen: occluded faces for active perception", tags=list(card.TAGS),
               configs=configs, dataset_info=infos)
    return out


def card_text(record: dict, manifests: dict) -> str:
    lines = ["---", *card.yaml_lines(header(record, manifests)), "---", "",
             "# occgen: occluded faces for active perception", "",
             "Made by occgen from COCO objects pasted on face photos: each table of the pipeline is a config "
             "(`datasets.load_dataset(REPO, CONFIG)`), with a `train` and a `validation` split.", "",
             "## Splits", "",
             f"`validation` holds out {record['validation_identities']} of {record['identities']} identities "
             f"(a share of {record['val_fraction']}, drawn with seed {record['seed']} as `occgen train` draws them): "
             "a person is in the validation split of every table or of none. Objects keep COCO's own split.", "",
             "| config | train rows | validation rows | source fingerprint |", "|---|---|---|---|"]
    for t, c in record["configs"].items():
        rows = [c["splits"].get(s, {}).get("rows", 0) for s in SPLITS]
        lines.append(f"| `{t}` | {rows[0]:,} | {rows[1]:,} | `{c['source_sha256'][:16]}` |")
    lines += ["", "## Licence", "",
              f"The licence field says `{record['license']}`. This data is derived from its inputs, and their terms "
              "apply:", "", f"- {card.COCO_TERMS};",
              f"- faces: {record['faces_license'] or 'not given; add the terms of the face photos you used'}.", "",
              "## Columns", "", "Each config's columns are described in its source folder's `_README.md` and in "
              "occgen's `docs/formats.md`.", ""]
    return "\n".join(lines)


STAGE = Stage("hub", HubConfig, hub, output="committed", record=README, claims=_ours)
