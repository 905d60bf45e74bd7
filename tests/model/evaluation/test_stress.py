"""`mmcd-model stress`: identities at zero strength, the switching policy, latency, message codecs,
determinism, one-line errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from support import model_fixtures as fx
from typer.testing import CliRunner

from cli.errors import UserError
from cli.model import app
from mmcd_data import schema
from mmcd_model.data import loader
from mmcd_model.data.case_folder import open_split
from mmcd_model.evaluation import evaluate, perturb, reproduce, stress
from mmcd_model.nets import checkpoint as ck
from mmcd_model.training import train

pytestmark = pytest.mark.usefixtures("one_torch_thread")

FRAMES = 8  # per trial: latency 5 reaches back past the trial's start for the first frames
BATCH = 5  # crosses trial boundaries, so a batch mixes trials


@pytest.fixture(scope="module")
def runs(module_tmp_path):
    root = module_tmp_path
    cases = {
        n: fx.write_case(root, n, scenarios=("overtaking", "red_light"), frames=FRAMES)
        for n in "ABCD"
    }
    preset = fx.tiny_preset(root / "tiny.toml", epochs=1)
    fx.fit_teacher_and_student(root, cases["C"], cases["D"], preset)
    train.run(train.fit_config(str(cases["B"]), str(root / "lidar_only"), str(preset)))
    train.run(train.fit_config(str(cases["A"]), str(root / "baseline"), str(preset)))
    return root, cases


def config(root, cases, out="out", **kw) -> stress.StressConfig:
    kw.setdefault("student", str(root / "student" / "best.pt"))
    return stress.StressConfig(
        ckpt=str(root / "teacher" / "best.pt"),
        data=str(cases["C"] / "test"),
        out=str(root / out),
        batch_size=BATCH,
        **kw,
    )


@pytest.fixture(scope="module")
def grid(runs):
    root, cases = runs
    cfg = config(root, cases)
    members, split = stress.load(cfg)
    for m in members:
        m.model.eval()
    return stress.evaluate_grid(cfg, members, split, cfg.perturbations, torch.device("cpu"))


def direct_logits(folder, case_folder, change=None) -> torch.Tensor:
    """Plain forward passes over eval's batches (optionally changed first)."""
    model, ckpt = ck.load_checkpoint(folder / "best.pt")
    model.eval()
    mcfg = ck.model_config_of(ckpt, folder)
    out = []
    with torch.no_grad():
        for batch in loader.eval_batches(
            open_split(case_folder / "test").shards, loader.spec_for(mcfg), BATCH, 0
        ):
            out.append(model(change(batch) if change else batch))
    return torch.cat(out)


ZERO = {
    "lidar_failure": 0.0,
    "dropout": 0.0,
    "pose_translation": 0.0,
    "pose_yaw": 0.0,
    "latency": 0,
    "compression": "float32",
}


def test_zero_strength_of_every_perturbation_is_plain_eval(runs, grid):
    root, cases = runs
    teacher = direct_logits(root / "teacher", cases["C"])
    student = direct_logits(root / "student", cases["D"])  # the student's own case: same images
    for name, zero in ZERO.items():
        assert torch.equal(stress.cell_logits(grid, (name, zero, "model")), teacher), name
        assert torch.equal(stress.cell_logits(grid, (name, zero, "student")), student), name
    # and the metrics of stress.json are those of metrics.json
    result = stress.summary(
        config(root, cases), *stress.load(config(root, cases)), tuple(ZERO), grid
    )
    ev = evaluate.run(
        evaluate.EvalConfig(
            ckpt=str(root / "teacher" / "best.pt"),
            data=str(cases["C"] / "test"),
            out=str(root / "eval.json"),
            batch_size=BATCH,
        )
    )
    for name, zero in ZERO.items():
        point = next(p for p in result["perturbations"][name]["points"] if p["strength"] == zero)
        cell = point["models"]["model"]
        assert cell["overall"] == ev["overall"] and cell["scenarios"] == ev["scenarios"], name
        assert cell["ps_bytes"] == ev["ps_bytes"]


def test_the_strongest_point_of_every_perturbation_changes_the_teacher(grid):
    strongest = {
        "lidar_failure": 1.0,
        "dropout": 1.0,
        "pose_translation": 2.0,
        "pose_yaw": 5.0,
        "latency": 5,
        "compression": "int8",
    }
    clean = stress.cell_logits(grid, ("dropout", 0.0, "model"))
    for name, strength in strongest.items():
        assert not torch.equal(stress.cell_logits(grid, (name, strength, "model")), clean), name


