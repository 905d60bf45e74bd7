"""Defaults written once: options the user leaves out give the config dataclass's defaults.

`--progress/--no-progress` is the one option whose default is not a config field's: left out, it
is whether stderr is a terminal (docs/cli.md §4), which under CliRunner it is not."""

from __future__ import annotations

import dataclasses

from typer.testing import CliRunner

from cli.data import app
from mmcd_data.ingest.dataset import IngestConfig
from mmcd_data.probe import learnability as probe_module
from mmcd_data.sim import generate as generate_module

runner = CliRunner()


def _captured(monkeypatch, module, args):
    seen = {}

    def fake_run(cfg):
        seen["cfg"] = cfg
        raise SystemExit(0)

    monkeypatch.setattr(module, "run", fake_run)
    runner.invoke(app, args)
    return seen["cfg"]


def test_ingest_without_options_is_ingest_configs_defaults(monkeypatch, tmp_path):
    import cli.data_ingest

    cfg = _captured(
        monkeypatch, cli.data_ingest, ["ingest", str(tmp_path), "--out", str(tmp_path / "ds")]
    )
    assert cfg == IngestConfig(sources=(str(tmp_path),), out=str(tmp_path / "ds"), progress=False)


def test_generate_without_options_is_generate_configs_defaults(monkeypatch, tmp_path):
    cfg = _captured(
        monkeypatch, generate_module, ["generate", "--out", str(tmp_path), "--workers", "2"]
    )
    assert cfg == generate_module.GenerateConfig(out=tmp_path, progress=False)


def test_generate_options_reach_the_config(monkeypatch, tmp_path):
    cfg = _captured(
        monkeypatch,
        generate_module,
        [
            "generate",
            "--out",
            str(tmp_path),
            "--trials",
            "3",
            "--lidar-azimuths",
            "64",
            "--image-size",
            "64x48",
        ],
    )
    assert (cfg.trials, cfg.lidar.azimuths, cfg.camera.width, cfg.camera.height) == (3, 64, 64, 48)
    default = generate_module.GenerateConfig(out=tmp_path)
    assert cfg.lidar == dataclasses.replace(default.lidar, azimuths=64)


def test_probe_without_options_is_probe_configs_defaults(monkeypatch, tmp_path):
    cfg = _captured(monkeypatch, probe_module, ["probe", str(tmp_path)])
    assert cfg == probe_module.ProbeConfig(dataset=str(tmp_path))  # a str: s3:// stays a URL


def test_progress_flags_reach_the_configs_that_carry_them(monkeypatch, tmp_path):
    import cli.data_ingest

    for flag, shown in (("--progress", True), ("--no-progress", False)):
        gen = _captured(monkeypatch, generate_module, ["generate", "--out", str(tmp_path), flag])
        ing = _captured(
            monkeypatch, cli.data_ingest, ["ingest", str(tmp_path), "--out", str(tmp_path), flag]
        )
        assert gen.progress is shown and ing.progress is shown
