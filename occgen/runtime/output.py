"""An output folder opened for one run: its lock, the check that it is apart from the inputs,
what of it is occgen's own, resume, and the manifest kept as shards finish.

One run at a time writes a folder: :class:`FolderLock` takes ``.occgen.lock`` with
``fcntl.flock`` before anything in the folder is touched, and the kernel releases it when the
process ends, however it ends.  :func:`open_output` then resumes (same table and config: every
shard that matches its manifest entry is kept), starts fresh (an empty folder), or refuses;
``overwrite`` removes occgen's own files only: regular files directly in the folder under its own
names (its manifest, the shards its manifest or its naming accounts for, old object packs,
temporary files), never anything else, never recursively, and only once the whole folder has been
surveyed (:func:`survey`) and found to hold nothing foreign.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from .. import __version__, storage
from ..core import userfiles
from ..core.errors import InputError, OccgenError
from ..formats import LEGACY_MANIFEST, MANIFEST, SHARD_NAME, add_counters, card, entry_problem
from ..formats import schema as schemas
from ..storage import LOCK, FolderLock, ObjectLock, OutputConflict, base_of_temporary, lock_for

if TYPE_CHECKING:
    from .stage import Stage


@dataclass
class Output:
    """An output folder opened for one run of a stage."""

    path: Path | str
    stage: "Stage"
    job: dict
    num_shards: int
    shards: dict[int, dict] = field(default_factory=dict)
    lock: "FolderLock | ObjectLock | None" = None

    @property
    def folder(self) -> storage.Folder:
        return storage.folder(self.path)

    def close(self) -> None:
        """Release the folder's lock (the kernel does it too, should the process die)."""
        if self.lock is not None:
            self.lock.release()
            self.lock = None

    @property
    def done(self) -> set[int]:
        return set(self.shards)

    def record(self, entry: dict, counters: dict) -> None:
        """Record a finished shard and rewrite the manifest.

        When it is the last one, every shard is flushed to disk before the manifest says the run
        is complete.  Shards are not flushed one by one (waiting for the disk after each shard
        slows the workers: docs/PERFORMANCE.md); a shard lost to a power cut before that is found
        by its size and sha256 when the run is resumed, and made again.
        """
        entry = dict(entry, counters=counters)
        self.shards[entry["index"]] = entry
        if self.lock is not None:
            self.lock.refresh()
        if self.complete:
            self.folder.sync(e["file"] for e in self.shards.values())
            self.write_card()
        self._write_manifest()

    def write_card(self) -> None:
        """Write the folder's dataset card (:mod:`occgen.formats.card`), before the manifest that ends the run."""
        for name, data in card.files(self.manifest()).items():
            self.folder.put(name, data, point=None)

    def counters(self) -> dict:
        total: dict = {}
        for index in sorted(self.shards):
            add_counters(total, self.shards[index]["counters"])
        return total

    @property
    def complete(self) -> bool:
        return len(self.shards) == self.num_shards

    @property
    def table(self) -> str:
        return self.stage.table

    def manifest(self) -> dict:
        entries = [self.shards[i] for i in sorted(self.shards)]
        return {
            "table": self.table,
            "schema_version": schemas.load(self.table).version,
            "occgen_version": __version__,
            "command": self.job.get("command"),
            "config": self.job["config"],
            "seed": self.job.get("seed"),
            "num_shards": self.num_shards,
            "complete": self.complete,
            "rows": sum(e["rows"] for e in entries),
            "bytes": sum(e["bytes"] for e in entries),
            "counters": self.counters(),
            "updated": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "shards": entries,
        }

    def _write_manifest(self) -> None:
        text = json.dumps(self.manifest(), indent=2, sort_keys=False) + "\n"
        self.folder.put(MANIFEST, text.encode())


