"""Hostile hands, round three: the lock's own settings and records, export as a writer like the
others, outputs apart from checkpoints in both kinds of location, URLs that are not prefixes, the
dataset card as user data, and numbers at their limits."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tarfile
import time

import pytest

from conftest import ROOT, SAMPLE, run_cli

from occgen.runtime import output
from occgen import storage, formats
from occgen.core.errors import ConfigError, InputError

TRAIN = SAMPLE / "coco" / "instances_train2017.json"
IMAGES = SAMPLE / "coco" / "images"


def _one_line(proc):
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.strip().splitlines() if line.strip()]
    return lines[-1]


# --------------------------------------------------------------- 1. the lock's settings and records

@pytest.mark.parametrize("value", ["0", "-5", "0.5", "inf", "1e400", "nan", "NaN", "ten", "1e9"])
def test_a_lock_ttl_out_of_its_range_is_refused_in_one_line_where_a_lock_is_made(value, monkeypatch):
    monkeypatch.setenv("OCCGEN_LOCK_TTL", value)
    with pytest.raises(ConfigError, match=r"OCCGEN_LOCK_TTL: must be a number of seconds from 1 to 604800"):
        storage.lock_ttl()
    with pytest.raises(ConfigError):
        storage.ObjectLock("s3://bucket/prefix")  # refused before any request


@pytest.mark.parametrize("value", ["1", "600", "86400.5"])
def test_a_lock_ttl_in_its_range_is_taken(value, monkeypatch):
    monkeypatch.setenv("OCCGEN_LOCK_TTL", value)
    assert storage.lock_ttl() == float(value)


def test_a_bad_lock_ttl_leaves_a_local_run_alone(tmp_path):
    """Only a run that takes an object lock reads the setting: not at import, not a local run."""
    proc = run_cli("extract", "--annotations", TRAIN, "--images", IMAGES, "--out", tmp_path / "objects",
                   env=dict(os.environ, OCCGEN_LOCK_TTL="nan", OCCGEN_PROGRESS="none"))
    assert "Traceback" not in proc.stderr
    assert formats.read_manifest(tmp_path / "objects")["complete"]


@pytest.mark.parametrize("field,value", [
    ("host", "evil\n\x1b[31mred\x1b[0m\r\nsecond line"),
    ("started", "\x1b]0;title\x07" + "x" * 5000),
    ("command", "occgen\u2028compose\u0085\x00"),
    ("pid", "12\n34"),
    ("pid", 10 ** 30),
])
def test_a_lock_records_fields_are_untrusted_text_printed_on_one_escaped_line(field, value):
    record = {"pid": 7, "host": "h", "started": "2026-01-01T00:00:00Z", "command": "occgen x", field: value}
    text = storage.lock._describe(record)
    assert "\n" not in text and "\r" not in text and "\x1b" not in text and "\x07" not in text
    assert all(c.isprintable() for c in text), repr(text)
    assert len(text) < 400
    if field == "pid":
        assert "(pid unknown)" in text


@pytest.mark.parametrize("expires", [1e300, float("inf"), float("nan"), "soon", True, -5, None])
def test_a_lock_expiry_that_occgen_could_not_have_written_reads_as_expired(expires):
    assert storage.lock._lock_expiry({"expires": expires}) == 0.0


def test_a_plausible_lock_expiry_is_kept():
    soon = time.time() + 100
    assert storage.lock._lock_expiry({"expires": soon}) == soon


def test_a_lock_the_store_cannot_read_is_never_taken_for_expired_or_for_another_runs(tmp_path, monkeypatch):
    """A store that fails to answer (a reset connection, a timeout) while a lock is held: another
    run is refused in one line rather than taking the lock over, the holder's renewal says the
    store failed rather than "taken over", and the holder's release leaves the lock to expire."""
    from occgen.storage import LocalFolder, ObjectLock, StorageError

    held = ObjectLock(LocalFolder(tmp_path), ttl=60).acquire()

    def unanswered(self, name, kind="shard"):
        raise StorageError(f"{self.where(name)}: cannot read (connection reset by peer)")

    monkeypatch.setattr(LocalFolder, "read", unanswered)
    with pytest.raises(StorageError, match="cannot read"):
        ObjectLock(LocalFolder(tmp_path), ttl=60).acquire()
    with pytest.raises(StorageError, match="cannot read"):
        held.refresh()
    held.release()
    monkeypatch.undo()
    assert json.loads((tmp_path / ".occgen.lock").read_text())["token"] == held.token  # never replaced


