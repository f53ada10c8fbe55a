"""Every stage against a real S3 endpoint (moto's server on 127.0.0.1, with authentication on):
the data path with every input and output in a bucket, byte for byte the local run; the readers
straight from the bucket; kill and resume; one writer per prefix; foreign objects; a missing
bucket, wrong credentials and a read-only input bucket; a server that goes away."""

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import ROOT, SAMPLE, run_cli, shard_bytes

pytest.importorskip("s3fs")
pytest.importorskip("moto")

from support import lockchecks
from support.s3server import S3Server

FACES, COCO = SAMPLE / "faces", SAMPLE / "coco"
NUM = 160


@pytest.fixture(scope="module")
def s3():
    server = S3Server()
    old = {k: os.environ.get(k) for k in server.env()}
    os.environ.update(server.env("rw"))  # this process (readers, the lock test) is the rw user
    c = server.client()
    for bucket in ("inputs", "out"):
        c.create_bucket(Bucket=bucket)
    server.upload(COCO, "inputs", "coco")
    server.upload(FACES, "inputs", "faces")
    yield server
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    server.stop()


def cli(s3, *args, user="rw", check=True, extra_env=None):
    env = dict(os.environ, **s3.env(user), OCCGEN_PROGRESS="none", **(extra_env or {}))
    return run_cli(*args, check=check, env=env)


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """extract, compose and render of the sample on a local disk: what the bucket runs must equal."""
    root = tmp_path_factory.mktemp("local")
    run_cli("extract", "--annotations", COCO / "instances_train2017.json", "--images", COCO / "images",
            "--out", root / "objects")
    run_cli("compose", "--faces", FACES, "--objects", root / "objects", "--num", NUM, "--samples-per-shard", 32,
            "--out", root / "scenes")
    run_cli("render", "--scenes", root / "scenes", "--out", root / "pairs")
    return root


def in_bucket(s3, prefix):
    return {k: v for k, v in s3.objects("out", prefix).items() if k.startswith("part-")}


@pytest.fixture(scope="module")
def bucket_run(s3):
    """The same three stages with every input and output in the bucket, run as a user who may only
    read the input bucket."""
    inputs_before = s3.objects("inputs")
    cli(s3, "extract", "--annotations", "s3://inputs/coco/instances_train2017.json", "--images",
        "s3://inputs/coco/images", "--out", "s3://out/run/objects", "--workers", 2, user="writer")
    cli(s3, "compose", "--faces", "s3://inputs/faces", "--objects", "s3://out/run/objects", "--num", NUM,
        "--samples-per-shard", 32, "--out", "s3://out/run/scenes", "--workers", 2, user="writer")
    cli(s3, "render", "--scenes", "s3://out/run/scenes", "--out", "s3://out/run/pairs", user="writer")
    return inputs_before


def test_every_input_and_output_in_a_bucket_gives_the_local_bytes(s3, local_run, bucket_run):
    for table in ("objects", "scenes", "pairs"):
        local = shard_bytes(local_run / table)
        assert local and in_bucket(s3, f"run/{table}") == local, table
        names = set(s3.objects("out", f"run/{table}"))
        # no lock, no plan, no temporary object left: the shards, the card and the manifest
        assert names == set(local) | {"_manifest.json", "_README.md", ".huggingface.yaml"}, names
        assert s3.objects("out", f"run/{table}")["_README.md"].startswith(b"---\n")
    assert s3.objects("inputs") == bucket_run  # the inputs were read, never written
    proc = cli(s3, "inspect", "s3://out/run/pairs", "--verify", "--rows", "0")
    assert "complete" in proc.stdout and "problems" not in proc.stdout.lower().replace("no problems", "")


def test_the_input_bucket_is_read_only_for_that_user(s3, bucket_run):
    """The setup is real: the user that ran the stages cannot write the input bucket."""
    from botocore.exceptions import ClientError

    with pytest.raises(ClientError, match="AccessDenied"):
        s3.client("writer").put_object(Bucket="inputs", Key="coco/x", Body=b"x")


