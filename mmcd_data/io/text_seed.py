"""The one seed from text: a random generator's seed as a pure function of names and numbers
(docs/reliability.md §4).

Python's `hash()` of a string is salted per process, so a seed taken from it would differ
between runs and between worker processes; a digest of the text does not. `seed_from_text`
joins its parts with `sep` (`str` of each: a trial id, a frame number, a seed) and digests the
text, so the same parts give the same draws on every machine, in every worker, in any order.

The default digest is sha256's first 8 bytes, little-endian: a 64-bit seed. Two other digests
stay as named variants because the outputs drawn from them are pinned, and another digest would
change those bytes:

- `CRC32` (32 bits): the built-in generator's trials, whose bytes the pinned split of the
  built-in set (`manifests/splits/builtin-seed0.json`) and the generator's tests fix, and the
  loader's LiDAR point subsets, which every decoded cache and trained checkpoint was built from;
- `BLAKE2B_128` (16 bytes, little-endian: 128 bits): stress's perturbation draws, which fix the
  bytes of `stress.json`.

A new site uses the default.
"""

from __future__ import annotations

import hashlib
import zlib
from collections.abc import Callable

SHA256_64 = "sha256-64"
CRC32 = "crc32"
BLAKE2B_128 = "blake2b-128"

_DIGESTS: dict[str, Callable[[bytes], int]] = {
    SHA256_64: lambda data: int.from_bytes(hashlib.sha256(data).digest()[:8], "little"),
    CRC32: zlib.crc32,
    BLAKE2B_128: lambda data: int.from_bytes(
        hashlib.blake2b(data, digest_size=16).digest(), "little"
    ),
}


def seed_from_text(*parts: object, sep: str = "/", digest: str = SHA256_64) -> int:
    """A non-negative integer seed from `parts` joined by `sep`, by `digest` (see the module
    docstring for why three digests exist); any numpy or `random` generator accepts it."""
    try:
        fn = _DIGESTS[digest]
    except KeyError:
        raise ValueError(f"unknown seed digest {digest!r}: use {', '.join(_DIGESTS)}") from None
    return fn(sep.join(map(str, parts)).encode())
