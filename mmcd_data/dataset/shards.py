"""Byte-reproducible WebDataset shards, and a reader that trusts nothing
(docs/data-contract.md §3.2, docs/reliability.md §3).

Writing: every member is a regular file with mtime `schema.SHARD_MTIME`, uid/gid 0, empty
uname/gname, mode 0644, in POSIX ustar format (no pax or GNU extensions, so no header carries
a time or a user); members of a sample are in sorted name order and samples in key order. A
sample's tar blocks do not depend on where they sit in the shard, so they are encoded once and
copied; the sha256 is computed as the bytes are written, and each shard is renamed into place
only when complete.

Reading: `iter_shard` refuses absolute names, `..`, odd characters, links and devices, names
that are not `{key}.{member}` of the data contract, pickles, and `.npy` members whose header
asks for Python objects.
"""

from __future__ import annotations

import hashlib
import io
import os
import re
import tarfile
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mmcd_data import schema
from mmcd_data.errors import DataError
from mmcd_data.io.atomic import atomic_path

BLOCK = tarfile.BLOCKSIZE
RECORD = tarfile.RECORDSIZE
SAFE_NAME_RE = re.compile(r"^[A-Za-z0-9_.\-/]+$")
PICKLE_SUFFIXES = (".pyd", ".pkl", ".pickle")
NPY_HEADER_READERS = {
    (1, 0): np.lib.format.read_array_header_1_0,
    (2, 0): np.lib.format.read_array_header_2_0,
}
MAX_NAME = 255  # ustar: 100-byte name + 155-byte prefix


@dataclass(frozen=True)
class SampleEntry:
    key: str
    offset: int  # byte offset of the sample's first tar header in its shard
    sizes: dict[str, int]  # member suffix ("ego.rgb.jpg") → bytes


@dataclass(frozen=True)
class WrittenShard:
    """A shard as `write_shard` wrote it: its file name, digest, size and where each sample sits."""

    name: str  # file name inside the shard folder
    sha256: str
    size: int
    samples: list[SampleEntry] = field(default_factory=list)


@dataclass(frozen=True)
class EncodedSample:
    """A sample's tar blocks, ready to be copied into any shard at any offset."""

    key: str
    blob: bytes
    sizes: dict[str, int]


def member_name_problem(name: str) -> str | None:
    """Why a tar member name is unsafe or outside the data contract, or None when it is fine."""
    if not name or len(name) > MAX_NAME:
        return f"member name {name!r} is empty or too long"
    if name.startswith("/") or re.match(r"^[A-Za-z]:", name):
        return f"member name {name!r} is an absolute path"
    if ".." in name.split("/"):
        return f"member name {name!r} contains '..'"
    if not SAFE_NAME_RE.match(name) or "//" in name or name.endswith("/"):
        return f"member name {name!r} has characters outside [A-Za-z0-9_.-/]"
    if name.lower().endswith(PICKLE_SUFFIXES):
        return f"member {name!r} is a pickle; pickles are never loaded"
    key, _, suffix = name.rpartition("/")[2].partition(".")
    if not schema.SAMPLE_KEY_RE.match(key):
        return f"member name {name!r} does not start with a sample key '{{trial_id}}_{{frame:06d}}'"
    if schema.member_modality_problem(suffix)[2]:
        return f"member name {name!r} is not a member of the data contract"
    return None


def check_member_name(name: str) -> None:
    problem = member_name_problem(name)
    if problem:
        raise ValueError(problem)


def split_member(name: str) -> tuple[str, str]:
    """'dir/overtaking-0001_000003.ego.rgb.jpg' → ('dir/overtaking-0001_000003', 'ego.rgb.jpg')."""
    head, sep, base = name.rpartition("/")
    key, _, suffix = base.partition(".")
    return head + sep + key, suffix