def test_a_local_lock_file_with_a_hostile_owner_gives_a_clean_warning(sample_objects, tmp_path):
    out = tmp_path / "objects"
    shutil.copytree(sample_objects, out)
    record = json.dumps({"state": "held", "pid": 999999, "host": "a\nb\x1b[2J", "started": "t", "command": "c"})
    (out / storage.LOCK).write_text(record.ljust(511) + "\n")
    proc = run_cli("extract", "--annotations", TRAIN, "--images", IMAGES, "--out", out,
                   env=dict(os.environ, OCCGEN_PROGRESS="none"))
    assert "\x1b" not in proc.stderr and "a\\nb\\x1b[2J" in proc.stderr


# ------------------------------------------------------------------ 3. export is a writer like others

def test_export_takes_the_folder_lock(small_pairs, tmp_path):
    pytest.importorskip("webdataset")
    from occgen.stages.export import export as export_webdataset

    out = tmp_path / "wds"
    with storage.FolderLock(out):
        with pytest.raises(storage.OutputLocked, match="in use by another occgen run"):
            export_webdataset(str(small_pairs), str(out), samples_per_shard=100)
    assert not list(out.glob("shard-*.tar"))
    record = export_webdataset(str(small_pairs), str(out), samples_per_shard=100)
    assert sorted(p.name for p in out.glob("shard-*.tar")) == record["shards"]
    assert not [p for p in out.iterdir() if p.name not in record["shards"] + ["_export.json", storage.LOCK]]


def test_preview_takes_the_folder_lock_and_keeps_a_sheet_without_overwrite(small_pairs, tmp_path):
    """preview is a writer like the others: it waits its turn on its output's lock, and keeps an
    existing sheet unless told to replace it."""
    from occgen.stages.preview import write_preview

    out = tmp_path / "sheets"
    with storage.FolderLock(out):
        with pytest.raises(storage.OutputLocked, match="in use by another occgen run"):
            write_preview(str(small_pairs), str(out), n=4)
    assert not (out / "preview.png").exists()
    sheet = write_preview(str(small_pairs), str(out), n=4)
    assert sheet == str(out / "preview.png")
    assert sorted(p.name for p in out.iterdir()) == [storage.LOCK, "preview.png"]
    first = (out / "preview.png").read_bytes()
    with pytest.raises(storage.OutputConflict, match="exists; pass --overwrite"):
        write_preview(str(small_pairs), str(out), n=2)
    assert (out / "preview.png").read_bytes() == first
    write_preview(str(small_pairs), str(out), n=2, overwrite=True)
    assert (out / "preview.png").read_bytes() != first