def test_lidar_failure_everywhere_is_the_teacher_with_lidar_masked(runs, grid):
    root, cases = runs

    def no_lidar(batch):
        return {**batch, "lidar_mask": torch.zeros_like(batch["lidar_mask"])}

    masked = direct_logits(root / "teacher", cases["C"], no_lidar)
    assert torch.equal(stress.cell_logits(grid, ("lidar_failure", 1.0, "model")), masked)
    assert not torch.equal(masked, direct_logits(root / "teacher", cases["C"]))  # LiDAR mattered


def test_switching_is_the_teacher_with_lidar_and_the_student_without(grid):
    cell = lambda p, role: stress.cell_logits(grid, ("lidar_failure", p, role))  # noqa: E731
    assert torch.equal(cell(0.0, "switching"), cell(0.0, "model"))
    assert torch.equal(cell(1.0, "switching"), cell(1.0, "student"))
    mixed = cell(0.5, "switching")
    from_teacher = mixed == cell(0.5, "model")
    assert bool((from_teacher | (mixed == cell(0.5, "student"))).all())


def batch_of(cases, n=BATCH):
    split = open_split(cases["C"] / "test")
    spec = loader.SampleSpec(
        True, True, True, 5, (fx.TINY_MODEL["image_size"],) * 2, fx.TINY_MODEL["lidar_points"]
    )
    return next(iter(loader.eval_batches(split.shards, spec, n, 0)))


def test_pose_noise_zero_is_identity_and_never_moves_the_ego(runs):
    _, cases = runs
    batch = batch_of(cases)
    for fn in (perturb.pose_translation, perturb.pose_yaw):
        _, same = fn(0.0, {}, batch, seed=3)
        assert torch.equal(same["lidar_to_ego"], batch["lidar_to_ego"])
        _, moved = fn(2.0, {}, batch, seed=3)
        assert torch.equal(moved["lidar_to_ego"][:, 0], batch["lidar_to_ego"][:, 0])
        assert not torch.allclose(moved["lidar_to_ego"][:, 1:], batch["lidar_to_ego"][:, 1:])

    # common random numbers: twice the σ, twice the offset
    def shift(s):
        return (
            perturb.pose_translation(s, {}, batch, 3)[1]["lidar_to_ego"]
            @ torch.linalg.inv(batch["lidar_to_ego"])
        )[:, 1:, :2, 3]

    assert torch.allclose(shift(1.0), 2 * shift(0.5), atol=1e-4)


def test_draws_depend_on_seed_and_key_only():
    keys = ["a_000001", "b_000002", "c_000003"]
    d = perturb.draws(0, "dropout", keys, (5,), normal=False)
    assert np.array_equal(perturb.draws(0, "dropout", keys[::-1], (5,), normal=False), d[::-1])
    assert np.array_equal(perturb.draws(0, "dropout", keys[1:], (5,), normal=False), d[1:])
    assert not np.array_equal(perturb.draws(1, "dropout", keys, (5,), normal=False), d)
    assert not np.array_equal(perturb.draws(0, "lidar_failure", keys, (5,), normal=False), d)


def test_dropout_loses_collaborators_only(runs):
    _, cases = runs
    batch = batch_of(cases)
    _, all_lost = perturb.dropout(1.0, {}, batch, seed=0)
    assert bool(all_lost["rgb_mask"][:, 0].all()) and not bool(all_lost["rgb_mask"][:, 1:].any())
    assert not bool(all_lost["lidar_mask"][:, 1:].any())
    _, none_lost = perturb.dropout(0.0, {}, batch, seed=0)
    assert torch.equal(none_lost["rgb_mask"], batch["rgb_mask"])