def tar_header(name: str, size: int) -> bytes:
    """The ustar header `tarfile` writes for a regular file with our fixed fields, packed directly
    (a quarter of the time; tests check the bytes equal tarfile's). Long or non-ASCII names go
    through tarfile, which splits them into prefix and name."""
    raw = name.encode("utf-8")
    if len(raw) > 100 or not name.isascii() or size >= 8**11:
        return _tarfile_header(name, size)
    h = bytearray(BLOCK)
    h[0 : len(raw)] = raw
    h[100:124] = b"0000644\x000000000\x000000000\x00"  # mode, uid, gid
    h[124:148] = b"%011o\x00%011o\x00" % (size, schema.SHARD_MTIME)
    h[148:157] = b"        0"  # checksum placeholder (8 spaces), type regular file
    h[257:265] = b"ustar\x0000"
    h[148:155] = b"%06o\x00" % sum(h)
    return bytes(h)


def _tarfile_header(name: str, size: int) -> bytes:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = size, schema.SHARD_MTIME, 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    info.type = tarfile.REGTYPE
    return info.tobuf(tarfile.USTAR_FORMAT, "utf-8", "strict")


def encode_sample(sample: dict[str, Any]) -> EncodedSample:
    key = sample["__key__"]
    parts, sizes = [], {}
    for suffix in sorted(k for k in sample if not k.startswith("__")):
        name = f"{key}.{suffix}"
        check_member_name(name)
        data = bytes(sample[suffix])
        parts += [tar_header(name, len(data)), data, b"\0" * (-len(data) % BLOCK)]
        sizes[suffix] = len(data)
    return EncodedSample(key, b"".join(parts), sizes)


class _HashingWriter:
    def __init__(self, f):
        self.f, self.h, self.size = f, hashlib.sha256(), 0

    def write(self, data: bytes) -> None:
        self.f.write(data)
        self.h.update(data)
        self.size += len(data)


def write_shard(path: Path, samples: list[EncodedSample]) -> WrittenShard:
    entries = []
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        w = _HashingWriter(f)
        for s in samples:
            entries.append(SampleEntry(s.key, w.size, s.sizes))
            w.write(s.blob)
        end = (
            w.size + 2 * BLOCK
        )  # two zero blocks end the archive; pad to a whole record as tar does
        w.write(b"\0" * (2 * BLOCK + (-end % RECORD)))
    return WrittenShard(path.name, w.h.hexdigest(), w.size, entries)


def write_shards(
    samples: Iterable[dict[str, Any] | EncodedSample],
    out_dir: str | os.PathLike,
    prefix: str,
    samples_per_shard: int,
    start_index: int = 0,
) -> list[WrittenShard]:
    """Shards `{prefix}-{nnnnn}.tar` of `samples_per_shard` samples each; samples must come in
    strictly increasing key order (a ValueError otherwise), so the bytes depend on content only."""
    if samples_per_shard < 1:
        raise ValueError("samples_per_shard must be at least 1")
    out, infos, batch, last = Path(out_dir), [], [], None
    for s in samples:
        enc = s if isinstance(s, EncodedSample) else encode_sample(s)
        if last is not None and enc.key <= last:
            raise ValueError(f"samples out of key order: {enc.key!r} after {last!r}")
        last = enc.key
        batch.append(enc)
        if len(batch) == samples_per_shard:
            infos.append(write_shard(out / shard_name(prefix, start_index + len(infos)), batch))
            batch = []
    if batch:
        infos.append(write_shard(out / shard_name(prefix, start_index + len(infos)), batch))
    return infos


def shard_name(prefix: str, index: int) -> str:
    return schema.SHARD_TEMPLATE.format(scenario=prefix, index=index)


