"""The collaborator message: the codec's bytes, the layout a model sends, training with the codec in
the loop, and a model scored on what the ego decoded (mmcd_model.nets.message; docs/model.md §2,
"The collaborator message").
"""

import hashlib

import pytest
import torch
from support import model_fixtures as fx

from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_model.evaluation import evaluate
from mmcd_model.nets import checkpoint as ck
from mmcd_model.nets import lidar, message, message_codec
from mmcd_model.nets.config import ModelConfig
from mmcd_model.nets.model import build_model
from mmcd_model.training import train
from mmcd_model.training.presets import load_preset, sizes_of

COMPACT = dict(  # every switch on
    message_tokens=8,
    message_lidar_dim=8,
    message_rgb_dim=16,
    message_codec="int8",
    message_pose="float16",
)
SMALL = dict(image_size=32, lidar_points=64, keypoints=(32, 16), lidar_neighbors=8, view_pose=True)


def batch_of(b: int = 2, v: int = 3, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    to_ego = torch.eye(4).repeat(b, v, 1, 1)
    to_ego[:, 1:, 0, 3] = 12.5 * torch.rand(b, v - 1, generator=g)  # collaborators ahead
    return {
        "rgb": torch.randn(b, v, 3, 32, 32, generator=g),
        "rgb_mask": torch.tensor([[1, 1, 0], [1, 1, 1]], dtype=torch.bool)[:b, :v],
        "lidar": torch.randn(b, v, 64, 4, generator=g) * 10,
        "lidar_mask": torch.tensor([[1, 0, 1], [1, 1, 1]], dtype=torch.bool)[:b, :v],
        "lidar_to_ego": to_ego,
    }


@pytest.mark.parametrize("codec", message_codec.CODECS)
@pytest.mark.parametrize("scale", [1e-3, 1.0, 150.0])
def test_codec_decodes_within_its_bound_and_its_size_is_the_bytes_sent(codec, scale):
    x = torch.randn(64, 35, generator=torch.Generator().manual_seed(1)) * scale
    payload = message_codec.encode(x, codec)
    back = message_codec.decode(payload, codec, tuple(x.shape))
    assert bool(((back - x).abs() <= message_codec.error_bound(x, codec)).all())
    n = x.numel()
    sizes = {"float32": 4 * n, "float16": 2 * n, "int8": n + 8, "int4": n // 2 + 8}
    assert len(payload) == sizes[codec] == message_codec.size(codec, n)
    if codec == "float32":
        assert torch.equal(back, x)
    if codec in message_codec.LEVELS:  # the bound is tight: half a step over the range
        step = float(x.max() - x.min()) / message_codec.LEVELS[codec]
        assert float((back - x).abs().max()) > 0.25 * step


def test_int4_packs_two_codes_a_byte_and_an_odd_count_pads_the_last():
    x = torch.tensor([0.0, 15.0, 1.0, 14.0, 15.0])  # lo 0, scale 1: the codes are the values
    payload = message_codec.encode(x, "int4")
    assert payload[8:] == bytes([0x0 | 0xF << 4, 0x1 | 0xE << 4, 0xF])
    assert torch.equal(message_codec.decode(payload, "int4", (5,)), x)


def test_codec_refuses_bad_input():
    with pytest.raises(ValueError, match="unknown message codec 'int2'"):
        message_codec.encode(torch.zeros(3), "int2")
    with pytest.raises(ValueError, match="NaN or inf"):
        message_codec.encode(torch.tensor([1.0, float("nan")]), "int8")
    with pytest.raises(ValueError, match="is 11 B, got 10 B"):
        message_codec.decode(b"\0" * 10, "int8", (3,))
    constant = torch.full((4,), 2.5)  # scale 0: exact
    for codec in ("int8", "int4"):
        payload = message_codec.encode(constant, codec)
        assert torch.equal(message_codec.decode(payload, codec, (4,)), constant)


@pytest.mark.parametrize("codec", ["float16", "int8", "int4"])
def test_training_rounds_as_the_codec_and_passes_the_gradient_straight_through(codec):
    x = (torch.randn(3, 2, 16, 5, generator=torch.Generator().manual_seed(2)) * 30).requires_grad_()
    coded = message_codec.fake_quantize(x, codec, dims=2)  # one tensor per (3, 2) index
    for i in range(3):
        for j in range(2):
            payload = message_codec.encode(x[i, j], codec)
            assert torch.equal(coded[i, j], message_codec.decode(payload, codec, (16, 5)))
    coded.sum().backward()
    assert torch.equal(x.grad, torch.ones_like(x))


def test_the_papers_message_is_its_raw_float32_buffers():
    sizes = sizes_of(load_preset("paper").model)
    layout = message.layout_of(ModelConfig.for_case(schema.case("C"), **sizes))
    assert layout.sizes() == {"rgb": 1024, "lidar": 128 * 131 * 4}  # 1.0 KiB + 65.5 KiB
    assert not build_model(ModelConfig.for_case(schema.case("C"), **sizes)).message.lossy


@pytest.mark.parametrize(
    ("preset", "case", "digest"),
    [
        ("paper", "C", "a6e7cad265446d86"),
        ("paper", "B", "3e47a6519c5e1fc2"),
        ("cpu", "C", "4f7c35e3f209e111"),
    ],
)
def test_the_default_message_builds_the_same_model_as_before_it_had_switches(preset, case, digest):
    """Initial weights at seed 0, hashed (names and bytes) from the code before the message's
    switches existed: with them off nothing is built and no random number is drawn (the cpu
    preset's sizes with its message switches at their defaults)."""
    torch.manual_seed(0)
    sizes = sizes_of(load_preset(preset).model)
    sizes = {k: v for k, v in sizes.items() if not k.startswith("message_")}
    model = build_model(ModelConfig.for_case(schema.case(case), **sizes))
    h = hashlib.sha256()
    for name, tensor in model.state_dict().items():
        h.update(name.encode())
        h.update(tensor.numpy().tobytes())
    assert h.hexdigest()[:16] == digest


def test_a_compact_message_has_the_size_its_layout_says_and_over_budget_is_refused():
    cfg = ModelConfig(**SMALL, **COMPACT)
    layout = message.layout_of(cfg)
    # pose 4 float16; rgb 16 int8 + lo/scale; 8 keypoints: 8 × 8 int8 features, 8 × 3 int8 xyz
    assert layout.sizes() == {"pose": 8, "rgb": 16 + 8, "lidar": 64 + 8 + 24 + 8}
    assert message.layout_of(ModelConfig(**SMALL, **COMPACT | {"message_codec": "int4"})).sizes()[
        "lidar"
    ] == (32 + 8 + 24 + 8)  # features in nibbles, xyz never coarser than int8
    ModelConfig(**SMALL, **COMPACT, message_budget=layout.bytes)  # exactly at the budget: fine
    with pytest.raises(UserError, match=r"message is 136 B \(pose 8 B, rgb 24 B, lidar 104 B\), "):
        ModelConfig(**SMALL, **COMPACT, message_budget=100)
    with pytest.raises(UserError, match="message_tokens must be between 0 \\(all\\) and 16"):
        ModelConfig(**SMALL, message_tokens=17)
    with pytest.raises(UserError, match="message_codec must be one of"):
        ModelConfig(**SMALL, message_codec="int2")


def test_ps_is_the_length_of_the_bytes_and_they_decode_to_what_the_ego_was_scored_on(monkeypatch):
    torch.manual_seed(0)
    model = build_model(ModelConfig(**SMALL, **COMPACT)).eval()
    batch = batch_of()
    sent = model.collaborator_message(batch, agent=1, sample=1)
    payload = model.message_bytes(sent)
    assert len(payload) == model.message.layout.bytes == 8 + 24 + 104
    assert evaluate.collaborator_message(model, batch)["sizes"] == {
        "pose": 8,
        "rgb": 24,
        "lidar": 104,
    }
    decoded = model.message.layout.decode(payload)
    assert torch.equal(decoded["pose"], message.quantize_pose(sent["pose"], "float16"))

    received = {}
    receive = model.message.receive
    monkeypatch.setattr(
        model.message, "receive", lambda m: received.update(m) or receive(m), raising=False
    )
    with torch.no_grad():
        model(batch)
        as_sent = model.encode(batch)
    # what the ego's side got from agent 1 of sample 1 is exactly what its bytes decode to
    layout = model.message.layout

    def sent_by(messages, m, b, v):  # the message a slot holds, as sent: (r,) or (k, d + 3)
        carrying = layout.carrying(m)
        return carrying.join(m, carrying.cut(m, messages[m][b, v]))

    one = {"pose": sent["pose"], **{m: sent_by(as_sent, m, 1, 1) for m in ("rgb", "lidar")}}
    decoded = layout.decode(model.message_bytes(one))
    for m in ("rgb", "lidar"):
        assert torch.equal(sent_by(received, m, 1, 1), decoded[m]), m
        assert not torch.equal(sent_by(received, m, 1, 1), one[m]), m  # int8 rounded it
    assert not bool(received["rgb"][1, 1, 16:].any())  # a slot beyond the sent values: zeros
    assert not bool(received["lidar"][1, 1, 8:].any())  # beyond the sent keypoints: zeros
    # the ego's own features never cross the link and are never narrowed
    assert torch.equal(received["lidar"][0, 0], as_sent["lidar"][0, 0])
    assert bool(received["lidar"][0, 0, 8:, :-3].any()) and bool(received["rgb"][0, 0, 16:].any())


def test_a_collaborators_keypoints_beyond_the_message_are_never_anyones_neighbour():
    torch.manual_seed(0)
    model = build_model(ModelConfig(**SMALL, **COMPACT)).eval()
    batch = batch_of()
    with torch.no_grad():
        messages = model.encode(batch)
        base = model.decide(messages, batch)
        junk = {**messages, "lidar": messages["lidar"].clone()}
        junk["lidar"][:, 1:, 8:] = 1e3  # rows a collaborator never sent
        assert torch.equal(model.decide(junk, batch), base)


def test_a_solo_model_computes_as_without_the_message_steps_which_say_what_it_would_send():
    batch = {k: v[:, :1] for k, v in batch_of().items()}
    out = {}
    for name, switches in (("plain", {}), ("compact", COMPACT)):
        torch.manual_seed(0)
        model = build_model(ModelConfig(**SMALL, **switches, collaborative=False)).train()
        logits = model(batch)
        logits.sum().backward()
        out[name] = (logits, {k: p.grad for k, p in model.named_parameters() if p.grad is not None})
        if name == "compact":  # the message it would send: the compact one
            assert len(model.message_bytes(model.collaborator_message(batch, 0, 0))) == 136
    assert torch.equal(out["plain"][0], out["compact"][0])
    assert out["plain"][1].keys() == out["compact"][1].keys()  # the steps get no gradient
    assert all(torch.equal(g, out["compact"][1][k]) for k, g in out["plain"][1].items())


@pytest.mark.parametrize(
    ("squeeze", "choice"), [(s, "score") for s in message.SQUEEZES] + [("linear", "pool")]
)
def test_the_switches_learn_through_the_link(squeeze, choice):
    torch.manual_seed(0)
    cfg = ModelConfig(**SMALL, **COMPACT, message_squeeze=squeeze, message_token_choice=choice)
    model = build_model(cfg).train()
    model(batch_of()).sum().backward()
    tokens = "tokens.score" if choice == "score" else "tokens.down.from_features"
    names = [tokens, "rgb.send", "rgb.receive", "lidar.send", "lidar.receive"]
    if squeeze == "mlp":  # its last layer starts at zero, so only it has a gradient at first
        names += ["rgb.refine.2", "lidar.refine.2"]
    for name in names:
        weight = model.message.get_submodule(name).weight
        assert weight.grad is not None and float(weight.grad.abs().sum()) > 0, name


@pytest.fixture(scope="module")
def world(module_tmp_path):
    root = module_tmp_path
    model = {
        **COMPACT,
        "message_tokens": 8,
        "message_rgb_dim": 8,
        "message_squeeze": "mlp",  # every part a message step has
        "view_pose": True,
    }
    return root, fx.write_case(root, "C"), fx.tiny_preset(root / "compact.toml", model=model)


def test_a_compact_teacher_trains_evaluates_and_resumes_exactly(world, tmp_path, monkeypatch):
    _, case, preset = world

    def fit(out, resume=False):
        return train.run(train.fit_config(str(case), str(out), str(preset), resume=resume))

    fit(tmp_path / "straight")
    fx.interrupted_then_resumed(lambda resume: fit(tmp_path / "stopped", resume), monkeypatch)
    a = ck.read_checkpoint(tmp_path / "straight" / "last.pt")
    b = ck.read_checkpoint(tmp_path / "stopped" / "last.pt")
    assert any(k.startswith("message.") for k in a["model"])
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    result = evaluate.run(
        evaluate.EvalConfig(ckpt=str(tmp_path / "straight" / "best.pt"), data=str(case / "test"))
    )
    assert result["model_config"]["message_codec"] == "int8"
    assert (
        result["ps_bytes_total"]
        == message.layout_of(ModelConfig.from_dict(result["model_config"])).bytes
    )


def test_the_cpu_presets_collaborators_send_what_its_budget_allows():
    sizes = sizes_of(load_preset("cpu").model)
    sent = {
        c: message.layout_of(ModelConfig.for_case(schema.case(c), "test", **sizes)).bytes
        for c in ("C", "D", "A")
    }
    assert sizes["message_budget"] == 400 and sent["C"] <= 383  # within STG's 383 B mean too
    assert sent == {"C": 352, "D": 48, "A": 48}


def test_the_message_steps_leave_the_other_weights_and_the_data_order_as_without_them():
    torch.manual_seed(3)
    plain = build_model(ModelConfig(**SMALL))
    after_plain = torch.rand(4)
    torch.manual_seed(3)
    compact = build_model(ModelConfig(**SMALL, **COMPACT))
    after_compact = torch.rand(4)
    assert torch.equal(after_plain, after_compact)  # the trainer's next draws: the same
    theirs = compact.state_dict()
    assert all(torch.equal(v, theirs[k]) for k, v in plain.state_dict().items())
    assert set(theirs) - set(plain.state_dict()) == {k for k in theirs if k.startswith("message.")}
    torch.manual_seed(4)  # another seed: other message weights
    other = build_model(ModelConfig(**SMALL, **COMPACT)).state_dict()
    assert not torch.equal(other["message.rgb.send.weight"], theirs["message.rgb.send.weight"])


def test_a_projection_squeeze_starts_as_the_nearest_point_of_its_subspace():
    torch.manual_seed(0)
    squeeze = message.Squeeze(32, 8, "projection")
    x = torch.randn(5, 32)
    with torch.no_grad():
        held = squeeze.receive(squeeze.squeeze(x))  # what the ego holds of x at the start
        again = squeeze.receive(squeeze.squeeze(held))
    assert torch.allclose(again, held, atol=1e-5)  # P·P = P
    residual = (x - held) @ squeeze.send.weight.detach().t()  # orthogonal to the subspace
    assert torch.allclose(residual, torch.zeros(5, 8), atol=1e-5)
    assert float((x - held).norm()) > 0.1  # 8 of 32 values: not the identity


def test_an_mlp_squeeze_starts_as_the_projection_and_its_sender_mlp_learns():
    torch.manual_seed(0)
    projection = message.Squeeze(32, 8, "projection")
    torch.manual_seed(0)
    mlp = message.Squeeze(32, 8, "mlp")
    x = torch.randn(5, 32)
    assert torch.equal(mlp.send.weight, projection.send.weight)
    assert torch.equal(mlp.squeeze(x), projection.squeeze(x))
    mlp.receive(mlp.squeeze(x)).square().sum().backward()
    assert float(mlp.refine[-1].weight.grad.abs().sum()) > 0


def test_an_unknown_squeeze_or_token_choice_is_refused():
    with pytest.raises(UserError, match="message_squeeze must be one of linear, projection, mlp"):
        ModelConfig(**SMALL, **COMPACT, message_squeeze="pca")
    with pytest.raises(UserError, match="message_token_choice must be one of score, pool"):
        ModelConfig(**SMALL, **COMPACT, message_token_choice="random")


def test_pooled_tokens_are_the_farthest_keypoints_and_carry_what_their_neighbours_saw():
    torch.manual_seed(0)
    keypoints = torch.randn(2, 32, 16 + 3, requires_grad=True)
    tokens = message.TokenPool(16, 8, neighbours=4)(keypoints)
    assert tokens.shape == (2, 8, 19)
    far = lidar.farthest_point_sample(keypoints[..., -3:].detach(), 8)
    assert torch.equal(tokens[..., -3:], lidar.gather(keypoints[..., -3:], far))
    tokens[..., :-3].sum().backward()
    dropped = torch.ones(2, 32, dtype=torch.bool).scatter(1, far, False)
    reached = keypoints.grad[..., :-3].abs().sum(-1) > 0  # (2, 32)
    assert bool((reached & dropped).any())  # a keypoint not sent reaches the ego all the same
    chosen = message.TokenSelector(16, 8)(keypoints.detach().requires_grad_())
    assert chosen.shape == (2, 8, 19)