def test_a_link_carries_what_fits_in_a_frame_loses_by_packets_and_delivers_late_ones_stale():
    keys = ["overtaking-0000/000010", "overtaking-0001/000010"]
    present = torch.tensor([[1, 1, 1, 1], [1, 0, 1, 1]], dtype=torch.bool)
    to_ego = torch.eye(4).repeat(2, 4, 1, 1)
    batch = {"key": keys, "rgb_mask": present, "lidar_mask": present, "lidar_to_ego": to_ego}
    now = {"rgb": torch.zeros(2, 4, 3)}
    old_to_ego = to_ego.clone()
    old_to_ego[..., 0, 3] = 1.0
    old = ({"rgb": torch.ones(2, 4, 3)}, {**batch, "lidar_to_ego": old_to_ego})
    # 1500 B at 0.3 Mbit/s: 40 ms a message, 2 a frame; 2 packets of 1400 B
    channel = perturb.Link(0.3, packet_loss=0.0, delay_s=0.03)
    assert channel.capacity(1500) == 2 and channel.packets(1500) == 2
    got, b = perturb.link(channel, 1500, now, batch, 0, old)
    # row 0: collaborators 1, 2 heard (2 arrives at 30 + 80 ms: one frame late), 3 over capacity
    assert b["rgb_mask"].tolist() == [[True, True, True, False], [True, False, True, True]]
    assert got["rgb"][:, :, 0].tolist() == [[0, 0, 1, 0], [0, 0, 0, 1]]  # late: frame t − 1's
    assert b["lidar_to_ego"][0, 2, 0, 3] == 1.0 and b["lidar_to_ego"][0, 1, 0, 3] == 0.0
    lossy = perturb.Link(100.0, packet_loss=0.5)
    assert lossy.message_loss(1500) == 0.75 and lossy.message_loss(400) == 0.5
    _, b = perturb.link(perturb.Link(100.0, packet_loss=1.0), 1500, now, batch, 0, old)
    assert b["rgb_mask"][:, 1:].sum() == 0 and bool(b["rgb_mask"][:, 0].all())  # the ego stays
    dsrc = perturb.LINKS["6 Mbit/s"].facts(9616)  # the float32 message of the cpu sizes
    assert dsrc["collaborators_per_frame"] == 7 and dsrc["packets"] == 7


def test_latency_uses_frame_t_minus_k_placed_from_the_current_ego_pose(runs):
    root, cases = runs
    cfg = config(root, cases, frame_stride=1)
    split = open_split(cases["C"] / "test")
    spec = loader.spec_for(stress.load(cfg)[0][0].mcfg)
    chunks = list(stress.frame_chunks(cfg, split, spec, (0, 1, 5)))
    assert sum(len(c.samples) for c in chunks) == split.n_samples
    for chunk in chunks:
        rows = chunk.samples + chunk.extra
        for i, s in enumerate(chunk.samples):
            trial, frame = schema.parse_sample_key(s["key"])
            for k in (0, 1, 5):
                stale = rows[chunk.stale[k][i]]
                assert (
                    stale["key"] == f"{trial}_{max(frame - k, 0):06d}"
                )  # clamped at the trial's start
    # the stale transform is ego_t⁻¹ · world · collaborator_{t−k}
    chunk = chunks[1]
    batch = loader.collate(chunk.samples)
    older = loader.collate(chunk.samples + chunk.extra)
    index = torch.tensor(chunk.stale[1])
    fields = {k: older[k][index] for k in stress.STALE_KEYS}
    same = index == torch.arange(len(chunk.samples))
    messages = {"rgb": torch.arange(len(chunk.samples) * 5.0).view(-1, 5, 1)}
    stale_messages = {
        "rgb": torch.arange(len(chunk.samples + chunk.extra) * 5.0).view(-1, 5, 1)[index]
    }
    got, b = perturb.latency(messages, batch, stale_messages, fields, same)
    assert torch.equal(got["rgb"][:, 0], messages["rgb"][:, 0])  # the ego's own data is current
    assert torch.equal(got["rgb"][:, 1:], stale_messages["rgb"][:, 1:])
    for i in range(len(chunk.samples)):
        if same[i]:
            assert torch.equal(b["lidar_to_ego"][i], batch["lidar_to_ego"][i])
            continue
        world_cav_then = fields["ego_to_world"][i] @ fields["lidar_to_ego"][i, 1].double()
        expected = torch.linalg.inv(batch["ego_to_world"][i]) @ world_cav_then
        assert torch.allclose(b["lidar_to_ego"][i, 1].double(), expected, atol=1e-4)
        assert not torch.allclose(
            b["lidar_to_ego"][i, 1], batch["lidar_to_ego"][i, 1], atol=1e-3
        )  # things moved