def shard_plan(n_samples: int, samples_per_shard: int, min_shards: int) -> int:
    """Samples per shard: at most `samples_per_shard`, and small enough that a scenario has at
    least `min_shards` shards (one per rank × worker of a distributed run) when it has that many
    samples at all."""
    if n_samples <= 0:
        return max(1, samples_per_shard)
    return max(1, min(samples_per_shard, n_samples // max(1, min_shards)))


def npy_problem(
    data: bytes, layout: tuple[np.dtype, tuple[int, ...] | int] | None = None
) -> str | None:
    """Read only the .npy header: a pickle or an object array is refused before any load; with a
    `layout` (`schema.npy_layout`: dtype and shape, or only the rank), any other array too."""
    f = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(f)
        if version not in NPY_HEADER_READERS:
            return f"an .npy of unsupported format version {version}"
        shape, _, dtype = NPY_HEADER_READERS[version](f)
    except (ValueError, OSError, SyntaxError) as e:
        return f"not an .npy array ({e.__class__.__name__}: {str(e)[:80]})"
    if dtype.hasobject:
        return "an .npy of Python objects (would need pickle)"
    if int(np.prod(shape)) * dtype.itemsize > len(data) - f.tell():
        return "an .npy shorter than its header says"
    if layout is not None:
        want_dtype, want_shape = layout
        fits = len(shape) == want_shape if isinstance(want_shape, int) else shape == want_shape
        if dtype != want_dtype or not fits:
            wanted = f"{want_shape}-D" if isinstance(want_shape, int) else str(want_shape)
            return f"an .npy of {dtype.str} {shape}, not a {wanted} {want_dtype.str} array"
    return None


def checked_members(
    path: Path, wanted: Callable[[str], bool] = lambda name: True
) -> Iterator[tuple[tarfile.TarInfo, bytes | None]]:
    """The one checked tar reader: each member of the shard at `path` with its bytes when
    `wanted(name)` holds (else None). A member that is not a regular file or whose name is unsafe
    or outside the data contract, and a read `.npy` whose header asks for Python objects, raise
    ValueError naming the member; a tar that cannot be parsed raises tarfile.TarError / EOFError."""
    with tarfile.open(path, "r:") as tar:
        for info in tar:
            if not info.isreg():
                raise ValueError(f"member {info.name!r} is not a regular file")
            check_member_name(info.name)
            if not wanted(info.name):
                yield info, None
                continue
            data = tar.extractfile(info).read()
            npy = info.name.endswith(".npy")
            if npy and (bad := npy_problem(data, schema.npy_layout(info.name))):
                raise ValueError(f"member {info.name!r} is {bad}")
            yield info, data


def _grouped(path: str | os.PathLike) -> Iterator[tuple[SampleEntry, dict[str, bytes]]]:
    path = Path(path)
    seen: set[str] = set()
    key, offset, members = None, 0, {}
    try:
        for info, data in checked_members(path):
            k, suffix = split_member(info.name)
            if k != key:
                if key is not None:
                    yield SampleEntry(key, offset, {s: len(d) for s, d in members.items()}), members
                if k in seen:
                    raise DataError(path, f"sample {k!r} appears twice")
                seen.add(k)
                key, offset, members = k, info.offset, {}
            if suffix in members:
                raise DataError(path, f"member {info.name!r} appears twice")
            members[suffix] = data
    except ValueError as e:
        raise DataError(path, str(e)) from None
    except (tarfile.TarError, EOFError) as e:
        raise DataError(path, f"not a readable tar ({e})") from None
    if key is not None:
        yield SampleEntry(key, offset, {s: len(d) for s, d in members.items()}), members


def iter_shard(path: str | os.PathLike) -> Iterator[dict[str, Any]]:
    """Samples of a shard as dicts {'__key__': key, member suffix: bytes}; DataError on anything
    unsafe."""
    for entry, members in _grouped(path):
        yield {"__key__": entry.key, **members}


def shard_entries(path: str | os.PathLike) -> list[SampleEntry]:
    """Key, offset and member sizes of every sample, checked like `iter_shard`."""
    return [entry for entry, _ in _grouped(path)]
