"""The engines of per-trial work (mmcd_data/io/engine.py, docs/generator.md §10): local processes
and Ray tasks give the same bytes, a failing or crashed task is reported by its item while the
others
land, and a missing Ray is one line saying how to install it.

One Ray instance serves the module (2 CPUs, no dashboard), started by the engine's own
`start_ray`; the commands find it connected and reuse it.
"""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

import pytest
import ray
from support.synthetic_trial import make_trial
from typer.testing import CliRunner

from cli.data import app
from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_data.ingest.dataset import IngestConfig
from mmcd_data.ingest.dataset import run as ingest_run
from mmcd_data.io import engine
from mmcd_data.io.digest import file_digest
from mmcd_data.mcap.trial_io import write_trial

SMALL = [
    "--trials",
    "1",
    "--frames",
    "3",
    "--background",
    "2",
    "--image-size",
    "48x36",
    "--lidar-channels",
    "8",
    "--lidar-azimuths",
    "32",
    "--no-progress",
    "--seed",
    "0",
]


@pytest.fixture(scope="module")
def ray_instance():
    assert engine.start_ray(2, None)
    yield
    ray.shutdown()


def digests(folder: Path, pattern: str) -> dict[str, str]:
    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.glob(pattern))
    }


@pytest.mark.parametrize("name", engine.ENGINES)
def test_a_failing_item_is_reported_and_the_others_land(tmp_path, name, ray_instance):
    files = [tmp_path / "a", tmp_path / "missing", tmp_path / "b"]
    files[0].write_bytes(b"a")
    files[2].write_bytes(b"b")
    got = {d.index: d for d in engine.map_unordered(file_digest, files, 2, name)}
    assert sorted(got) == [0, 1, 2]
    assert got[0].get() == file_digest(files[0]) and got[2].get() == file_digest(files[2])
    assert isinstance(got[1].error, FileNotFoundError) and "missing" in got[1].describe_error()
    ordered = [d.index for d in engine.map_ordered(file_digest, files, 2, name)]
    assert ordered == [0, 1, 2]


def test_a_task_whose_worker_dies_is_reported_while_the_others_land(ray_instance):
    def die_on_zero(x: int) -> int:
        if x == 0:
            os._exit(1)  # the worker process dies, as under the OOM killer
        return x * 10

    got = {d.index: d for d in engine.map_unordered(die_on_zero, [0, 1, 2], 2, "ray")}
    assert got[1].get() == 10 and got[2].get() == 20
    assert isinstance(got[0].error, ray.exceptions.RayError)


def test_generate_on_ray_gives_the_bytes_of_the_local_engine(tmp_path, ray_instance):
    runner = CliRunner()
    for name in engine.ENGINES:
        res = runner.invoke(
            app,
            [
                "generate",
                "--out",
                str(tmp_path / name),
                "--scenario",
                "all",
                "--workers",
                "2",
                "--engine",
                name,
                *SMALL,
            ],
        )
        assert res.exit_code == 0, res.output
    local, on_ray = digests(tmp_path / "local", "*.mcap"), digests(tmp_path / "ray", "*.mcap")
    assert len(local) == len(schema.GROUND_SCENARIOS) and local == on_ray


def test_ingest_on_ray_gives_the_dataset_of_the_local_engine(tmp_path, ray_instance):
    for i in range(3):
        t = make_trial(
            n_frames=3,
            agents=("ego", "cav1"),
            trial_id=schema.trial_id("overtaking", i),
            scenario="overtaking",
            hazard=True,
        )
        write_trial(t, tmp_path / "src" / f"{t.info.trial_id}.mcap")
    for name in engine.ENGINES:
        ingest_run(
            IngestConfig(
                sources=(str(tmp_path / "src"),),
                out=str(tmp_path / name),
                workers=2,
                engine=name,
                progress=False,
            )
        )
    for pattern in (schema.MANIFEST, "shards/*.tar", "trials/*.mcap", schema.QUARANTINE):
        local = digests(tmp_path / "local", pattern)
        assert local and local == digests(tmp_path / "ray", pattern), pattern


def test_without_ray_the_engine_says_how_to_install_it(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    with pytest.raises(UserError, match=r"pip install -e \.\[ray\]"):
        list(engine.map_unordered(file_digest, [tmp_path, tmp_path], 2, "ray"))
    with pytest.raises(UserError, match=r"pip install -e \.\[ray\]"):
        IngestConfig(sources=(str(tmp_path),), out=str(tmp_path / "ds"), engine="ray")
    res = CliRunner().invoke(
        app, ["generate", "--out", str(tmp_path / "trials"), "--engine", "ray", *SMALL]
    )
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert res.exit_code == 2 and len(lines) == 1 and "pip install -e .[ray]" in lines[0], (
        res.output
    )
    assert not (tmp_path / "trials").exists() and not (tmp_path / "ds").exists()


def test_bad_engine_options_are_one_line_errors(tmp_path):
    with pytest.raises(UserError, match="expected one of local, ray"):
        IngestConfig(sources=(), out=str(tmp_path), engine="spark")
    res = CliRunner().invoke(
        app, ["generate", "--out", str(tmp_path), "--ray-address", "auto", *SMALL]
    )
    assert res.exit_code == 2 and "--ray-address needs --engine ray" in res.output
