"""How a collaborator's message is serialised for the link: float32, float16 or int8.

A message is one or two tensors per modality (`model.MMCDModel.encode`): the RGB embedding (C,)
and, for LiDAR, the keypoint features (K, D) and keypoint xyz (K, 3), which are coded as two
tensors because their ranges differ by orders of magnitude (features ~1, positions ~100 m).
Shapes are fixed by the model config both ends share, so only the payload is sent, as for PS
in `mmcd_model.evaluation.metrics` (no container header). Each form, per tensor:

- `float32`: the raw little-endian buffer, 4 B per value; lossless.
- `float16`: IEEE half, 2 B per value; values beyond ±65504 saturate to ±65504. Error bound:
  |x − x̂| ≤ max(2⁻¹¹·|x|, 2⁻²⁵) (round to nearest, 11 significant bits; 2⁻²⁵ = half the
  smallest subnormal step).
- `int8`: per-tensor affine quantisation: lo = min(x), s = (max(x) − lo) / 255 as two float32
  (8 B) then one uint8 code per value, q = round((x − lo) / s), x̂ = lo + q·s. Error bound:
  |x − x̂| ≤ s/2 plus float32 rounding of lo + q·s (≤ 2⁻²³·max|x| per operation).
  The 8 B of lo and s are why int8 is slightly less than 4× smaller than float32.
Non-finite values are refused (a message holding NaN or ±inf is a bug upstream, not noise).
"""

from __future__ import annotations

import numpy as np
import torch

from mmcd_model.nets.lidar import XYZ

CODECS = ("float32", "float16", "int8")
FLOAT16_MAX = 65504.0
_LEVELS = 255  # uint8 codes 0..255
_HEADER = np.dtype("<f4")  # lo and scale of the int8 form


def _check(codec: str) -> None:
    if codec not in CODECS:
        raise ValueError(f"unknown message codec {codec!r}: use one of {', '.join(CODECS)}")


def encode(tensor: torch.Tensor, codec: str) -> bytes:
    """One tensor → the bytes sent."""
    _check(codec)
    x = tensor.detach().cpu().contiguous().numpy().astype("<f4", copy=False)
    if not np.isfinite(x).all():
        raise ValueError("a message tensor holds NaN or inf")
    if codec == "float32":
        return x.tobytes()
    if codec == "float16":
        return np.clip(x, -FLOAT16_MAX, FLOAT16_MAX).astype("<f2").tobytes()
    lo, scale = _affine(x)
    codes = (
        np.zeros(x.shape, np.uint8)
        if scale == 0
        else np.clip(np.rint((x - lo) / scale), 0, _LEVELS)
    )
    return np.array([lo, scale], _HEADER).tobytes() + codes.astype(np.uint8).tobytes()


def _affine(x: np.ndarray) -> tuple[np.float32, np.float32]:
    if x.size == 0:
        return np.float32(0), np.float32(0)
    lo = np.float32(x.min())
    return lo, np.float32((np.float64(x.max()) - np.float64(lo)) / _LEVELS)


def decode(payload: bytes, codec: str, shape: tuple[int, ...]) -> torch.Tensor:
    """The bytes received → a float32 tensor of `shape`."""
    _check(codec)
    n = int(np.prod(shape))
    expected = n * {"float32": 4, "float16": 2, "int8": 1}[codec] + (
        2 * _HEADER.itemsize if codec == "int8" else 0
    )
    if len(payload) != expected:
        raise ValueError(
            f"a {codec} message of shape {tuple(shape)} is {expected} B, got {len(payload)} B"
        )
    if codec == "float32":
        x = np.frombuffer(payload, "<f4")
    elif codec == "float16":
        x = np.frombuffer(payload, "<f2").astype(np.float32)
    else:
        lo, scale = np.frombuffer(payload[: 2 * _HEADER.itemsize], _HEADER)
        codes = np.frombuffer(payload[2 * _HEADER.itemsize :], np.uint8)
        x = (lo + codes.astype(np.float32) * scale).astype(np.float32)
    return torch.from_numpy(x.reshape(shape).copy())


def error_bound(tensor: torch.Tensor, codec: str) -> torch.Tensor:
    """The largest |x − x̂| each element may have after `decode(encode(x))` (see module doc)."""
    _check(codec)
    x = tensor.detach().cpu().float()
    if codec == "float32":
        return torch.zeros_like(x)
    if codec == "float16":
        return torch.maximum(x.abs().clamp(max=FLOAT16_MAX) * 2.0**-11, torch.tensor(2.0**-25))
    lo, scale = _affine(x.contiguous().numpy())
    rounding = 2 * 2.0**-23 * float(x.abs().max()) if x.numel() else 0.0
    return torch.full_like(x, float(scale) / 2 + rounding)


def parts(modality: str, message: torch.Tensor) -> list[torch.Tensor]:
    """The tensors a message of `modality` is coded as: RGB (C,) as one; LiDAR (K, D + 3) as
    features (K, D) and xyz (K, 3)."""
    if modality == "lidar":
        return [message[..., :-XYZ], message[..., -XYZ:]]
    return [message]


def roundtrip(modality: str, message: torch.Tensor, codec: str) -> tuple[torch.Tensor, int]:
    """What the ego holds after one message went over the link, and the bytes that crossed it."""
    decoded, sent = [], 0
    for part in parts(modality, message):
        payload = encode(part, codec)
        sent += len(payload)
        decoded.append(decode(payload, codec, tuple(part.shape)).to(message.device))
    return torch.cat(decoded, dim=-1), sent


def message_bytes(message: dict[str, torch.Tensor], codec: str) -> dict[str, int]:
    """PS per modality of one agent's message {modality: tensor} sent as `codec`."""
    return {
        m: sum(len(encode(part, codec)) for part in parts(m, t)) for m, t in sorted(message.items())
    }