def test_readers_open_the_shards_straight_from_the_bucket(s3, local_run, bucket_run):
    import pyarrow.fs as pafs
    import pyarrow.parquet as pq

    import occgen

    want = pq.read_table(local_run / "pairs")
    n = want.num_rows
    fs = pafs.S3FileSystem(endpoint_override=s3.endpoint, scheme="http", access_key=os.environ["AWS_ACCESS_KEY_ID"],
                           secret_key=os.environ["AWS_SECRET_ACCESS_KEY"], region="us-east-1")
    got = pq.read_table("out/run/pairs/", filesystem=fs)
    assert got.num_rows == n and got.column("sample_id").to_pylist() == want.column("sample_id").to_pylist()

    import pandas as pd

    df = pd.read_parquet("s3://out/run/pairs/", columns=["sample_id", "ratio"])
    assert len(df) == n and df["sample_id"].tolist() == want.column("sample_id").to_pylist()

    import polars as pl

    options = {"aws_endpoint_url": s3.endpoint, "aws_access_key_id": os.environ["AWS_ACCESS_KEY_ID"],
               "aws_secret_access_key": os.environ["AWS_SECRET_ACCESS_KEY"], "aws_region": "us-east-1",
               "aws_allow_http": "true"}
    frame = pl.read_parquet("s3://out/run/pairs/*.parquet", storage_options=options, columns=["sample_id"])
    assert frame.height == n

    duckdb = pytest.importorskip("duckdb")
    httpfs = pytest.importorskip("duckdb_extension_httpfs")  # the extension as a wheel: no download at run time
    con = duckdb.connect()
    con.execute(f"LOAD '{next(Path(httpfs.__file__).parent.rglob('httpfs.duckdb_extension'))}'")
    con.execute(f"CREATE SECRET (TYPE s3, KEY_ID '{os.environ['AWS_ACCESS_KEY_ID']}', "
                f"SECRET '{os.environ['AWS_SECRET_ACCESS_KEY']}', ENDPOINT '{s3.endpoint.split('://')[1]}', "
                "URL_STYLE 'path', USE_SSL false, REGION 'us-east-1')")
    [(count,)] = con.execute("SELECT count(*) FROM 's3://out/run/pairs/*.parquet'").fetchall()
    assert count == n

    import datasets

    ds = datasets.load_dataset("parquet", data_files="s3://out/run/pairs/*.parquet", split="train",
                               storage_options={"client_kwargs": {"endpoint_url": s3.endpoint}})
    assert len(ds) == n and ds.features["label"].names[:2] == ["none", "left"]

    rows = list(occgen.iter_rows("s3://out/run/pairs", columns=["sample_id"]))
    assert [r["sample_id"] for r in rows] == want.column("sample_id").to_pylist()
    pytest.importorskip("torch")
    from occgen.formats.dataset import ShardDataset

    data = ShardDataset("s3://out/run/pairs", columns=["sample_id", "ratio"])
    assert len(data) == n and data[n - 1]["sample_id"] == want.column("sample_id")[n - 1].as_py()


def test_arrow_filesystem_reaches_the_store_occgen_reaches(s3, local_run, bucket_run, monkeypatch):
    """pyarrow's own S3FileSystem() ignores AWS_ENDPOINT_URL (it would go to AWS); the filesystem
    occgen builds from its own settings reads the bucket at the endpoint the pipeline used."""
    import pyarrow.parquet as pq

    from occgen import storage

    want = pq.read_table(local_run / "pairs", columns=["sample_id"])
    monkeypatch.setenv("AWS_ENDPOINT_URL", s3.endpoint)
    fs, path = storage.arrow_filesystem("s3://out/run/pairs")
    got = pq.read_table(path, filesystem=fs, columns=["sample_id"])
    assert got.column("sample_id").to_pylist() == want.column("sample_id").to_pylist()
    fs, path = storage.arrow_filesystem(local_run / "pairs")
    assert pq.read_table(path, filesystem=fs, columns=["sample_id"]).num_rows == want.num_rows