def write_files(location, stage: "Stage", make, *, config: dict | None = None, overwrite: bool = False,
                record: str | None = None):
    """The output shell of a set of files (checkpoints, a report): ``make(path)`` writes them into
    a local folder (the output itself, or a staging folder uploaded whole to a bucket, the stage's
    ``record`` last) and its result is returned, with the output's lock held throughout.  An
    earlier record there is refused unless ``overwrite``, or unless ``config`` is given and the
    earlier record's ``config`` is the same (a run again of the same command, which may go on).
    ``record`` names the record when it is not the declaration's (a second model in one folder)."""
    storage.check_prefix(location)
    target = storage.folder(location)
    record = record or stage.record
    with storage.lock_for(location):
        if not overwrite and record in {e.name for e in target.list()}:
            if config is None:
                raise OutputConflict(f"{target.where(record)} exists; pass --overwrite to replace it, or choose another "
                                     f"output {target.noun}")
            try:
                made_by = userfiles.parse_json(target.read(record, "manifest"), target.where(record)).get("config")
            except (OSError, OccgenError, AttributeError):
                made_by = None
            if made_by != json.loads(json.dumps(config)):
                raise OutputConflict(f"{location} holds the {record} of a different {stage.name}; pass --overwrite to "
                                     f"replace it, or choose another {target.noun}")
        return target.publish(make, last=record)


@contextmanager
def committed_files(location, stage: "Stage", *, overwrite: bool = False, depth: int = 1, alone: bool = True,
                    clear: bool = True):
    """The output shell of a set of files that the writer commits one by one through the
    :class:`~occgen.storage.Folder` it is given (an export's formats write straight into a folder or
    a bucket, each file renamed or uploaded whole; a contact sheet is one file): the output's lock
    is held throughout, and the output is surveyed first from the stage's declaration
    (:meth:`Stage.owns <occgen.runtime.stage.Stage.owns>`, down to ``depth`` levels): with
    ``alone``, a folder that holds anything the stage does not own is refused; an earlier record
    (``stage.record``) is refused without ``overwrite``; with ``clear``, what the stage owns is
    removed first (an earlier export's files, which the new one may not all replace), never a file
    that is not a regular one.  The writer puts its record last."""
    storage.check_prefix(location)
    with storage.lock_for(location):
        target = storage.folder(location)
        entries = [e for e in target.tree(depth) if e.name != LOCK]
        ours = [e for e in entries if stage.owns(e.name)]
        foreign = sorted(e.name for e in entries if e not in ours)
        if foreign and alone:
            raise OutputConflict(f"{target.location} holds files {stage.name} did not write "
                                 f"({', '.join(foreign[:5])}); {stage.name} into an empty folder")
        if any(e.name == stage.record for e in ours) and not overwrite:
            raise OutputConflict(f"{target.where(stage.record)} exists; pass --overwrite to replace it, or choose "
                                 f"another output {target.noun}")
        unsafe = [e for e in ours if e.kind != "file"]
        if unsafe:
            kind = {"symlink": "a symlink", "folder": "a folder"}.get(unsafe[0].kind, "a special file")
            raise OutputConflict(f"{target.where(unsafe[0].name)}: {kind} stands there; occgen never writes "
                                 "through, replaces or removes one, and left it as it is")
        if clear:
            target.delete(e.name for e in ours)
        yield target


def check_apart(out: str | os.PathLike, inputs, *, may_contain: bool = False) -> None:
    """Refuse an output folder that is one of ``inputs``, lies inside one, or contains one (unless
    ``may_contain``): a run (with ``overwrite`` or not) must never touch what it reads."""
    if not isinstance(out, (str, os.PathLike)) or not os.fspath(out).strip():
        raise InputError(f"the output must be a folder path or a URL, not {out!r}")
    storage.check_prefix(out)
    given = [g for g in inputs if g is not None and g != ""]
    words = {"same": "is the input {g}; choose another output folder",
             "inside": "lies inside the input {g}; choose a folder outside it",
             "contains": "contains the input {g}; choose a folder that does not"}
    for relation in ("same", "inside") + (() if may_contain else ("contains",)):
        for g in given:
            if storage.same_or_inside(out, g) == relation:
                raise OutputConflict(f"the output folder {out} " + words[relation].format(g=g))


