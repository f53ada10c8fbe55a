"""A real two-node Ray cluster on this machine (``ray start --head``, then a second ``ray start
--address``, each node with its own cache and staging folders and one CPU), running compose and
render with ``--engine ray --ray-address``, every input and output in moto's S3 server: the
shards equal a local run's, and each node made its own object pack (no shared disk)."""

import os
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from conftest import SAMPLE, run_cli, shard_bytes

pytest.importorskip("ray")
pytest.importorskip("s3fs")
pytest.importorskip("moto")

from support.s3server import S3Server

NUM = 192
RAY = str(Path(sys.executable).with_name("ray"))


def _stop_our_nodes(ray_tmp: str, port: int, grace: float = 15) -> None:
    """End this test's Ray nodes, and only them: the processes whose command line names the
    test's own temp dir (the head's and the second node's GCS, raylets and workers) or its GCS
    port (the client server), and every process they started (the dashboard and runtime-env
    agents, which rename themselves).
    ``ray stop --force`` would end every Ray process of the machine, a user's too."""
    import signal
    import time

    def table() -> dict[int, tuple[int, bytes]]:
        procs = {}
        for entry in Path("/proc").iterdir():
            if entry.name.isdigit():
                try:
                    ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
                    procs[int(entry.name)] = (ppid, (entry / "cmdline").read_bytes())
                except (OSError, ValueError, IndexError):  # gone meanwhile
                    pass
        return procs

    procs = table()
    ours = {pid for pid, (_, cmd) in procs.items()
            if ray_tmp.encode() in cmd or (b"ray" in cmd and f":{port}\0".encode() in cmd)}
    grown = True
    while grown:  # and their descendants
        more = {pid for pid, (ppid, _) in procs.items() if ppid in ours} - ours
        ours |= more
        grown = bool(more)
    ours.discard(os.getpid())
    for sig, wait in ((signal.SIGTERM, grace), (signal.SIGKILL, 5)):
        for pid in ours:
            try:
                os.kill(pid, sig)
            except OSError:
                pass
        deadline = time.monotonic() + wait
        while ours & set(table()) and time.monotonic() < deadline:
            time.sleep(0.2)
        ours &= set(table())


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    root = tmp_path_factory.mktemp("cluster")
    server = S3Server()
    c = server.client()
    for bucket in ("inputs", "out"):
        c.create_bucket(Bucket=bucket)
    server.upload(SAMPLE / "faces", "inputs", "faces")
    # Ray 2.61 on refuses to start a cluster without an authentication token: one is made for the
    # test and handed to every node and to the driver, never written into the user's home
    token = root / "ray-auth-token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    env = dict(os.environ, **server.env(), OCCGEN_PROGRESS="none", RAY_USAGE_STATS_ENABLED="0",
               RAY_AUTH_TOKEN_PATH=str(token))
    env.pop("RAY_AUTH_TOKEN", None)
    port = _free_port()
    nodes = {}
    # Ray's sockets live under its temp dir, and a socket's path may not pass 107 bytes: a short one
    ray_tmp = tempfile.mkdtemp(prefix="ray-", dir="/tmp")
    for name, args in (("head", ["--head", "--port", str(port), "--temp-dir", ray_tmp,
                                 "--include-dashboard=false"]),
                       ("second", ["--address", f"127.0.0.1:{port}"])):
        node_env = dict(env, OCCGEN_CACHE_DIR=str(root / f"{name}-cache"),
                        OCCGEN_STAGING_DIR=str(root / f"{name}-staging"))
        Path(node_env["OCCGEN_STAGING_DIR"]).mkdir()
        proc = subprocess.run([RAY, "start", *args, "--num-cpus", "1", "--disable-usage-stats"], env=node_env,
                              capture_output=True, text=True, timeout=120)
        if proc.returncode != 0:
            _stop_our_nodes(ray_tmp, port)
            server.stop()
            shutil.rmtree(ray_tmp, ignore_errors=True)
            pytest.fail(f"ray start {name} failed:\n{proc.stderr[-2000:]}")
        nodes[name] = node_env
    try:
        yield server, env, f"127.0.0.1:{port}", root
    finally:
        _stop_our_nodes(ray_tmp, port)
        server.stop()
        shutil.rmtree(ray_tmp, ignore_errors=True)


def test_compose_and_render_on_two_nodes_write_the_local_bytes_to_the_bucket(cluster, sample_objects, tmp_path):
    server, env, address, root = cluster
    server.upload(sample_objects, "out", "objects")
    on_ray = ("--engine", "ray", "--ray-address", address, "--workers", 2)
    run_cli("compose", "--faces", "s3://inputs/faces", "--objects", "s3://out/objects", "--num", NUM,
            "--samples-per-shard", 32, "--out", "s3://out/scenes", *on_ray, env=env)
    run_cli("render", "--scenes", "s3://out/scenes", "--out", "s3://out/pairs", *on_ray, env=env)
    run_cli("compose", "--faces", SAMPLE / "faces", "--objects", sample_objects, "--num", NUM,
            "--samples-per-shard", 32, "--out", tmp_path / "scenes")
    run_cli("render", "--scenes", tmp_path / "scenes", "--out", tmp_path / "pairs")
    for table in ("scenes", "pairs"):
        got = {k: v for k, v in server.objects("out", table).items() if k.startswith("part-")}
        assert got == shard_bytes(tmp_path / table), table
    # each node drew objects from a pack it made in its own cache folder: nothing was shared on disk
    for name in ("head", "second"):
        assert list((root / f"{name}-cache").glob("objects-*.pack")), f"no pack made on the {name} node"
        assert not list((root / f"{name}-staging").iterdir())  # every staged shard was uploaded and removed