def test_a_failed_export_leaves_no_partial_shard_and_is_replaced_by_the_next(small_pairs, tmp_path, monkeypatch):
    pytest.importorskip("webdataset")
    from occgen.stages import export
    from occgen.formats import webdataset

    out = tmp_path / "wds"
    real, calls = webdataset.sample_key, []

    def failing(table, row):
        calls.append(1)
        if len(calls) == 150:
            raise OSError(28, "No space left on device")
        return real(table, row)

    monkeypatch.setattr(webdataset, "sample_key", failing)
    with pytest.raises(OSError):
        export.export(str(small_pairs), str(out), samples_per_shard=100)
    shards = sorted(out.glob("shard-*.tar"))
    assert [p.name for p in shards] == ["shard-000000.tar"]  # the one finished shard, whole
    with tarfile.open(shards[0]) as tar:
        assert len({m.name.split(".")[0] for m in tar.getmembers()}) == 100
    assert not [p for p in out.iterdir() if p.name.startswith(".")  and p.name != storage.LOCK]  # no temporary left
    assert not (out / "_export.json").exists()
    monkeypatch.setattr(webdataset, "sample_key", real)
    record = export.export(str(small_pairs), str(out), samples_per_shard=100)  # no --overwrite needed
    assert record["samples"] == formats.read_manifest(small_pairs)["rows"]


def test_join_scenes_refuses_scenes_the_pairs_were_not_rendered_from(small_pairs, sample_objects, tmp_path):
    pytest.importorskip("webdataset")
    from conftest import compose_sample

    from occgen.stages.export import export as export_webdataset

    made_dir = small_pairs.parent / "scenes"
    made = formats.read_manifest(made_dir)
    other = compose_sample(sample_objects, tmp_path / "other", num=made["rows"], seed=4,
                           samples_per_shard=made["config"]["samples_per_shard"])
    assert [e["rows"] for e in formats.shard_entries(other)] == [e["rows"] for e in formats.shard_entries(made_dir)]
    with pytest.raises(InputError, match="was not rendered from"):
        export_webdataset(str(small_pairs), str(tmp_path / "wds"), join_scenes=str(other))
    assert not (tmp_path / "wds" / "_export.json").exists()
    assert made_dir.exists()


# ----------------------------------------------------- 7. outputs apart from checkpoints, both kinds

@pytest.mark.parametrize("out,checkpoint,word", [
    ("s3://b/models", "s3://b/models/apdc.pt", "is the input"),
    ("s3://b/models/", "s3://b//models/apdc.pt", "is the input"),
    ("s3://b", "s3://b/models/apdc.pt", "contains the input"),
    ("{tmp}/models", "{tmp}/models/apdc.pt", "is the input"),
    ("{tmp}", "{tmp}/models/apdc.pt", "contains the input"),
])
def test_an_output_is_never_the_checkpoints_folder_nor_contains_it(tmp_path, out, checkpoint, word):
    out, checkpoint = out.format(tmp=tmp_path), checkpoint.format(tmp=tmp_path)
    with pytest.raises(storage.OutputConflict, match=word):
        output.check_apart_from_checkpoint(out, checkpoint)


def test_a_report_folder_inside_the_models_folder_is_allowed(tmp_path):
    output.check_apart_from_checkpoint(tmp_path / "models" / "eval", str(tmp_path / "models" / "apdc.pt"))
    output.check_apart_from_checkpoint("s3://b/models/eval", "s3://b/models/apdc.pt")


def test_eval_refuses_a_report_folder_that_contains_its_checkpoints(small_models, tmp_path):
    models = tmp_path / "work" / "models"
    models.mkdir(parents=True)
    for p in small_models:
        shutil.copy(p, models)
    (tmp_path / "img").mkdir()
    pairs = tmp_path / "p.txt"
    pairs.write_text("10\t10\n" + "".join(f"P{i}\t1\t2\n" for i in range(10)) + "".join(f"P{i}\t1\tQ{i}\t1\n" for i in range(10)))
    line = _one_line(run_cli("eval", "--protocol", "lfw", "--pairs", pairs, "--images", tmp_path / "img",
                             "--objects", tmp_path / "img", "--apdc", models, "--out", tmp_path / "work", check=False))
    assert "contains the input" in line and not (tmp_path / "work" / "report.json").exists()


# ------------------------------------------------------------------- 8. URLs that are not prefixes