def test_outputs_ps_per_form_and_same_seed_same_bytes(runs):
    root, cases = runs
    names = ("dropout", "compression")
    first = stress.run(config(root, cases, "a", perturbations=names))
    once = (root / "a" / "stress.json").read_bytes()
    stress.run(config(root, cases, "a", perturbations=names))
    assert (root / "a" / "stress.json").read_bytes() == once
    tiny = fx.TINY_MODEL
    rgb, k, d = tiny["rgb_feature_dim"], tiny["keypoints"][-1], tiny["lidar_feature_dim"]
    forms = {p["strength"]: p["models"] for p in first["perturbations"]["compression"]["points"]}
    assert forms["float32"]["model"]["ps_bytes"] == {"rgb": 4 * rgb, "lidar": 4 * k * (d + 3)}
    assert forms["float16"]["model"]["ps_bytes"] == {"rgb": 2 * rgb, "lidar": 2 * k * (d + 3)}
    assert forms["int8"]["model"]["ps_bytes"] == {"rgb": rgb + 8, "lidar": k * d + 8 + k * 3 + 8}
    assert forms["int4"]["model"]["ps_bytes"] == {
        "rgb": -(-rgb // 2) + 8,
        "lidar": -(-k * d // 2) + 8 + k * 3 + 8,  # xyz never coarser than int8
    }
    assert "switching" not in forms["int8"]  # it differs from the model only under LiDAR failure
    assert sorted(p.name for p in (root / "a").iterdir()) == [
        "compression.png",
        "dropout.png",
        "stress-timing.json",
        "stress.json",
        "stress.md",
    ]
    md = (root / "a" / "stress.md").read_text()
    assert "## compression" in md and "| int8 | model |" in md and "overtaking ADR" in md
    linked = stress.run(config(root, cases, "l", perturbations=("link",)))
    six = linked["perturbations"]["link"]["points"][0]
    assert six["strength"] == "6 Mbit/s"
    size = six["models"]["model"]["ps_bytes_total"]
    assert six["models"]["model"]["link"] == perturb.LINKS["6 Mbit/s"].facts(size)
    assert "| 6 Mbit/s | model | " in (root / "l" / "stress.md").read_text()
    other = stress.run(config(root, cases, "c", perturbations=("dropout",), seed=7))
    assert other["config"]["seed"] == 7


def test_bad_arguments_are_one_line_errors(runs):
    root, cases = runs
    with pytest.raises(UserError, match="unknown perturbation 'rain'"):
        config(root, cases, perturbations=("rain",))
    with pytest.raises(UserError, match=r"D/test: the model needs lidar .* wrong case"):
        stress.load(
            stress.StressConfig(
                ckpt=str(root / "teacher" / "best.pt"),
                data=str(cases["D"] / "test"),
                out=str(root / "x"),
            )
        )
    with pytest.raises(UserError, match="a student must be an RGB-only model"):
        stress.load(config(root, cases, student=str(root / "teacher" / "best.pt")))
    with pytest.raises(
        UserError, match="B/test: case B test shards hold no RGB, which the student needs"
    ):
        stress.load(
            stress.StressConfig(
                ckpt=str(root / "lidar_only" / "best.pt"),
                data=str(cases["B"] / "test"),
                out=str(root / "x"),
                student=str(root / "student" / "best.pt"),
            )
        )
    with pytest.raises(UserError, match="--student needs a LiDAR model as --ckpt"):
        stress.load(
            stress.StressConfig(
                ckpt=str(root / "student" / "best.pt"),
                data=str(cases["D"] / "test"),
                out=str(root / "x"),
                student=str(root / "student" / "best.pt"),
            )
        )
    runner = CliRunner()
    res = runner.invoke(
        app,
        [
            "stress",
            "--ckpt",
            str(root / "teacher" / "best.pt"),
            "--data",
            str(cases["C"] / "test"),
            "--out",
            str(root / "x"),
            "--perturbation",
            "rain",
        ],
    )
    assert res.exit_code == 2
    assert res.output.strip().count("\n") == 0 and "unknown perturbation 'rain'" in res.output
    assert not (root / "x").exists()


def test_solo_model_gets_lidar_failure_only():
    assert stress.applicable(tuple(perturb.PERTURBATIONS), collaborative=False) == (
        "lidar_failure",
    )
    assert stress.applicable(("dropout", "latency"), collaborative=True) == ("dropout", "latency")


def test_reproduce_stresses_teacher_with_student_and_the_baseline_then_reuses(runs, capsys):
    root, cases = runs
    out = root / "runs"
    out.mkdir()
    for name, folder in (("C", "teacher"), ("D", "student"), ("A", "baseline")):
        (out / name).symlink_to(root / folder)
    cfg = reproduce.ReproduceConfig(data=str(root), out=str(out), stress=True, stress_stride=2)
    done = reproduce.stress_runs(cfg, reproduce.GRIDS["main"], root / "cases", out, seed=0)
    assert list(done) == ["C", "A"]  # the student goes with its teacher
    assert set(done["C"]["models"]) == {"model", "student"} and set(done["A"]["models"]) == {
        "model"
    }
    assert done["C"]["n_frames"] == 4 * FRAMES // 2 and done["A"]["case"] == "A"
    assert "pose_yaw" in done["A"]["perturbations"]  # collaborative: every perturbation applies
    stamp = (out / "stress" / "C" / "stress.json").stat().st_mtime_ns
    capsys.readouterr()
    again = reproduce.stress_runs(cfg, reproduce.GRIDS["main"], root / "cases", out, seed=0)
    assert "stress on" not in capsys.readouterr().out  # fresh: kept, not rerun
    assert (out / "stress" / "C" / "stress.json").stat().st_mtime_ns == stamp and again == done