def check_cache_apart(cache: str | os.PathLike, out: str | os.PathLike) -> None:
    """Refuse a cache folder (``--cache-dir``, ``OCCGEN_CACHE_DIR``) that is the output, lies inside
    it or holds it: a cache is shared by later runs, an output is a run's own; a pack written into a
    dataset would be a file the dataset's next ``--overwrite`` refuses to remove."""
    relation = storage.same_or_inside(cache, out)
    if relation is not None:
        where = {"same": "is", "inside": "lies inside", "contains": "contains"}[relation]
        raise OutputConflict(f"the cache folder {cache} {where} the output {out}: keep caches apart from outputs "
                             "(--cache-dir, or OCCGEN_CACHE_DIR)")


def check_apart_from_checkpoint(out: str | os.PathLike, checkpoint: str) -> None:
    """Refuse an output folder that is the folder (or prefix) of ``checkpoint``, or contains it,
    in a local folder and in a bucket alike.  A folder inside it is allowed: a report folder inside
    the models' folder (as the demo writes) never touches a checkpoint, since a run writes and
    removes only its own files in its own folder."""
    folder, name = storage.split(checkpoint)
    relation = storage.same_or_inside(out, folder)
    if relation == "same":
        raise OutputConflict(f"the output folder {out} is the input {folder} (the folder of {name}); "
                             "choose another output folder")
    if relation == "contains":
        raise OutputConflict(f"the output folder {out} contains the input {folder} (the folder of {name}); "
                             "choose a folder that does not")


def _our_files(names: list[str], shard_files, stage: "Stage") -> list[str]:
    """The names among ``names`` that occgen's own naming accounts for: the manifest (under its
    current and its old name) and the dataset card, which the shell writes; the shards of this run
    or of its manifest (``shard_files``); the stage's sidecar files (its declaration's); and
    temporary files of those.  (A name alone is not enough to remove a file: see :func:`survey`.)"""
    def ours(name: str) -> bool:
        return name in (MANIFEST, LEGACY_MANIFEST, *card.NAMES) or name in shard_files or stage.owns(name)

    return [n for n in names if ours(n) or (base_of_temporary(n) is not None and ours(base_of_temporary(n)))]


class _ShardNames:
    """The shard names of a run of ``num_shards`` shards, and those a manifest lists: a test of a
    name, never a list of them (a run may plan many shards)."""

    def __init__(self, num_shards: int, listed: set[str]):
        self.num_shards, self.listed = num_shards, listed

    def __contains__(self, name: str) -> bool:
        match = SHARD_NAME.fullmatch(name)
        return name in self.listed or (match is not None and int(match.group(1)) < self.num_shards)


@dataclass
class Survey:
    """What an output folder holds, sorted before anything in it is touched."""

    ours: list[str]      # regular files, directly in the folder, under occgen's own names
    foreign: list[str]   # anything else (but the lock): other names, and folders or symlinks under ours
    unsafe: list[str]    # occgen's own names on something that is not a regular file: never touched


def survey(entries: list[storage.Entry], shard_files, stage: "Stage") -> Survey:
    """Sort a folder's entries (:meth:`occgen.storage.Folder.list`) into :class:`Survey`'s classes."""
    ours, foreign, unsafe = [], [], []
    for e in entries:
        if e.name == LOCK:
            continue
        if not _our_files([e.name], shard_files, stage):
            foreign.append(e.name)
        elif e.kind == "file":
            ours.append(e.name)
        else:
            kind = {"symlink": "a symlink", "folder": "a folder"}.get(e.kind, "not a regular file")
            unsafe.append(f"{e.name} ({kind})")
            foreign.append(e.name)
    return Survey(ours, foreign, unsafe)


