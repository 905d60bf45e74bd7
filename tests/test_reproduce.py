"""`mmcd-model reproduce --grid main`: three runs, a table of what was measured, reuse on rerun."""

from __future__ import annotations

import json

import pytest
import torch

import model_fixtures as fx
from cli.errors import UserError
from mmcd_model import reproduce


# One intra-op thread (tests/conftest.py): on a shared 2-core runner more threads spin.
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_main_grid_table_and_reuse(tmp_path, capsys):
    for name in ("A", "C", "D", "C-solo"):
        fx.write_case(tmp_path / "ds", name, trials=1, frames=8)
    preset = fx.tiny_preset(tmp_path / "tiny.toml", epochs=1)
    cfg = reproduce.ReproduceConfig(data=str(tmp_path / "ds"), out=str(tmp_path / "runs"), preset=str(preset))
    summary = reproduce.run(cfg)
    assert list(summary["runs"]) == ["C", "D", "A", "C-solo"]
    tiny = fx.TINY_MODEL
    assert summary["runs"]["D"]["ps_bytes"] == {"rgb": 4 * tiny["rgb_feature_dim"]}
    assert summary["runs"]["C"]["ps_bytes_total"] == 4 * tiny["rgb_feature_dim"] + 4 * tiny["keypoints"][-1] * (
        tiny["lidar_feature_dim"] + 3)
    # the paper-size message, measured on a real frame: 256 float32 and 128 × (128 + 3) float32
    assert summary["paper_size_ps_bytes"] == {"lidar": 128 * 131 * 4, "rgb": 1024}
    md = (tmp_path / "runs" / "results.md").read_text()
    assert "| Case D (KD student) | yes | RGB + LiDAR | RGB |" in md
    assert "overtaking ADR" in md and "65.5 KiB" in md
    saved = json.loads((tmp_path / "runs" / "results.json").read_text())
    assert saved["runs"]["A"]["overall"] == summary["runs"]["A"]["overall"]
    stamps = {n: (tmp_path / "runs" / n / "best.pt").stat().st_mtime_ns for n in ("A", "C", "D", "C-solo")}
    capsys.readouterr()
    again = reproduce.run(cfg)  # everything is finished: nothing is trained or evaluated again
    assert "eval on" not in capsys.readouterr().out
    assert {n: (tmp_path / "runs" / n / "best.pt").stat().st_mtime_ns for n in stamps} == stamps
    assert again["runs"]["C"]["overall"] == summary["runs"]["C"]["overall"]


def test_seeds_give_mean_and_std_beside_the_paper(tmp_path):
    for name in ("A", "C", "D", "C-solo"):
        fx.write_case(tmp_path / "ds", name, scenarios=("overtaking",), trials=1, frames=4)
    preset = fx.tiny_preset(tmp_path / "tiny.toml", epochs=1)
    cfg = reproduce.ReproduceConfig(data=str(tmp_path / "ds"), out=str(tmp_path / "runs"), preset=str(preset),
                                    seeds=(0, 1))
    summary = reproduce.run(cfg)
    for seed in (0, 1):
        per_seed = json.loads((tmp_path / "runs" / f"seed-{seed}" / "results.json").read_text())
        assert per_seed["seed"] == seed
    c = summary["runs"]["C"]["overall"]["ir"]
    assert len(c["values"]) == 2 and c["mean"] == pytest.approx(sum(c["values"]) / 2)
    md = (tmp_path / "runs" / "results.md").read_text()
    assert "overtaking ADR" in md and " ± " in md and "(0.960)" in md  # the paper's MMCD overtaking ADR
    with pytest.raises(ValueError, match="seeds must be distinct"):
        reproduce.ReproduceConfig(data="x", seeds=(1, 1))


def test_missing_case_folder_names_the_split_command(tmp_path):
    fx.write_case(tmp_path / "ds", "C")
    with pytest.raises(UserError, match=r"no case folder A, C-solo, D; run `mmcd-data split"):
        reproduce.run(reproduce.ReproduceConfig(data=str(tmp_path / "ds"), out=str(tmp_path / "runs")))
