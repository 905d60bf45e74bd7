"""How a collaborator's message is serialised for the link: float32, float16, int8 or int4.

A message is a few tensors (`mmcd_model.nets.message.MessageLayout` says which, in which order and
coded how): the view's pose, the RGB feature and, for LiDAR, the keypoint features and keypoint
xyz, which are coded apart because their ranges differ by orders of magnitude (features ~1,
positions ~100 m). Shapes are fixed by the model config both ends share, so the bytes are the
payload alone, self-delimiting; the radio frame around them (addresses, length, checksums) is
the link's, not the model's, and is not counted. Each form, per tensor:

- `float32`: the raw little-endian buffer, 4 B per value; lossless.
- `float16`: IEEE half, 2 B per value; values beyond ±65504 saturate to ±65504. Error bound:
  |x − x̂| ≤ max(2⁻¹¹·|x|, 2⁻²⁵) (round to nearest, 11 significant bits; 2⁻²⁵ = half the
  smallest subnormal step).
- `int8` / `int4`: per-tensor affine quantisation with L = 255 / 15 levels: lo = min(x),
  s = (max(x) − lo) / L as two float32 (8 B), then one code per value, q = round((x − lo) / s),
  x̂ = lo + q·s; int4 packs two codes per byte, the first in the low nibble. Error bound:
  |x − x̂| ≤ s/2 plus float32 rounding of lo + q·s (≤ 2⁻²³·max|x| per operation).
Non-finite values are refused (a message holding NaN or ±inf is a bug upstream, not noise).
"""

from __future__ import annotations

import numpy as np
import torch

CODECS = ("float32", "float16", "int8", "int4")
FLOAT16_MAX = 65504.0
LEVELS = {"int8": 255, "int4": 15}  # codes 0..L
_HEADER = np.dtype("<f4")  # lo and scale of the integer forms
HEADER_BYTES = 2 * _HEADER.itemsize


def check(codec: str) -> None:
    if codec not in CODECS:
        raise ValueError(f"unknown message codec {codec!r}: use one of {', '.join(CODECS)}")


def size(codec: str, count: int) -> int:
    """Bytes of one tensor of `count` values sent as `codec`."""
    check(codec)
    if codec == "float32":
        return 4 * count
    if codec == "float16":
        return 2 * count
    per_byte = 1 if codec == "int8" else 2
    return HEADER_BYTES + -(-count // per_byte)


def encode(tensor: torch.Tensor, codec: str) -> bytes:
    """One tensor → the bytes sent."""
    check(codec)
    x = tensor.detach().cpu().contiguous().numpy().astype("<f4", copy=False)
    if not np.isfinite(x).all():
        raise ValueError("a message tensor holds NaN or inf")
    if codec == "float32":
        return x.tobytes()
    if codec == "float16":
        return np.clip(x, -FLOAT16_MAX, FLOAT16_MAX).astype("<f2").tobytes()
    levels = LEVELS[codec]
    lo, scale = affine(x, levels)
    codes = (
        np.zeros(x.size, np.uint8)
        if scale == 0
        else np.clip(np.rint((x.ravel() - lo) / scale), 0, levels).astype(np.uint8)
    )
    if codec == "int4":
        codes = np.concatenate((codes, np.zeros(codes.size % 2, np.uint8)))
        codes = codes[0::2] | (codes[1::2] << 4)
    return np.array([lo, scale], _HEADER).tobytes() + codes.tobytes()


def affine(x: np.ndarray, levels: int) -> tuple[np.float32, np.float32]:
    """lo and scale of the integer forms for `x` (float32): as the sender computes them."""
    if x.size == 0:
        return np.float32(0), np.float32(0)
    lo = np.float32(x.min())
    return lo, np.float32((np.float64(x.max()) - np.float64(lo)) / levels)


def decode(payload: bytes, codec: str, shape: tuple[int, ...]) -> torch.Tensor:
    """The bytes received → a float32 tensor of `shape`."""
    check(codec)
    n = int(np.prod(shape))
    expected = size(codec, n)
    if len(payload) != expected:
        raise ValueError(
            f"a {codec} message of shape {tuple(shape)} is {expected} B, got {len(payload)} B"
        )
    if codec == "float32":
        x = np.frombuffer(payload, "<f4")
    elif codec == "float16":
        x = np.frombuffer(payload, "<f2").astype(np.float32)
    else:
        lo, scale = np.frombuffer(payload[:HEADER_BYTES], _HEADER)
        codes = np.frombuffer(payload[HEADER_BYTES:], np.uint8)
        if codec == "int4":
            codes = np.stack((codes & 0x0F, codes >> 4), axis=1).ravel()[:n]
        x = (lo + codes.astype(np.float32) * scale).astype(np.float32)
    return torch.from_numpy(x.reshape(shape).copy())


def error_bound(tensor: torch.Tensor, codec: str) -> torch.Tensor:
    """The largest |x − x̂| each element may have after `decode(encode(x))` (see module doc)."""
    check(codec)
    x = tensor.detach().cpu().float()
    if codec == "float32":
        return torch.zeros_like(x)
    if codec == "float16":
        return torch.maximum(x.abs().clamp(max=FLOAT16_MAX) * 2.0**-11, torch.tensor(2.0**-25))
    _, scale = affine(x.contiguous().numpy(), LEVELS[codec])
    rounding = 2 * 2.0**-23 * float(x.abs().max()) if x.numel() else 0.0
    return torch.full_like(x, float(scale) / 2 + rounding)


def fake_quantize(x: torch.Tensor, codec: str, dims: int) -> torch.Tensor:
    """What `decode(encode(·))` gives, computed in torch over the last `dims` dimensions of `x`
    (one tensor per leading index), with the straight-through gradient (Bengio et al. 2013):
    forward the decoded value, backward the identity. For training with the codec in the loop."""
    check(codec)
    if codec == "float32":
        return x
    if codec == "float16":
        coded = x.clamp(-FLOAT16_MAX, FLOAT16_MAX).half().float()
    else:
        levels = LEVELS[codec]
        flat = x.detach().float().flatten(-dims)  # (..., n)
        lo = flat.min(dim=-1, keepdim=True).values
        scale = ((flat.max(dim=-1, keepdim=True).values.double() - lo.double()) / levels).float()
        safe = torch.where(scale == 0, torch.ones_like(scale), scale)
        codes = torch.round((flat - lo) / safe).clamp(0, levels)
        codes = torch.where(scale == 0, torch.zeros_like(codes), codes)
        coded = (lo + codes * scale).reshape(x.shape)
    return x + (coded.to(x.dtype) - x).detach()