def _listed(names: list[str]) -> str:
    return ", ".join(names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")


def manifest_damage(manifest: dict, where) -> list[str]:
    """What in ``manifest`` (a parsed ``_manifest.json``) cannot be occgen's: each shard entry that
    :func:`occgen.formats.entry_problem` refuses."""
    shards = manifest.get("shards", [])
    if not isinstance(shards, list):
        return [f"{where}: 'shards' is not a list"]
    return [f"{where}: shard entry {k} {why}" for k, entry in enumerate(shards) if (why := entry_problem(entry))]


def open_output(path: str | os.PathLike, stage: "Stage", config: dict, num_shards: int,
                command: str | None = None, seed: int | None = None,
                overwrite: bool = False) -> Output:
    """Open ``path`` for a run of the shards ``stage`` with ``config``, resuming when the config
    matches.

    The folder's lock is taken first (:class:`OutputLocked` when another run holds it) and held
    until :meth:`Output.close`.  The whole folder is surveyed (:func:`survey`) and the manifest
    checked (:func:`manifest_damage`) before anything is removed (:func:`decide`); then:

    * empty or missing folder: start fresh;
    * a manifest with the same table and config: keep every shard whose file matches its manifest
      entry (size and sha256), redo the rest;
    * anything else: refuse with :class:`OutputConflict`, unless ``overwrite`` is set, in which case
      occgen's own files in the folder are removed first: regular files under its own names,
      directly in the folder.  A folder that holds anything else, or a damaged manifest, is refused
      with nothing removed.

    A refused run leaves nothing behind: no lock file, no folder that it created.
    """
    storage.check_prefix(path)
    path = storage.spelled(path)
    lock = lock_for(path).acquire()
    try:
        config = json.loads(json.dumps(config))  # normalise tuples etc. as the manifest stores them
        job = {"command": command or " ".join(["occgen"] + sys.argv[1:]), "config": config, "seed": seed}
        out = Output(path=path, stage=stage, job=job, num_shards=num_shards)
        folder = out.folder
        entries = folder.list()
        plan = decide(Request(str(path), stage, config, num_shards, overwrite), entries,
                      _manifest_of(folder, {e.name: e for e in entries}))
        carry_out(plan, out)
    except BaseException:
        lock.release(failed=True)  # a refused run leaves nothing of its own: the lock file it made goes
        raise
    out.lock = lock
    return out


@dataclass(frozen=True)
class Request:
    """What a run asks of its output folder."""

    path: str
    stage: "Stage"
    config: dict
    num_shards: int
    overwrite: bool = False


@dataclass
class Plan:
    """What a run does to its output folder before its first shard, as :func:`decide` chose it."""

    remove: list[str]                                 # occgen's own files to remove first
    resume: list[dict] = field(default_factory=list)  # manifest entries kept when the file's sha256 holds
    drop_legacy_manifest: bool = False                # the folder's manifest was under its old name


def decide(request: Request, entries: list[storage.Entry], old: dict | None) -> Plan:
    """What to do with the output folder whose listing is ``entries`` and whose parsed manifest is
    ``old`` (None: none, or unreadable), for ``request``: a pure decision that reads nothing and
    changes nothing, or :class:`OutputConflict` saying why the run is refused."""
    path, table, config, num_shards = request.path, request.stage.table, request.config, request.num_shards
    kinds = {e.name: e for e in entries}
    has_manifest = any(n in kinds and kinds[n].kind in ("file", "symlink") for n in (MANIFEST, LEGACY_MANIFEST))
    if old is not None:
        damage = manifest_damage(old, MANIFEST)
        if damage:
            raise OutputConflict(f"the manifest in {path} is damaged ({damage[0]}"
                                 + (f"; {len(damage) - 1} more" if len(damage) > 1 else "")
                                 + "); occgen removes nothing on the word of such a manifest: check the folder "
                                 "(occgen inspect --verify), and remove the manifest by hand to start again")
    shard_files = _ShardNames(num_shards, {e["file"] for e in (old or {}).get("shards", [])})
    found = survey(entries, shard_files, request.stage)
    if found.unsafe:
        raise OutputConflict(f"{path} holds {_listed(found.unsafe)} under occgen's own names; occgen never "
                             "follows, replaces or removes those: move them, or choose another folder")
    if request.overwrite:
        if found.foreign:
            raise OutputConflict(f"{path} holds files occgen did not make ({_listed(found.foreign)}); occgen "
                                 "never removes those, and removed nothing: move them, or choose another folder")
        return Plan(remove=list(found.ours))
    leftovers = [n for n in found.ours if base_of_temporary(n) is not None]  # a killed writer's: never valid
    existing = [n for n in found.ours if base_of_temporary(n) is None] + found.foreign
    if not existing:
        return Plan(remove=leftovers)
    if not has_manifest:
        raise OutputConflict(f"{path} is not empty and holds no occgen manifest ({_listed(existing)}); "
                             "choose an empty folder or pass --overwrite")
    if old is None:
        raise OutputConflict(f"the manifest in {path} is unreadable; pass --overwrite to start again")
    words = request.stage.inputs
    if isinstance(old.get("config"), dict):
        old = {**old, "config": with_later_defaults(old["config"], config, request.stage.config)}
    if old.get("table") == table and isinstance(old.get("config"), dict) and old["config"] != config:
        changed = _inputs_changed(old["config"], config, words)
        options = {k for k in set(old["config"]) | set(config) if old["config"].get(k) != config.get(k)} - \
            {"inputs", *words}
        if changed and not options:
            raise OutputConflict(f"{path} was made by a different run: the same options on other inputs "
                                 f"({'; '.join(changed)} changed since), so its shards do not hold for these; "
                                 "pass --overwrite to make them again, or choose another folder")
    if old.get("table") != table or old.get("config") != config:
        diff = _config_diff(old.get("config") or {}, config) if old.get("table") == table else \
            f"it holds table {old.get('table')!r}"
        raise OutputConflict(f"{path} was made by a different run ({diff}); "
                             "pass --overwrite to replace it, or choose another folder")
    resume = [entry for entry in old.get("shards", []) if entry["file"] in found.ours
              and entry["index"] < num_shards and kinds[entry["file"]].size == entry["bytes"]]
    return Plan(remove=leftovers, resume=resume, drop_legacy_manifest=LEGACY_MANIFEST in found.ours)


def carry_out(plan: Plan, out: Output) -> None:
    """Do what :func:`decide` chose: remove, keep the shards whose content still holds, and write
    the manifest (the folder's manifest under its current name, the old one removed after it)."""
    folder = out.folder
    folder.delete(plan.remove)
    for entry in plan.resume:
        if folder.sha256(entry["file"]) == entry["sha256"]:
            out.shards[entry["index"]] = entry
    out._write_manifest()
    if plan.drop_legacy_manifest:
        folder.delete([LEGACY_MANIFEST])


def _manifest_of(folder, entries: dict | None = None) -> dict | None:
    """The manifest of ``folder`` (a :class:`~occgen.storage.Folder` or a location; ``entries``: its
    listing by name), under its current or its old name, or None when it has none or it does not
    parse."""
    folder = storage.folder(folder)
    if entries is None:
        entries = {e.name: e for e in folder.list()}
    for name in (MANIFEST, LEGACY_MANIFEST):
        if name in entries and entries[name].kind == "file":
            try:
                data = userfiles.parse_json(folder.read(name, "manifest"), folder.where(name))
            except (OSError, OccgenError):
                return None
            return data if isinstance(data, dict) else None
    return None


def _inputs_changed(old: dict, new: dict, words: dict) -> list[str]:
    """What of the inputs differs between two configs, in ``words`` (a stage's declaration of its
    input fingerprints; empty when only options differ)."""
    changed = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if a == b:
            continue
        if key == "inputs" and isinstance(a, dict) and isinstance(b, dict):
            changed += [words.get(k, k) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        elif key in words:
            changed.append(words[key])
    return changed


def with_later_defaults(old: dict, new: dict, config_class) -> dict:
    """``old`` (a manifest's config) with each setting that ``config_class`` has gained since it
    was written, where ``new`` gives it its default: a new setting's default makes what occgen
    made before it existed, so such a run resumes the folder.  A setting given otherwise stays
    missing, and the run is refused as made differently."""
    added = {}
    for f in dataclasses.fields(config_class) if dataclasses.is_dataclass(config_class) else ():
        if f.name in old or f.name not in new or "kind" not in f.metadata:
            continue
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else dataclasses.MISSING)
        if default is not dataclasses.MISSING and json.loads(json.dumps(default)) == new[f.name]:
            added[f.name] = new[f.name]
    return {**old, **added} if added else old


def _config_diff(old: dict, new: dict) -> str:
    keys = sorted(set(old) | set(new))
    changed = [k for k in keys if old.get(k) != new.get(k)]
    parts = [f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in changed[:3]]
    return "config differs: " + "; ".join(parts) if parts else "config differs"

