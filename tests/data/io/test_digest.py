"""The one file digest (mmcd_data/io/digest.py)."""

import hashlib

from mmcd_data.io.digest import CHUNK, file_digest


def test_file_digest_streams_over_chunks(tmp_path):
    data = bytes(range(256)) * (CHUNK // 256 * 2 + 3)  # more than two chunks, not a whole number
    path = tmp_path / "f.bin"
    path.write_bytes(data)
    assert file_digest(path) == (hashlib.sha256(data).hexdigest(), len(data))


def test_file_digest_of_an_empty_file(tmp_path):
    (tmp_path / "e").write_bytes(b"")
    assert file_digest(tmp_path / "e") == (hashlib.sha256(b"").hexdigest(), 0)