@pytest.mark.parametrize("point", ["shard_renamed:2", "manifest_written:3"])
def test_killed_on_s3_then_resumed_gives_the_local_bytes(s3, local_run, point):
    prefix = f"killed-{point.split(':')[0]}"
    args = ("compose", "--faces", "s3://inputs/faces", "--objects", "s3://out/run/objects", "--num", NUM,
            "--samples-per-shard", 32, "--out", f"s3://out/{prefix}")
    ensure_objects(s3)
    proc = cli(s3, *args, check=False, extra_env={"OCCGEN_KILL_AT": point, "OCCGEN_LOCK_TTL": "1"})
    assert proc.returncode == -9, proc.stderr
    assert ".occgen.lock" in s3.objects("out", prefix)  # SIGKILL left its lock behind
    refused = cli(s3, *args, check=False)  # the lock has not expired yet... or has: either way nothing breaks
    if refused.returncode != 0:
        assert "in use by another occgen run" in refused.stderr
    time.sleep(1.5)
    resumed = cli(s3, *args)
    assert "expire" in resumed.stderr or refused.returncode == 0
    assert in_bucket(s3, prefix) == shard_bytes(local_run / "scenes")
    assert ".occgen.lock" not in s3.objects("out", prefix)


def ensure_objects(s3):
    if "_manifest.json" not in s3.objects("out", "run/objects"):
        cli(s3, "extract", "--annotations", "s3://inputs/coco/instances_train2017.json", "--images",
            "s3://inputs/coco/images", "--out", "s3://out/run/objects")


def test_a_second_writer_on_a_prefix_is_refused_in_one_line(s3, bucket_run):  # reads s3://out/run/scenes
    from occgen.storage import ObjectLock

    ensure_objects(s3)
    args = ("render", "--scenes", "s3://out/run/scenes", "--out", "s3://out/locked")
    with ObjectLock("s3://out/locked"):
        proc = cli(s3, *args, check=False)
        assert proc.returncode == 1
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and "in use by another occgen run" in lines[0] and "pid" in lines[0]
        assert set(s3.objects("out", "locked")) == {".occgen.lock"}
    assert s3.objects("out", "locked") == {}
    cli(s3, *args)  # free again


def test_a_foreign_object_in_the_output_prefix_is_refused_and_named(s3, bucket_run):  # reads s3://out/run/scenes
    s3.client().put_object(Bucket="out", Key="foreign/notes.txt", Body=b"mine")
    for extra in ((), ("--overwrite",)):
        proc = cli(s3, "render", "--scenes", "s3://out/run/scenes", "--out", "s3://out/foreign", *extra, check=False)
        assert proc.returncode == 1 and "notes.txt" in proc.stderr, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1
    assert s3.objects("out", "foreign") == {"notes.txt": b"mine"}  # nothing removed, nothing written


def test_overwrite_removes_only_what_occgen_wrote(s3, bucket_run):  # reads s3://out/run/scenes
    cli(s3, "render", "--scenes", "s3://out/run/scenes", "--out", "s3://out/over", "--trials", 1)
    before = s3.objects("out", "over")
    proc = cli(s3, "render", "--scenes", "s3://out/run/scenes", "--out", "s3://out/over", check=False)
    assert proc.returncode == 1 and "different run" in proc.stderr
    cli(s3, "render", "--scenes", "s3://out/run/scenes", "--out", "s3://out/over", "--overwrite")
    after = s3.objects("out", "over")
    assert set(after) == set(before) and after != before


def test_a_missing_bucket_and_wrong_credentials_are_one_line_each(s3, bucket_run):  # reads s3://out/run/scenes
    proc = cli(s3, "render", "--scenes", "s3://out/run/scenes", "--out", "s3://no-such-bucket/pairs", check=False)
    assert proc.returncode == 1 and "no-such-bucket" in proc.stderr and "does not exist" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    names = [b["Name"] for b in s3.client().list_buckets()["Buckets"]]
    assert "no-such-bucket" not in names
    proc = cli(s3, "render", "--scenes", "s3://out/run/scenes", "--out", "s3://out/wrong", user="nobody", check=False)
    assert proc.returncode == 1 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "credentials" in proc.stderr
    assert s3.objects("out", "wrong") == {}


