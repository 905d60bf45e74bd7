"""Two gloo processes (torchrun) train the same weights as one process, within float tolerance.

Why they can match: the data order depends only on (seed, epoch) and a global batch is one chunk per
slot (mmcd_model/training/train_order.py). One process with 2 chunks has 2 slots, and runs the
forward/backward per chunk and averages the gradients; two ranks with 1 chunk each have the same 2
slots, and DistributedDataParallel averages their gradients. BatchNorm normalises each chunk alone
in both. What differs is the order of float additions (all-reduce vs accumulation), which Adam can
amplify where a gradient is near zero; the tolerance is 1e-5 on every parameter after 12 steps
(measured here: 0.0, the two runs end bitwise equal on CPU).
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from support import model_fixtures as fx

from mmcd_model.nets import checkpoint as ck
from mmcd_model.training import train

TOLERANCE = 1e-5


# One intra-op thread (tests/conftest.py): on a shared 2-core runner more threads spin.
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_two_process_gloo_run_matches_one_process(tmp_path):
    case = fx.write_case(tmp_path, "A", per_shard=2)
    preset = fx.tiny_preset(tmp_path / "tiny.toml", epochs=2)
    train.run(train.fit_config(str(case), str(tmp_path / "one"), str(preset), chunks=2))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.getcwd()}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        "-m",
        "cli.model",
        "fit",
        "--data",
        str(case),
        "--out",
        str(tmp_path / "two"),
        "--preset",
        str(preset),
        "--device",
        "cpu",
    ]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    one = ck.read_checkpoint(tmp_path / "one" / "last.pt")
    two = ck.read_checkpoint(tmp_path / "two" / "last.pt")
    assert one["step"] == two["step"] == 12
    assert one["config"]["slots"] == two["config"]["slots"] == 2
    params = [
        k for k in one["model"] if "running" not in k and "num_batches" not in k
    ]  # BN buffers differ
    worst = max(float((one["model"][k] - two["model"][k]).abs().max()) for k in params)
    assert worst < TOLERANCE
    moved = ck.read_checkpoint(tmp_path / "one" / "best.pt")["metrics"]["history"]
    assert (
        [r["samples"] for r in moved]
        == [r["samples"] for r in two["metrics"]["history"]]
        == [24, 24]
    )
    h1, h2 = one["metrics"]["history"], two["metrics"]["history"]
    assert abs(h1[-1]["loss"] - h2[-1]["loss"]) < 1e-4
