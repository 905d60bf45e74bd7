"""Datasets in object storage (docs/data-contract.md §5), against a real S3 server: moto's
standalone server on 127.0.0.1 (tests/support/s3_server.py), started and stopped for this module, reached
over HTTP by s3fs as any S3 endpoint would be. Nothing here mocks the client.

A dataset written to s3:// ingests, splits, verifies and trains one epoch from there, with the
same manifest and shard bytes as the same sources ingested into a local folder; no credential
appears in any output, file or object; a publish interrupted before its manifest object is
refused by every reader as an incomplete dataset, and a rerun completes it."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from support.model_fixtures import tiny_preset
from support.s3_server import BUCKET, KEY_ID, SECRET  # the `s3` fixture itself: tests/conftest.py
from support.synthetic_trial import make_trial
from typer.testing import CliRunner

from cli.data import app as data_app
from cli.model import app as model_app
from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_data.io import object_store, writer_lock
from mmcd_data.mcap.trial_io import write_trial

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SCENARIOS = ("left_turn", "overtaking")
OUTPUTS: list[str] = []  # every command's stdout + stderr in this module, for the credential check


def invoke(app, args: list[str]):
    res = CliRunner().invoke(app, args)
    OUTPUTS.append(res.output)
    return res


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@pytest.fixture(scope="module")
def world(s3, module_tmp_path):
    """The same sources ingested into s3://BUCKET/ds and into a local folder, both split into case
    A."""
    src = module_tmp_path / "src"
    for scenario in SCENARIOS:
        for i in range(2):
            tid = schema.trial_id(scenario, i)
            write_trial(
                make_trial(n_frames=4, trial_id=tid, scenario=scenario, n_points=64),
                src / schema.TRIAL_FILE.format(trial_id=tid),
            )
    url, local = f"s3://{BUCKET}/ds", module_tmp_path / "local"
    for out in (url, str(local)):
        res = invoke(
            data_app, ["ingest", str(src), "--out", out, "--min-shards", "2", "--no-progress"]
        )
        assert res.exit_code == 0, res.output
        res = invoke(data_app, ["split", out, "--case", "A", "--train", "1", "--test", "1"])
        assert res.exit_code == 0, res.output
    return url, local, src


def objects(fs, url: str) -> dict[str, bytes]:
    remote = object_store.Remote.of(url)
    rels = sorted(object_store.listing(fs, remote))
    got = fs.cat([remote.path(r) for r in rels])  # concurrent requests
    return {rel: got[remote.path(rel)] for rel in rels}


def test_an_s3_dataset_has_the_local_datasets_bytes(s3, world):
    url, local, _ = world
    remote = objects(s3, url)
    assert sha(remote[schema.MANIFEST]) == sha((local / schema.MANIFEST).read_bytes())
    case_manifest = f"{schema.CASES_DIR}/A/{schema.MANIFEST}"
    assert sha(remote[case_manifest]) == sha((local / case_manifest).read_bytes())
    on_disk = object_store.local_files(local)
    assert set(remote) == set(on_disk)  # the writer's lock and temporaries stay local: hidden names
    differ = {rel for rel in remote if remote[rel] != on_disk[rel].read_bytes()}
    # the resolved configs name the output as given: the URL, not a staging folder
    assert differ == {schema.RESOLVED_CONFIG, f"{schema.CASES_DIR}/A/{schema.RESOLVED_CONFIG}"}
    assert json.loads(remote[schema.RESOLVED_CONFIG])["config"]["out"] == url
    assert (
        json.loads(remote[f"{schema.CASES_DIR}/A/{schema.RESOLVED_CONFIG}"])["command"]["dataset"]
        == url
    )


def test_verify_rehashes_the_objects_and_names_a_damaged_one(s3, world):
    url, _, _ = world
    res = invoke(data_app, ["verify", url])
    assert res.exit_code == 0 and res.output.strip() == f"{url}: ok", res.output
    bad = f"s3://{BUCKET}/damaged"
    good = objects(s3, url)
    shard = sorted(rel for rel in good if rel.startswith(f"{schema.SHARDS_DIR}/"))[0]
    damaged = {**good, shard: good[shard][:-1] + b"\x01"}  # the last byte of the tar's zero padding
    s3.pipe(
        {f"{BUCKET}/damaged/{rel}": data for rel, data in damaged.items() if rel != schema.MANIFEST}
    )
    s3.pipe_file(
        f"{BUCKET}/damaged/{schema.MANIFEST}", good[schema.MANIFEST]
    )  # last, as a publish does
    res = invoke(data_app, ["verify", bad])
    assert res.exit_code == 1
    assert (
        f"{bad}/{shard}: sha256" in res.output
        and str(object_store.object_cache_root()) not in res.output
    )


def test_fit_and_eval_read_a_case_folder_from_s3(s3, world, module_tmp_path, monkeypatch):
    url, _, _ = world
    cache = module_tmp_path / "fresh-cache"  # not the one split filled: this run downloads from S3
    monkeypatch.setenv(object_store.CACHE_ENV, str(cache))
    preset = tiny_preset(module_tmp_path / "tiny.toml", epochs=1, batch_size=4)
    run = module_tmp_path / "run"
    res = invoke(
        model_app,
        [
            "fit",
            "--data",
            f"{url}/cases/A",
            "--out",
            str(run),
            "--preset",
            str(preset),
            "--val-trials",
            "0",
            "--device",
            "cpu",
        ],
    )
    assert res.exit_code == 0, res.output
    assert (run / "best.pt").is_file() and list(cache.glob("*/train/*.tar"))
    res = invoke(
        model_app,
        [
            "eval",
            "--ckpt",
            str(run / "best.pt"),
            "--data",
            f"{url}/cases/A/test",
            "--device",
            "cpu",
        ],
    )
    assert res.exit_code == 0, res.output
    metrics = json.loads((run / "metrics.json").read_text())
    assert (
        metrics["data"] == f"{url}/cases/A/test"
        and metrics["case"] == "A"
        and "adr" in json.dumps(metrics)
    )


def test_a_second_read_downloads_only_what_changed(s3, world, monkeypatch):
    url, _, _ = world
    object_store.materialise(url)
    fetched: list[list[str]] = []
    real = object_store.download
    monkeypatch.setattr(
        object_store,
        "download",
        lambda fs, r, rels, folder: (fetched.append(rels), real(fs, r, rels, folder)),
    )
    folder = object_store.materialise(url)
    card = f"{BUCKET}/ds/{schema.DATASET_CARD}"
    s3.pipe_file(card, s3.cat_file(card) + b"\n")
    object_store.materialise(url)
    assert fetched == [[], [schema.DATASET_CARD]]
    assert (folder / schema.DATASET_CARD).read_bytes() == s3.cat_file(card)


def killed(*args):
    raise KeyboardInterrupt


def assert_incomplete(res, url: str) -> None:
    assert (
        res.exit_code == 2
        and res.output.startswith(f"error: {url}")
        and "incomplete dataset" in res.output
    ), res.output


def test_an_interrupted_publish_is_an_incomplete_dataset_until_rerun(
    s3, world, monkeypatch, module_tmp_path
):
    _, _, src = world
    url = f"s3://{BUCKET}/interrupted"
    with monkeypatch.context() as mp:
        mp.setattr(object_store, "put_markers", killed)  # killed once every other object is up
        res = invoke(data_app, ["ingest", str(src), "--out", url, "--no-progress"])
    assert res.exit_code == 130
    remote = object_store.listing(s3, object_store.Remote.of(url))
    assert remote and schema.MANIFEST not in remote
    assert_incomplete(invoke(data_app, ["verify", url]), url)
    assert_incomplete(
        invoke(data_app, ["split", url, "--case", "A", "--train", "1", "--test", "1"]), url
    )
    res = invoke(data_app, ["ingest", str(src), "--out", url, "--no-progress"])
    assert res.exit_code == 0 and "4 unchanged" in res.output, (
        res.output
    )  # resumed from the objects
    assert invoke(data_app, ["verify", url]).exit_code == 0

    with monkeypatch.context() as mp:  # a split killed while publishing: the case and the dataset
        mp.setattr(object_store, "put_markers", killed)
        assert (
            invoke(data_app, ["split", url, "--case", "A", "--train", "1", "--test", "1"]).exit_code
            == 130
        )
    assert_incomplete(
        invoke(model_app, ["fit", "--data", f"{url}/cases/A", "--out", str(module_tmp_path / "x")]),
        f"{url}/cases/A",
    )
    res = invoke(data_app, ["verify", url])  # the dataset's own manifest did not change: it stayed
    assert res.exit_code == 1 and f"{url}/cases/A/{schema.MANIFEST}: missing" in res.output, (
        res.output
    )
    assert (
        invoke(data_app, ["split", url, "--case", "A", "--train", "1", "--test", "1"]).exit_code
        == 0
    )
    assert invoke(data_app, ["verify", url]).exit_code == 0


def test_a_second_writer_is_refused_and_a_gone_writers_lease_taken_over(s3, world):
    _, _, src = world
    url = f"s3://{BUCKET}/leased"
    lease = f"{BUCKET}/leased/{writer_lock.LEASE_OBJECT}"
    s3.pipe_file(
        lease, writer_lock.Holder.me("mmcd-data split").encode()
    )  # a live writer: this process
    res = invoke(data_app, ["ingest", str(src), "--out", url, "--no-progress"])
    assert (
        res.exit_code == 2
        and f"{url} is being written by `mmcd-data split` (pid {os.getpid()}" in res.output
    )
    assert (
        object_store.listing(s3, object_store.Remote.of(url)) == {}
    )  # refused before writing anything
    gone = subprocess.Popen(["true"])
    gone.wait()
    s3.pipe_file(
        lease, dataclasses.replace(writer_lock.Holder.me("mmcd-data ingest"), pid=gone.pid).encode()
    )
    res = invoke(data_app, ["ingest", str(src), "--out", url, "--no-progress"])
    assert res.exit_code == 0 and "took over the writer lease" in res.output, res.output
    assert not s3.exists(lease) and invoke(data_app, ["verify", url]).exit_code == 0


def test_a_lease_is_the_lock_rule_behind_lock_for_with_sigterm_released(s3):
    """The lease of a prefix is held as a lock file is (writer_lock.lock_for): SIGTERM while it
    is held releases it, an unreadable one is refused naming the object, and of two takers of a
    gone holder's lease the one that finds the other's take-over guard is refused."""
    url = f"s3://{BUCKET}/sigterm"
    lease = f"{BUCKET}/sigterm/{writer_lock.LEASE_OBJECT}"
    assert isinstance(writer_lock.lock_for(url), writer_lock.ObjectLease)
    with pytest.raises(writer_lock.Terminated):
        with writer_lock.held(url, "mmcd-data ingest"):
            assert writer_lock.Holder.decode(s3.cat_file(lease)).pid == os.getpid()
            os.kill(os.getpid(), signal.SIGTERM)
    assert not s3.exists(lease)

    s3.pipe_file(lease, b"")
    with pytest.raises(writer_lock.LockHeld, match=f"{url}/{writer_lock.LEASE_OBJECT}: .*delete"):
        writer_lock.lock_for(url).acquire(writer_lock.Holder.me("mmcd-data split"))
    gone = subprocess.Popen(["true"])
    gone.wait()
    dead = dataclasses.replace(writer_lock.Holder.me("mmcd-data ingest"), pid=gone.pid)
    s3.pipe_file(lease, dead.encode())
    s3.pipe_file(lease + ".takeover", writer_lock.Holder.me("mmcd-data split").encode())  # live
    with pytest.raises(writer_lock.LockHeld, match="another writer is taking over the lease"):
        writer_lock.lock_for(url).acquire(writer_lock.Holder.me("mmcd-data split"))
    s3.pipe_file(lease + ".takeover", dead.encode())  # a guard left by a gone taker is cleared
    lock = writer_lock.lock_for(url)
    assert lock.acquire(writer_lock.Holder.me("mmcd-data split")) == dead
    assert not s3.exists(lease + ".takeover")
    lock.release()
    assert not s3.exists(lease)


def test_storage_errors_are_one_line_without_credentials(s3, world):
    res = invoke(data_app, ["verify", "s3://no-such-bucket-mmcd/ds"])
    assert res.exit_code == 2 and res.output.startswith("error: s3://no-such-bucket-mmcd/ds")
    assert len(res.output.strip().splitlines()) == 1
    res = invoke(data_app, ["verify", f"s3://{BUCKET}/nothing-here"])
    assert res.exit_code == 2 and "no such dataset" in res.output
    res = invoke(
        model_app, ["fit", "--data", f"{world[0]}/cases/A", "--out", f"s3://{BUCKET}/runs/x"]
    )
    assert (
        res.exit_code == 2
        and "--out is a local run folder" in res.output
        and not Path("s3:").exists()
    )


def test_no_credential_in_any_output_file_or_object(s3, world, module_tmp_path):
    """Runs last in this module: it reads what every test above printed and wrote."""
    assert len(OUTPUTS) > 10
    files = {
        p: p.read_bytes() for p in module_tmp_path.rglob("*") if p.is_file()
    }  # cards, configs, logs, caches
    stored = objects(s3, world[0])  # the dataset every command above wrote to, its cases included
    assert any(p.suffix == ".pt" for p in files) and any(rel.endswith(".json") for rel in stored)
    for secret in (SECRET, KEY_ID):
        assert not [o for o in OUTPUTS if secret in o]
        assert not [p for p, data in files.items() if secret.encode() in data]
        assert not [rel for rel, data in stored.items() if secret.encode() in data]
    assert object_store.redact(f"key {SECRET}") == "key ***"


def test_urls_and_a_missing_client(monkeypatch):
    assert (
        object_store.is_url("s3://b/p")
        and not object_store.is_url("data/ds")
        and not object_store.is_url("/a/b")
    )
    with pytest.raises(UserError, match="only s3://"):
        object_store.is_url("gs://b/p")
    with pytest.raises(UserError, match="bucket and a prefix"):
        object_store.Remote.of("s3://")
    monkeypatch.setitem(sys.modules, "s3fs", None)  # as if it were not installed
    with pytest.raises(UserError, match=r"pip install -e \.\[s3\]"):
        object_store.filesystem()
    assert object_store.readable_folder(Path("data/ds")) == Path(
        "data/ds"
    )  # local paths need no client