@pytest.mark.parametrize("url", ["s3://b/out?versionId=1", "s3://b/out#frag", "gs://b/a//b", "s3://b//out"])
def test_an_output_url_that_is_not_a_plain_prefix_is_refused(url):
    with pytest.raises(InputError, match="plain prefix|empty path segment"):
        output.check_apart(url, [])


def test_the_cli_refuses_a_query_in_an_output_url_in_one_line():
    proc = run_cli("extract", "--annotations", TRAIN, "--images", IMAGES, "--out", "s3://b/out?versionId=1",
                   check=False)
    assert proc.returncode != 0
    assert "plain prefix" in _one_line(proc)


# ----------------------------------------------------------------------- 9. the card is user data

def _card_sections(text: str) -> dict:
    """The card's level-2 sections, as markdown renders them: a fence opens a block that only a
    fence of at least its length closes; a '## ' line inside a block is text."""
    sections, name, fence = {}, None, None
    for line in text.splitlines():
        m = re.match(r"^(`{3,})", line)
        if fence is None and m:
            fence = m.group(1)
        elif fence is not None and re.fullmatch(r"`{%d,}\s*" % len(fence), line):
            fence = None
        elif fence is None and line.startswith("## "):
            name = line[3:]
            sections[name] = []
            continue
        if name:
            sections[name].append(line)
    return sections


@pytest.mark.parametrize("hostile", [
    "faces/x\n```\n## Injected\n<img src=x onerror=alert(1)>\n```",
    "a````b\n````\n## Injected",
    "---\ntitle: injected\n---",
])
def test_no_input_name_breaks_out_of_the_cards_blocks(sample_objects, hostile):
    import yaml

    from occgen.formats import card

    manifest = formats.read_manifest(sample_objects)
    benign = card.card_text(manifest)
    evil = dict(manifest, command=f"occgen extract --images '{hostile}'",
                config=dict(manifest["config"], images=hostile))
    text = card.card_text(evil)
    assert list(_card_sections(text)) == list(_card_sections(benign))  # no section injected
    head = lambda t: yaml.safe_load(t.split("\n---\n")[0].removeprefix("---\n"))  # noqa: E731
    assert head(text).keys() == head(benign).keys()
    assert hostile in text  # the name itself is still shown, in a block


# --------------------------------------------------------------------- 10. numbers at their limits

def test_every_seed_has_one_range_that_every_stage_accepts():
    import torch

    from occgen.stages.compose import ComposeConfig
    from occgen.core.config import SEED_MAX, settings
    from occgen.evaluation.evaluate import EvalConfig
    from occgen.stages.render import RenderConfig
    from occgen.train import ApdcConfig, MrConfig

    for cls in (ComposeConfig, RenderConfig, ApdcConfig, MrConfig, EvalConfig):
        meta = {f.name: f.metadata for f in settings(cls)}["seed"]
        assert (meta["min"], meta["max"]) == (0, SEED_MAX), cls
    torch.Generator().manual_seed(SEED_MAX)  # the largest is one that training takes
    import numpy as np

    np.random.default_rng([SEED_MAX, 7])
    with pytest.raises(ConfigError, match="seed"):
        RenderConfig(scenes="x", seed=SEED_MAX + 1)


def test_the_demo_refuses_a_seed_beyond_the_range_before_any_work(tmp_path):
    proc = run_cli("demo", "--quick", "--seed", 2 ** 64, "--out", tmp_path / "demo", check=False)
    assert proc.returncode == 2 and "--seed" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "demo").exists()


