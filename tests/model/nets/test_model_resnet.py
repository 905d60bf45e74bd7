"""ResNet-18 trunk: torchvision-compatible names and shapes, weight loading, feature-map size."""

import pytest
import torch

from mmcd_data.errors import UserError
from mmcd_model.nets.resnet import ResNet18Trunk, load_torchvision_weights, trunk_output_size

BN_TENSORS = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


def torchvision_resnet18_spec() -> dict[str, tuple[int, ...]]:
    """The state-dict keys and shapes of torchvision.models.resnet18(), written from the
    architecture (He et al. 2016, torchvision's naming), not from the module under test."""
    spec: dict[str, tuple[int, ...]] = {}

    def bn(prefix: str, c: int) -> None:
        for name in BN_TENSORS:
            spec[f"{prefix}.{name}"] = () if name == "num_batches_tracked" else (c,)

    spec["conv1.weight"] = (64, 3, 7, 7)
    bn("bn1", 64)
    cin = 64
    for stage, cout in enumerate((64, 128, 256, 512), start=1):
        for block in range(2):
            p = f"layer{stage}.{block}"
            spec[f"{p}.conv1.weight"] = (cout, cin if block == 0 else cout, 3, 3)
            bn(f"{p}.bn1", cout)
            spec[f"{p}.conv2.weight"] = (cout, cout, 3, 3)
            bn(f"{p}.bn2", cout)
            if block == 0 and stage > 1:
                spec[f"{p}.downsample.0.weight"] = (cout, cin, 1, 1)
                bn(f"{p}.downsample.1", cout)
        cin = cout
    spec["fc.weight"] = (1000, 512)
    spec["fc.bias"] = (1000,)
    return spec


def fake_torchvision_state() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    state = {}
    for k, shape in torchvision_resnet18_spec().items():
        if k.endswith("num_batches_tracked"):
            state[k] = torch.tensor(7, dtype=torch.long)
        else:
            state[k] = torch.randn(shape, generator=g)
    return state


def test_spec_has_122_tensors():
    assert len(torchvision_resnet18_spec()) == 122


def test_trunk_names_and_shapes_match_torchvision():
    spec = torchvision_resnet18_spec()
    trunk_spec = {k: v for k, v in spec.items() if not k.startswith("fc.")}
    got = {k: tuple(v.shape) for k, v in ResNet18Trunk().state_dict().items()}
    assert got == trunk_spec


def test_load_round_trip(tmp_path):
    state = fake_torchvision_state()
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    trunk = ResNet18Trunk()
    load_torchvision_weights(trunk, path)
    loaded = trunk.state_dict()
    for k, v in state.items():
        if not k.startswith("fc."):
            assert torch.equal(loaded[k], v), k


def test_load_errors_name_the_file(tmp_path):
    trunk = ResNet18Trunk()
    state = fake_torchvision_state()
    del state["layer3.1.bn2.running_var"]
    missing = tmp_path / "missing.pth"
    torch.save(state, missing)
    with pytest.raises(UserError, match=r"missing\.pth.*missing keys.*layer3\.1\.bn2\.running_var"):
        load_torchvision_weights(trunk, missing)

    state = fake_torchvision_state()
    state["conv1.weight"] = torch.zeros(64, 4, 7, 7)
    shaped = tmp_path / "shaped.pth"
    torch.save(state, shaped)
    with pytest.raises(UserError, match=r"shaped\.pth.*wrong shape.*conv1\.weight"):
        load_torchvision_weights(trunk, shaped)

    corrupt = tmp_path / "corrupt.pth"
    corrupt.write_bytes(b"not a checkpoint at all")
    with pytest.raises(UserError, match=r"corrupt\.pth"):
        load_torchvision_weights(trunk, corrupt)


@pytest.mark.parametrize("size", [32, 64, 96, 100, 224])
def test_feature_map_size(size):
    trunk = ResNet18Trunk().eval()
    with torch.no_grad():
        out = trunk(torch.zeros(1, 3, size, size))
    side = trunk_output_size(size)
    assert out.shape == (1, 512, side, side)
    assert trunk_output_size(224) == 7


def test_too_small_image_is_refused():
    with pytest.raises(ValueError, match="at least 32"):
        trunk_output_size(16)
