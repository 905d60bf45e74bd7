"""A real S3 server for the tests of datasets in object storage (docs/data-contract.md §5): moto's
standalone server on 127.0.0.1, started and stopped per test module, reached over HTTP by s3fs as
any S3 endpoint would be. Nothing mocks the client.

tests/conftest.py offers the fixture `s3` to every module: it yields the s3fs filesystem, with one
bucket (`BUCKET`), dummy credentials and a cache folder of its own set in the environment for
that module only; moto is imported only when a module asks for it.
"""

from __future__ import annotations

import logging
import socket
import urllib.request

import pytest

from mmcd_data.io import object_store

BUCKET = "mmcd-test"
KEY_ID = "MMCDTESTKEYID0000000"
SECRET = "mmcd-test-secret-3c1f7e9a2b"  # tests grep their outputs for it


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def s3(module_tmp_path):
    """A running S3 server with one bucket; dummy credentials in this module's environment only."""
    from moto.server import ThreadedMotoServer  # imported here: the other modules need no moto

    port = free_port()
    logging.getLogger("werkzeug").setLevel(
        logging.ERROR
    )  # one access-log line per request otherwise
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    # moto keeps its buckets in process-wide state that outlives a server: a second module on the
    # same pytest worker would find the first one's bucket and objects. Its reset API clears it.
    reset = f"http://127.0.0.1:{port}/moto-api/reset"
    urllib.request.urlopen(urllib.request.Request(reset, method="POST"), timeout=30).close()
    with pytest.MonkeyPatch.context() as mp:
        for name in ("AWS_PROFILE", "AWS_SESSION_TOKEN", "AWS_ENDPOINT_URL", "AWS_CONFIG_FILE"):
            mp.delenv(name, raising=False)
        mp.setenv("AWS_ACCESS_KEY_ID", KEY_ID)
        mp.setenv("AWS_SECRET_ACCESS_KEY", SECRET)
        mp.setenv("AWS_DEFAULT_REGION", "us-east-1")
        mp.setenv("AWS_ENDPOINT_URL_S3", f"http://127.0.0.1:{port}")
        mp.setenv("AWS_SHARED_CREDENTIALS_FILE", str(module_tmp_path / "no-credentials-file"))
        mp.setenv(object_store.CACHE_ENV, str(module_tmp_path / "cache"))
        fs = object_store.filesystem()
        fs.mkdir(BUCKET)
        yield fs
    server.stop()
