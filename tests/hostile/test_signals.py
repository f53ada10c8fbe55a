"""Every ending signal stops a run as Ctrl-C does, even in native code or waiting on a silent store;
every time limit is a checked setting."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from occgen import formats
from occgen.core.errors import ConfigError

from conftest import ROOT, SAMPLE, run_cli

# ------------------------------------------------------------------- every ending signal is Ctrl-C

def _session_alive(sid: int) -> list[int]:
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[3]) == sid and fields[0] != "Z":
                pids.append(int(entry))
    return pids


@pytest.mark.parametrize("whom", ["main", "group"])
@pytest.mark.parametrize("signum,code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_sigterm_and_sighup_end_a_run_as_ctrl_c_does(sample_objects, tmp_path, signum, code, whom):
    args = ["compose", "--faces", SAMPLE / "faces", "--objects", sample_objects, "--out", tmp_path / "s",
            "--num", 2400, "--seed", 4, "--samples-per-shard", 60, "--workers", 2]
    # a run started with hangups ignored (under nohup) keeps ignoring them, as nohup asks: this one
    # starts with the default, whatever the suite was started under
    proc = subprocess.Popen([sys.executable, "-m", "occgen.cli.main", *map(str, args)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_DFL))
    manifest = tmp_path / "s" / formats.MANIFEST
    deadline = time.perf_counter() + 60
    while time.perf_counter() < deadline:  # until a shard is written: the workers are running
        if manifest.is_file() and json.loads(manifest.read_text() or "{}").get("shards"):
            break
        time.sleep(0.05)
    if whom == "main":
        os.kill(proc.pid, signum)  # the main process alone, as a scheduler's kill does
    else:
        os.killpg(proc.pid, signum)  # every process of the run, as a closed terminal or Slurm does
    _, err = proc.communicate(timeout=10)
    assert proc.returncode == code, err
    assert "Traceback" not in err and f"stopped by {signal.Signals(signum).name}" in err
    deadline = time.perf_counter() + 5
    while _session_alive(proc.pid) and time.perf_counter() < deadline:
        time.sleep(0.05)
    assert not _session_alive(proc.pid), "workers, fork server or resource tracker left behind"
    problems = [p for p in formats.verify(tmp_path / "s") if not p.startswith("run incomplete")
                and "written but not recorded" not in p]
    assert not problems


# ----------------------------------------------------- a run stops when asked, even in native code

def _never_ending_model(path):
    """An ONNX model whose Loop never ends (no trip count, its condition always true)."""
    pytest.importorskip("onnx")
    import numpy as np
    from onnx import TensorProto, helper, numpy_helper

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
        raise AssertionError(f"still running {seconds} s after the signal") from None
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


@pytest.mark.parametrize("first,then,code", [(signal.SIGINT, signal.SIGTERM, 130), (signal.SIGTERM, signal.SIGINT, 143)])
def test_the_exit_status_is_the_first_signals(first, then, code, silent_store, tmp_path):
    proc = _waiting_on(silent_store, tmp_path, grace="600")
    proc.send_signal(first)
    time.sleep(0.05)  # the second comes while the run stops for the first
    proc.send_signal(then)  # (nothing, if it has already ended)
    _ends_within(proc, 10)
    assert proc.returncode == code, proc.stderr.read()