def test_a_server_that_goes_away_stops_the_run_and_resume_completes_it(s3, local_run):
    ensure_objects(s3)
    args = ["compose", "--faces", "s3://inputs/faces", "--objects", "s3://out/run/objects", "--num", NUM,
            "--samples-per-shard", 32, "--out", "s3://out/away"]
    env = dict(os.environ, **s3.env(), OCCGEN_PROGRESS="none", AWS_MAX_ATTEMPTS="2", OCCGEN_LOCK_TTL="1")
    proc = subprocess.Popen([sys.executable, "-m", "occgen.cli.main", *map(str, args)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 60
        while time.time() < deadline and not any(k.startswith("part-") for k in s3.objects("out", "away")):
            time.sleep(0.05)
        s3.stop()
        try:
            _, err = proc.communicate(timeout=240)
        finally:
            s3.restart()
    finally:
        proc.kill()
    if proc.returncode == 0:
        pytest.skip("the run finished before the server went away")
    lines = [line for line in err.strip().splitlines() if line.strip()]
    # one line, naming the first request the gone server refused: an output object, or an input
    # (faces and objects live on the same server); the lock's release never replaces that error
    assert proc.returncode == 1 and len(lines) == 1, err
    assert re.search(r"s3://(out/away|inputs/faces/|out/run/objects)", lines[0]), lines[0]
    assert "Could not connect to the endpoint URL" in lines[0], lines[0]
    time.sleep(1.2)  # its lock expires
    cli(s3, *args)
    assert in_bucket(s3, "away") == shard_bytes(local_run / "scenes")


def test_export_to_a_bucket_writes_the_local_tars(s3, local_run, bucket_run, tmp_path):
    pytest.importorskip("webdataset")
    run_cli("export", local_run / "pairs", "--join-scenes", local_run / "scenes", "--out", tmp_path / "wds",
            "--samples-per-shard", 100)
    cli(s3, "export", "s3://out/run/pairs", "--join-scenes", "s3://out/run/scenes", "--out", "s3://out/wds",
        "--samples-per-shard", 100)
    got = s3.objects("out", "wds")
    local = {p.name: p.read_bytes() for p in (tmp_path / "wds").glob("shard-*.tar")}
    assert len(local) > 1 and {k: v for k, v in got.items() if k.endswith(".tar")} == local
    import json

    record = json.loads(got["_export.json"])
    assert record["source"] == "s3://out/run/pairs" and record["shards"] == sorted(local)
    assert record["samples"] == json.loads((tmp_path / "wds" / "_export.json").read_text())["samples"]
    again = cli(s3, "export", "s3://out/run/pairs", "--out", "s3://out/wds", check=False)
    assert again.returncode == 1 and "--overwrite" in again.stderr

    # read back straight from the bucket, every sample against its Parquet row
    import webdataset as wds
    from test_export import _check, _expected

    want = _expected(local_run / "pairs", local_run / "scenes")
    fetch = "import sys, fsspec; sys.stdout.buffer.write(fsspec.open(sys.argv[1]).open().read())"
    urls = [f"pipe:{sys.executable} -c '{fetch}' s3://out/wds/{name}" for name in record["shards"]]
    seen = [sample["__key__"] for sample in wds.WebDataset(urls, shardshuffle=False)
            if _check(sample, want[sample["__key__"]]) is None]
    assert sorted(seen) == sorted(want)
    import datasets

    ds = datasets.load_dataset("webdataset", data_files={"train": [f"s3://out/wds/{n}" for n in record["shards"]]},
                               split="train", storage_options={"client_kwargs": {"endpoint_url": s3.endpoint}})
    assert len(ds) == len(want) and {r["__key__"] for r in ds.select_columns(["__key__"])} == set(want)
    import pyarrow.fs as pafs
    import ray
    import ray.data

    fs = pafs.S3FileSystem(endpoint_override=s3.endpoint, scheme="http", access_key=os.environ["AWS_ACCESS_KEY_ID"],
                           secret_key=os.environ["AWS_SECRET_ACCESS_KEY"], region="us-east-1")
    ray.init(num_cpus=1, include_dashboard=False, ignore_reinit_error=True, log_to_driver=False)
    try:
        rows = ray.data.read_webdataset([f"out/wds/{n}" for n in record["shards"]], filesystem=fs,
                                        decoder=None).take_all()
    finally:
        ray.shutdown()
    assert len(rows) == len(want)
    for r in rows[::13]:
        _check(r, want[r["__key__"]])


def _listing(s3):
    return lambda url: s3.objects("out", url.split("s3://out/", 1)[1])


def _plant(s3):
    return lambda url, body: s3.client().put_object(Bucket="out", Key=url.split("s3://out/", 1)[1] + "/.occgen.lock",
                                                    Body=body)


def test_the_lock_expires_is_taken_over_and_never_freed_by_its_old_owner(s3):
    lockchecks.expires_and_is_taken_over("s3://out/expiry", _listing(s3))


def test_of_two_runs_taking_the_lock_at_once_exactly_one_gets_it(s3):
    lockchecks.one_run_gets_it("s3://out/race")


def _recordio(folder, n):
    import numpy as np

    from occgen.core import imageio
    from occgen.inputs.faces.recordio import IRHeader, write_recordio

    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (112, 112, 3), dtype=np.uint8)
    items = []
    for i in range(n):  # noisy 112x112 crops: aligned already, stored as they are
        face = np.clip(base.astype(int) + rng.integers(-40, 40, base.shape), 0, 255).astype(np.uint8)
        items.append((IRHeader(0, float(i % 10), i, 0), imageio.encode_jpeg(face, 95)))
    folder.mkdir()
    write_recordio(folder / "train.rec", items)
    return folder


def test_a_face_folder_and_its_copy_in_a_bucket_list_the_same_faces_in_the_same_order(s3, tmp_path):
    """One face source for both: an identity that begins another's name ("Ali", "Ali-Khan") sorts
    the same on a disk and in a bucket, so a face's index (which compose records) is the same."""
    import shutil

    from occgen.inputs.faces import open_faces

    photo = next((SAMPLE / "faces").glob("*/*.jpg"))
    for name in ("Ali", "Ali-Khan", "Ali.B", "Alia"):
        (tmp_path / "faces" / name).mkdir(parents=True)
        for k in (1, 2):
            shutil.copy(photo, tmp_path / "faces" / name / f"{name}_000{k}.jpg")
    s3.upload(tmp_path / "faces", "inputs", "prefixed")
    local, remote = open_faces(tmp_path / "faces"), open_faces("s3://inputs/prefixed")
    ids = [local.face_id(i) for i in range(len(local))]
    assert ids[:2] == ["Ali/Ali_0001.jpg", "Ali/Ali_0002.jpg"] and len(ids) == 8
    assert [remote.face_id(i) for i in range(len(remote))] == ids
    assert [remote.identity(i) for i in range(len(remote))] == [local.identity(i) for i in range(len(local))]


def test_a_recordio_in_a_bucket_is_read_by_byte_ranges(s3, tmp_path, local_run):
    from occgen.inputs.faces import open_faces

    rec = _recordio(tmp_path / "ms1m", 300)
    s3.upload(rec, "inputs", "ms1m")
    size = (rec / "train.rec").stat().st_size
    faces = open_faces("s3://inputs/ms1m")
    assert type(faces).__name__ == "RecordIOFaces" and faces.folder.remote and len(faces) == 300
    local = open_faces(rec)
    for i in (0, 150, 299):
        assert faces.get(i).jpeg == local.get(i).jpeg and faces.identity(i) == local.identity(i)
    fetched = faces._file().raw.cache.total_requested_bytes
    assert 0 < fetched < size / 4, (fetched, size)  # three records' ranges, not the file
    assert [f.face_id for f in faces][:5] == [f.face_id for f in local][:5]  # streaming in order
    args = ("--objects", local_run / "objects", "--num", 96, "--samples-per-shard", 32)
    run_cli("compose", "--faces", rec, *args, "--out", tmp_path / "scenes")
    cli(s3, "compose", "--faces", "s3://inputs/ms1m/train.rec", *args, "--workers", 2, "--out", "s3://out/rec-scenes")
    assert in_bucket(s3, "rec-scenes") == shard_bytes(tmp_path / "scenes")


def test_embed_and_train_read_their_folders_from_the_bucket(s3, small_pairs, small_features, tmp_path):
    pytest.importorskip("torch")
    s3.upload(small_pairs, "out", "ml/pairs")
    cli(s3, "embed", "--data", "s3://out/ml/pairs", "--out", "s3://out/ml/features")
    assert in_bucket(s3, "ml/features") == shard_bytes(small_features)
    cli(s3, "train", "apdc", "--pairs", "s3://out/ml/pairs", "--features", "s3://out/ml/features", "--epochs", 2,
        "--out", tmp_path / "models")
    cli(s3, "train", "mr", "--pairs", "s3://out/ml/pairs", "--epochs", 1, "--out", tmp_path / "models")
    import json

    metrics = json.loads((tmp_path / "models" / "apdc.metrics.json").read_text())
    assert (tmp_path / "models" / "apdc.pt").is_file() and (tmp_path / "models" / "mr.pt").is_file()
    assert metrics["class_names"] == ["none", "left", "right", "up", "down"]
    # the model folder in the bucket: trained in a local staging folder, the checkpoint uploaded last
    cli(s3, "train", "mr", "--pairs", "s3://out/ml/pairs", "--epochs", 1, "--out", "s3://out/ml/models")
    assert set(s3.objects("out", "ml/models")) == {"mr.pt", "mr.metrics.json"}
    again = cli(s3, "train", "mr", "--pairs", "s3://out/ml/pairs", "--epochs", 1, "--out", "s3://out/ml/models",
                check=False)
    assert again.returncode == 1 and "--overwrite" in again.stderr
    cli(s3, "preview", "s3://out/ml/pairs", "--out", tmp_path / "sheet", "--n", 8)  # read from the bucket
    cli(s3, "preview", "s3://out/ml/pairs", "--out", "s3://out/ml/sheet", "--n", 8)  # and written to it
    assert s3.objects("out", "ml/sheet")["preview.png"] == (tmp_path / "sheet" / "preview.png").read_bytes()
    proc = cli(s3, "demo", "--out", "s3://out/demo", check=False)
    assert proc.returncode == 2 and "is a URL" in proc.stderr, proc.stderr  # the demo's folder is local
    assert not (ROOT / "s3:").exists()


def test_an_object_larger_than_its_kind_is_refused_without_being_fetched(s3, monkeypatch):
    from occgen import storage
    from occgen.core import userfiles

    s3.client().put_object(Bucket="out", Key="big/photo.jpg", Body=b"x" * 5000)
    monkeypatch.setitem(userfiles.LIMITS, "photo", 1000)
    with pytest.raises(userfiles.UnsafeFile, match="larger than a photo can be"):
        storage.folder("s3://out/big").read("photo.jpg", "photo")
    assert storage.folder("s3://out/big").read("photo.jpg", "face") == b"x" * 5000


def test_eval_reads_its_pair_list_photos_objects_and_models_from_the_bucket(s3, small_models, tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("dlib")
    import json

    from occgen.evaluation.protocols import write_lfw_pairs
    from occgen.stages.extract import ExtractConfig, extract

    from conftest import LFW

    objects = tmp_path / "objects_val"
    extract(ExtractConfig(annotations=str(COCO / "instances_val2017.json"), images=str(COCO / "images"),
                          split="val"), str(objects))
    pairs = tmp_path / "pairs.txt"
    write_lfw_pairs(str(pairs), str(LFW), ["George_W_Bush", "Tony_Blair", "Colin_Powell"])
    lines = pairs.read_text().splitlines()
    lines[1] = "George_W_Bush\t1\t999"  # a photo that is not there: counted, in both runs
    pairs.write_text("\n".join(lines) + "\n")
    apdc, mr = small_models
    s3.upload(LFW, "inputs", "lfw")
    s3.upload(objects, "inputs", "objects_val")
    c = s3.client()
    c.put_object(Bucket="inputs", Key="eval/pairs.txt", Body=pairs.read_bytes())
    c.put_object(Bucket="inputs", Key="models/apdc.pt", Body=apdc.read_bytes())
    c.put_object(Bucket="inputs", Key="models/mr.pt", Body=mr.read_bytes())
    common = ["--protocol", "lfw", "--levels", "0,0.5", "--max-pairs", 40, "--steps", 4]
    run_cli("eval", *common, "--pairs", pairs, "--images", LFW, "--objects", objects, "--apdc", apdc, "--mr", mr,
            "--out", tmp_path / "local")
    proc = cli(s3, "eval", *common, "--pairs", "s3://inputs/eval/pairs.txt", "--images", "s3://inputs/lfw",
               "--objects", "s3://inputs/objects_val", "--apdc", "s3://inputs/models",  # the prefix train wrote
               "--mr", "s3://inputs/models/mr.pt", "--out", "s3://out/report")
    assert "Table I" in proc.stdout
    written = s3.objects("out", "report")
    assert {"report.json", "report.md", "pairs.parquet", "preview.png"} <= set(written)
    local = json.loads((tmp_path / "local" / "report.json").read_text())
    bucket = json.loads(written["report.json"])
    assert bucket["files"]["json"] == "s3://out/report/report.json"
    assert bucket["pairs_failed"] == local["pairs_failed"] == 1
    assert bucket["table1"] == local["table1"] and bucket["table2"] == local["table2"]


def test_a_tsv_in_a_bucket_is_indexed_once_and_read_by_byte_ranges(s3, tmp_path, local_run):
    import base64

    import numpy as np

    from occgen.core import imageio
    from occgen.inputs.faces import open_faces

    rng = np.random.default_rng(1)
    rect = base64.b64encode(np.array([0, 0, 112, 112], np.float32).tobytes()).decode()
    lines = []
    for i in range(200):
        face = imageio.encode_jpeg(rng.integers(0, 255, (112, 112, 3), dtype=np.uint8), 95)
        lines.append(f"m.0p{i % 8}\t{i}\thttp://x/{i}.jpg\thttp://x/{i}\tFaceId-{i}\t{rect}\t"
                     f"{base64.b64encode(face).decode()}")
    path = tmp_path / "FaceImageCroppedWithAlignment.tsv"
    path.write_text("\n".join(lines) + "\n")
    s3.client().put_object(Bucket="inputs", Key="ms1m/faces.tsv", Body=path.read_bytes())
    faces, local = open_faces("s3://inputs/ms1m/faces.tsv"), open_faces(path)
    assert type(faces).__name__ == "TsvFaces" and faces.folder.remote and len(faces) == len(local) == 200
    for i in (3, 120, 199):
        assert faces.get(i).jpeg == local.get(i).jpeg and faces.identity(i) == local.identity(i)
    assert faces._f.raw.cache.total_requested_bytes < path.stat().st_size / 4  # ranges, not the file
    args = ("--objects", local_run / "objects", "--num", 64, "--samples-per-shard", 32)
    run_cli("compose", "--faces", path, *args, "--out", tmp_path / "scenes")
    cli(s3, "compose", "--faces", "s3://inputs/ms1m/faces.tsv", *args, "--workers", 2, "--out", "s3://out/tsv-scenes")
    assert in_bucket(s3, "tsv-scenes") == shard_bytes(tmp_path / "scenes")


def test_a_planted_lock_with_a_far_future_expiry_or_a_hostile_owner_is_handled_in_one_line(s3):
    import json

    from occgen.core.errors import OccgenWarning
    from occgen.storage import ObjectLock, OutputLocked

    c = s3.client()
    c.put_object(Bucket="out", Key="planted/.occgen.lock",
                 Body=json.dumps({"state": "held", "token": "x", "pid": 1, "expires": 1e300}).encode())
    with pytest.warns(OccgenWarning, match="let its lock expire"):  # no lock occgen makes lasts that long
        lock = ObjectLock("s3://out/planted").acquire()
    lock.release()
    hostile = {"state": "held", "token": "x", "pid": 1, "host": "h\n\x1b[31mEVIL", "expires": time.time() + 300}
    c.put_object(Bucket="out", Key="hostile/.occgen.lock", Body=json.dumps(hostile).encode())
    with pytest.raises(OutputLocked) as refused:
        ObjectLock("s3://out/hostile").acquire()
    assert "\n" not in str(refused.value) and "\x1b" not in str(refused.value) and "h\\n\\x1b[31mEVIL" in str(refused.value)


def test_an_object_under_an_empty_path_segment_is_seen_and_refused(s3, bucket_run):  # reads s3://out/run/scenes
    s3.client().put_object(Bucket="out", Key="dslash//hidden.txt", Body=b"mine")
    proc = cli(s3, "render", "--scenes", "s3://out/run/scenes", "--out", "s3://out/dslash", "--overwrite", check=False)
    assert proc.returncode == 1 and "did not make" in proc.stderr, proc.stderr
    assert s3.objects("out", "dslash") == {"hidden.txt": b"mine"}  # nothing removed, nothing written


def test_eval_refuses_a_report_prefix_that_is_its_checkpoints_prefix(s3, small_models):
    apdc, _ = small_models
    s3.client().put_object(Bucket="out", Key="ckpt/apdc.pt", Body=apdc.read_bytes())
    proc = cli(s3, "eval", "--protocol", "lfw", "--pairs", "s3://inputs/eval/pairs.txt", "--images", "s3://inputs/lfw",
               "--objects", "s3://inputs/objects_val", "--apdc", "s3://out/ckpt", "--out", "s3://out/ckpt", check=False)
    assert proc.returncode == 1 and "is the input" in proc.stderr, proc.stderr
    assert set(s3.objects("out", "ckpt")) == {"apdc.pt"}


def test_of_many_runs_taking_over_one_expired_lock_exactly_one_wins(s3):
    """The takeover is a compare-and-swap (If-Match on the expired lock's ETag): by construction,
    not by a later renewal finding the other's token."""
    lockchecks.one_run_takes_over("s3://out/takeover", _plant(s3), _listing(s3))


def test_export_lance_to_a_bucket_reads_back_with_lance_from_the_bucket(s3, local_run, bucket_run):
    lance = pytest.importorskip("lance")
    import json

    from test_export_lance import check_rows, joined_rows

    cli(s3, "export", "s3://out/run/pairs", "--format", "lance", "--join-scenes", "s3://out/run/scenes",
        "--out", "s3://out/lance", "--samples-per-shard", 100)
    got = s3.objects("out", "lance")
    record = json.loads(got["_export.json"])
    assert record["format"] == "lance" and sorted(record["files"]) == sorted(k for k in got if k != "_export.json")
    options = {"aws_endpoint": s3.endpoint, "allow_http": "true", "aws_region": "us-east-1",
               "aws_access_key_id": os.environ["AWS_ACCESS_KEY_ID"],
               "aws_secret_access_key": os.environ["AWS_SECRET_ACCESS_KEY"]}
    ds = lance.dataset("s3://out/lance", storage_options=options)  # straight from the bucket
    check_rows(ds.to_table().to_pylist(), joined_rows(local_run / "pairs", local_run / "scenes"))
    again = cli(s3, "export", "s3://out/run/pairs", "--format", "lance", "--out", "s3://out/lance", check=False)
    assert again.returncode == 1 and "--overwrite" in again.stderr
    cli(s3, "export", "s3://out/run/pairs", "--format", "webdataset", "--out", "s3://out/lance", "--overwrite")
    assert not [k for k in s3.objects("out", "lance") if k.split("/")[0] in ("data", "_versions", "_transactions")]


@pytest.mark.parametrize("variable", [True, False])
def test_a_staging_folder_that_cannot_be_written_names_where_it_comes_from(variable, tmp_path, monkeypatch):
    import tempfile

    from occgen import storage

    missing = tmp_path / "no-such-folder"
    if variable:
        monkeypatch.setenv("OCCGEN_STAGING_DIR", str(missing))
    else:
        monkeypatch.delenv("OCCGEN_STAGING_DIR", raising=False)
        monkeypatch.setattr(tempfile, "gettempdir", lambda: str(missing))  # as TMPDIR gives it
    folder = storage.folder("s3://bucket/prefix")
    for stage in (folder.staging, folder.staging_folder):
        with pytest.raises(storage.WriteFailed) as caught:
            stage("shard")
        assert str(missing) in str(caught.value)
        assert ("OCCGEN_STAGING_DIR" if variable else "TMPDIR") in str(caught.value), str(caught.value)
