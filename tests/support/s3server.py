"""A real S3-compatible HTTP server on 127.0.0.1 for the tests: moto's threaded server, with IAM
authentication switched on once its users exist, so that wrong credentials and a read-only user
are refused as a store refuses them."""

from __future__ import annotations

import json
import os
from contextlib import contextmanager


class S3Server:
    """moto's server on a free port, with two users: ``rw`` (every S3 action) and ``writer`` (reads
    every bucket, writes only the bucket ``out``); any other name gets keys the server does not
    know.  :attr:`env` is the environment of a process that uses it as ``rw``."""

    def __init__(self):
        import logging

        from moto.server import ThreadedMotoServer

        logging.getLogger("werkzeug").setLevel(logging.ERROR)  # no line per request

        self._server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
        self._server.start()
        host, self.port = self._server.get_host_and_port()
        self.endpoint = f"http://{host}:{self.port}"
        base = {"AWS_ENDPOINT_URL": self.endpoint, "AWS_DEFAULT_REGION": "us-east-1", "AWS_EC2_METADATA_DISABLED": "true"}
        import urllib.request

        import moto.settings

        # moto's stores live in this process: a server started after another begins empty, and
        # unauthenticated until its users exist
        moto.settings.INITIAL_NO_AUTH_ACTION_COUNT = float("inf")
        urllib.request.urlopen(urllib.request.Request(f"{self.endpoint}/moto-api/reset", method="POST")).read()
        with _environ(dict(base, AWS_ACCESS_KEY_ID="setup", AWS_SECRET_ACCESS_KEY="setup")):
            import boto3

            iam = boto3.client("iam")
            read = {"Effect": "Allow", "Action": ["s3:GetObject", "s3:ListBucket", "s3:ListAllMyBuckets",
                                                  "s3:GetBucketLocation"], "Resource": "*"}
            self.keys = {
                "rw": self._user(iam, "rw", [{"Effect": "Allow", "Action": "s3:*", "Resource": "*"}]),
                # reads everything, writes the bucket "out" only
                "writer": self._user(iam, "writer", [read, {"Effect": "Allow", "Action": ["s3:PutObject", "s3:DeleteObject"],
                                                            "Resource": "arn:aws:s3:::out/*"}]),
            }
        moto.settings.INITIAL_NO_AUTH_ACTION_COUNT = 0  # from now on every request is authenticated
        self.base = base

    @staticmethod
    def _user(iam, name, statements):
        iam.create_user(UserName=name)
        iam.put_user_policy(UserName=name, PolicyName="s3", PolicyDocument=json.dumps(
            {"Version": "2012-10-17", "Statement": statements}))
        key = iam.create_access_key(UserName=name)["AccessKey"]
        return key["AccessKeyId"], key["SecretAccessKey"]

    def env(self, user: str = "rw") -> dict:
        key, secret = self.keys[user] if user in self.keys else ("AKIAWRONGWRONGWRONG0", "wrong")
        return dict(self.base, AWS_ACCESS_KEY_ID=key, AWS_SECRET_ACCESS_KEY=secret)

    def client(self, user: str = "rw"):
        import boto3

        env = self.env(user)
        return boto3.client("s3", endpoint_url=self.endpoint, region_name="us-east-1",
                            aws_access_key_id=env["AWS_ACCESS_KEY_ID"], aws_secret_access_key=env["AWS_SECRET_ACCESS_KEY"])

    def objects(self, bucket: str, prefix: str = "") -> dict[str, bytes]:
        """Every object under ``prefix``, by its name below it, with its bytes."""
        c = self.client()
        out = {}
        for page in c.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix):
            for o in page.get("Contents", []):
                out[o["Key"][len(prefix):].lstrip("/")] = c.get_object(Bucket=bucket, Key=o["Key"])["Body"].read()
        return out

    def upload(self, local, bucket: str, prefix: str) -> None:
        from pathlib import Path

        c = self.client()
        for p in sorted(Path(local).rglob("*")):
            if p.is_file():
                c.put_object(Bucket=bucket, Key=f"{prefix}/{p.relative_to(local).as_posix()}", Body=p.read_bytes())

    def stop(self) -> None:
        self._server.stop()

    def restart(self) -> None:
        """Start the server again on the same port; what it stored is kept (it lives in this process)."""
        from moto.server import ThreadedMotoServer

        self._server = ThreadedMotoServer(ip_address="127.0.0.1", port=self.port, verbose=False)
        self._server.start()


@contextmanager
def _environ(values: dict):
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