def test_an_empty_checkpoint_file_gives_one_line(tmp_path):
    pytest.importorskip("torch")
    from occgen.models.checkpoints import CheckpointError, load_checkpoint

    (tmp_path / "apdc.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match="not an occgen checkpoint"):
        load_checkpoint(str(tmp_path / "apdc.pt"), "apdc")


# ------------------------------------------------------- 5. a run stops when asked, even in native code

def _never_ending_model(path):
    """An ONNX model whose Loop never ends (no trip count, its condition always true)."""
    pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper
    import numpy as np

    body = helper.make_graph(
        [helper.make_node("Identity", ["cond"], ["cond_out"]), helper.make_node("Identity", ["v"], ["v_out"])],
        "body", [helper.make_tensor_value_info("i", TensorProto.INT64, []),
                 helper.make_tensor_value_info("cond", TensorProto.BOOL, []),
                 helper.make_tensor_value_info("v", TensorProto.FLOAT, None)],
        [helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []),
         helper.make_tensor_value_info("v_out", TensorProto.FLOAT, None)])
    nodes = [helper.make_node("ReduceMean", ["x", "axes"], ["m"], keepdims=0),
             helper.make_node("Loop", ["", "true", "m"], ["looped"], body=body),
             helper.make_node("Identity", ["looped"], ["embedding"])]
    graph = helper.make_graph(nodes, "never", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 3, 112, 112])],
                              [helper.make_tensor_value_info("embedding", TensorProto.FLOAT, ["N", 3])],
                              [numpy_helper.from_array(np.array([2, 3], np.int64), "axes"),
                               numpy_helper.from_array(np.array(True), "true")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 21)])
    model.ir_version = 8
    path.write_bytes(model.SerializeToString())
    return f"onnx:{path}"


def test_a_model_that_never_ends_is_stopped_at_its_time_limit(tmp_path, monkeypatch):
    pytest.importorskip("onnxruntime")
    from occgen.models.recognizers import RecognizerError, load

    spec = _never_ending_model(tmp_path / "never.onnx")
    monkeypatch.setenv("OCCGEN_MODEL_TIMEOUT", "2")
    started = time.monotonic()
    with pytest.raises(RecognizerError, match="did not finish within 2 s"):
        load(spec)
    assert time.monotonic() - started < 30


def _ends_within(proc, seconds):
    started = time.monotonic()
    try:
        proc.wait(timeout=seconds)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise AssertionError(f"still running {seconds} s after the signal")
    return time.monotonic() - started


