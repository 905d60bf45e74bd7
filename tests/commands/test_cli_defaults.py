"""Defaults written once: options the user leaves out give the config dataclass's defaults (for
`mmcd-model fit`, the preset's settings and FitConfig's defaults).

`--progress/--no-progress` is the one option whose default is not a config field's: left out, it
is whether stderr is a terminal (docs/cli.md §4), which under CliRunner it is not."""

from __future__ import annotations

import dataclasses

from support import model_fixtures as fx
from typer.testing import CliRunner

from cli.data import app
from cli.model import app as model_app
from mmcd_data.ingest import dataset as ingest_module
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
    cfg = _captured(
        monkeypatch, ingest_module, ["ingest", str(tmp_path), "--out", str(tmp_path / "ds")]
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
    for flag, shown in (("--progress", True), ("--no-progress", False)):
        gen = _captured(monkeypatch, generate_module, ["generate", "--out", str(tmp_path), flag])
        ing = _captured(
            monkeypatch, ingest_module, ["ingest", str(tmp_path), "--out", str(tmp_path), flag]
        )
        assert gen.progress is shown and ing.progress is shown


def _fit_captured(monkeypatch, args):
    from mmcd_model.families import dispatch

    seen = {}
    monkeypatch.setattr(dispatch, "fit", lambda cfg: seen.setdefault("cfg", cfg))
    res = runner.invoke(model_app, ["fit", *args])
    assert res.exit_code == 0, res.output
    return seen["cfg"]


def test_fit_without_options_is_the_presets_settings_and_fit_configs_defaults(
    monkeypatch, tmp_path
):
    from mmcd_model.training.presets import fit_config

    case, preset, out = fx.write_case(tmp_path, "A"), fx.tiny_preset(tmp_path / "t.toml"), "run"
    cfg = _fit_captured(monkeypatch, ["--data", str(case), "--out", out, "--preset", str(preset)])
    assert cfg == fit_config(str(case), out, str(preset))


def test_fit_options_and_settings_reach_their_fields_of_the_tree(monkeypatch, tmp_path):
    case, preset = fx.write_case(tmp_path, "A"), fx.tiny_preset(tmp_path / "t.toml")
    cfg = _fit_captured(
        monkeypatch,
        [
            *("--data", str(case), "--out", "run", "--preset", str(preset)),
            *("--set", "kd.alpha=0.25", "--set", "aux.cell=1", "--set", "aml.rounds=3"),
            *("--epochs", "3", "--val-trials", "1", "--loader-workers", "2", "--seed", "5"),
            *("--brake-weight", "balanced"),
        ],
    )
    assert (cfg.kd.alpha, cfg.train.aux.cell, cfg.aml.rounds) == (0.25, 1.0, 3)
    assert (cfg.train.epochs, cfg.train.val_trials, cfg.train.workers) == (3, 1, 2)
    assert (cfg.seed, cfg.train.brake_weight) == (5, "balanced")