def _started(args, env):
    return subprocess.Popen([sys.executable, "-m", "occgen.cli.main", *map(str, args)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_sigterm_stops_a_run_held_in_a_model_that_never_ends(small_pairs, tmp_path):
    pytest.importorskip("onnxruntime")
    spec = _never_ending_model(tmp_path / "never.onnx")
    env = dict(os.environ, OCCGEN_PROGRESS="none", OCCGEN_STOP_GRACE="3")
    proc = _started(["embed", "--pairs", small_pairs, "--recognizer", spec, "--out", tmp_path / "features"], env)
    time.sleep(8)  # imports done; in the load-time probe, which never ends
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(signal.SIGTERM)
    _ends_within(proc, 20)
    err = proc.stderr.read()
    assert proc.returncode == 143 and "stopped by SIGTERM" in err and "Traceback" not in err, err


class _SilentServer:
    """A TCP server on 127.0.0.1 that accepts connections and never answers: a store that has
    stopped (paused, not gone)."""

    def __init__(self):
        import socket
        import threading

        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(64)
        self.port = self.sock.getsockname()[1]
        self.held = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self):
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.held.append(conn)

    def env(self, **extra):
        return dict(os.environ, AWS_ENDPOINT_URL=f"http://127.0.0.1:{self.port}", AWS_ACCESS_KEY_ID="k",
                    AWS_SECRET_ACCESS_KEY="s", AWS_DEFAULT_REGION="us-east-1", AWS_EC2_METADATA_DISABLED="true",
                    AWS_MAX_ATTEMPTS="1", OCCGEN_PROGRESS="none", **extra)

    def close(self):
        self.sock.close()
        for c in self.held:
            c.close()


@pytest.fixture()
def silent_store():
    pytest.importorskip("s3fs")
    server = _SilentServer()
    yield server
    server.close()


def test_a_store_that_stops_answering_fails_the_run_in_one_line_within_its_time_limit(silent_store, tmp_path):
    started = time.monotonic()
    proc = run_cli("extract", "--annotations", "s3://inputs/coco/instances_train2017.json", "--images",
                   "s3://inputs/coco/images", "--out", tmp_path / "objects", check=False, timeout=120,
                   env=silent_store.env(OCCGEN_NETWORK_TIMEOUT="2"))
    assert proc.returncode == 1, proc.stderr
    assert len([line for line in proc.stderr.splitlines() if line.strip()]) == 1 and "Traceback" not in proc.stderr
    # bounded at 2 s a request, the run fails in about 13 s (retries included) on two loaded cores;
    # with the store client's own timeout (60 s a read), as before the bound, it took 78 s
    assert time.monotonic() - started < 40


def _waiting_on(store, tmp_path, grace: str):
    """An extract from the silent store, once it is waiting on the store's answer."""
    proc = _started(["extract", "--annotations", "s3://inputs/coco/instances_train2017.json", "--images",
                     "s3://inputs/coco/images", "--out", tmp_path / "objects"],
                    store.env(OCCGEN_STOP_GRACE=grace, OCCGEN_NETWORK_TIMEOUT="600"))
    deadline = time.monotonic() + 30
    while not store.held and time.monotonic() < deadline:
        time.sleep(0.1)
    assert store.held, "the run never reached the store"
    time.sleep(1)
    return proc


def test_sigterm_stops_a_run_waiting_on_a_silent_store_within_the_grace(silent_store, tmp_path):
    proc = _waiting_on(silent_store, tmp_path, grace="3")
    proc.send_signal(signal.SIGTERM)
    _ends_within(proc, 20)
    err = proc.stderr.read()
    assert proc.returncode == 143 and "stopped by SIGTERM" in err and "Traceback" not in err, err


def test_a_second_signal_exits_at_once(silent_store, tmp_path):
    proc = _waiting_on(silent_store, tmp_path, grace="600")
    proc.send_signal(signal.SIGTERM)
    time.sleep(1)
    if proc.poll() is None:  # the first asked for a clean stop; the second does not wait for it
        proc.send_signal(signal.SIGTERM)
    _ends_within(proc, 10)
    assert proc.returncode == 143


def test_a_store_clients_orphaned_task_errors_do_not_reach_the_terminal():
    """When a store's connection breaks, its async client (aiohttp under s3fs and gcsfs) can leave
    a task whose error nobody retrieves; asyncio then writes a traceback to stderr beside
    occgen's one line. The CLI keeps those leftovers off the terminal, and only those."""
    code = ("import asyncio, gc, logging, occgen.cli.shell\n"
            "async def broken(): raise ConnectionResetError('Cannot write to closing transport')\n"
            "loop = asyncio.new_event_loop(); task = loop.create_task(broken())\n"
            "loop.run_until_complete(asyncio.sleep(0.01)); del task; gc.collect(); loop.close()\n"
            "logging.getLogger('asyncio').error('another asyncio error')\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "never retrieved" not in proc.stderr and "ConnectionResetError" not in proc.stderr, proc.stderr
    assert "another asyncio error" in proc.stderr  # anything else asyncio says still shows


@pytest.mark.parametrize("name", ["OCCGEN_NETWORK_TIMEOUT", "OCCGEN_MODEL_TIMEOUT", "OCCGEN_STOP_GRACE"])
def test_every_time_limit_is_checked_in_one_line(name, monkeypatch):
    from occgen.core import stopping

    monkeypatch.setenv(name, "nan")
    with pytest.raises(ConfigError, match=f"{name}: must be a number of seconds"):
        {"OCCGEN_NETWORK_TIMEOUT": stopping.network_timeout, "OCCGEN_MODEL_TIMEOUT": stopping.model_timeout,
         "OCCGEN_STOP_GRACE": stopping.stop_grace}[name]()

