"""A decoded cache of one case split: every sample decoded once into memory-mapped `.npy` arrays.

Training reads batches from it by index instead of decoding JPEG and LiDAR members every step:
a batch is a gather from memory maps, so the loader's share of a step is small and the freed time
buys passes (`bench/train.py`). Random access also gives a true shuffle over every train frame and
lets the validation trials be held out by index.

```
CACHE/<case>-<split>-<digest16>/     CACHE: `cache_root` (`--cache`, default RUN/cache)
  index.json            keys, scenarios, brake labels, the spec, the shards' sha256, the arrays' sha256
  rgb.npy               (N, V, 3, H, W) uint8 RGB at the model's input shape    iff RGB
  rgb_mask.npy          (N, V) bool
  lidar.npy             (N, V, P, 4) float32, after the LiDAR stage (agent LiDAR frame)   iff LiDAR
  lidar_mask.npy        (N, V) bool
  lidar_to_ego.npy      (N, V, 4, 4) float32
  target_*.npy          the auxiliary targets (mmcd_model.nets.batch_keys)     iff the spec asks
```
The digest covers the sample spec (sizes, LiDAR stage) and the sha256 of every shard, so a
changed shard or another model size gets a new folder and a rebuild. The folder is written
under a temporary name and renamed when complete; opening it checks every array's sha256, so a
damaged cache is an error, never a silent wrong batch. The bytes come from the one decoder
(`mmcd_model.data.loader.decode_sample_uint8`), so a cached batch equals a decoded one.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from mmcd_data import schema
from mmcd_data.dataset import view_targets
from mmcd_data.errors import UserError
from mmcd_data.io.atomic import write_json
from mmcd_data.io.digest import file_digest
from mmcd_model.nets import batch_keys as BK
from mmcd_model.data.case_folder import CaseSplit
from mmcd_model.data.loader import SampleSpec, decode_sample_uint8, normalise, raw_samples

FORMAT = "mmcd.decoded-cache/3"  # /2: the targets about every vehicle; /3: from the LiDAR
INDEX = "index.json"
CACHE_DIR = "cache"  # a run folder's own cache root, when no --cache names one


def cache_root(given: str | os.PathLike | None, run_folder: str | os.PathLike) -> Path:
    """Where a run keeps its decoded caches: the folder `given` (`fit --cache`, a bench's
    `--cache`), else `cache/` in `run_folder` (a fit's `--out`, the folder of a reproduce or a
    bench). A KD student finds its teacher's cache there by the cache's digest."""
    return Path(given) if given else Path(run_folder) / CACHE_DIR


@dataclass(frozen=True)
class DecodedCache:
    folder: Path
    keys: tuple[str, ...]
    scenarios: tuple[str, ...]
    brake: np.ndarray  # (N,) float32
    arrays: dict[str, np.ndarray]  # name → read-only memory map, first axis = sample

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def trials(self) -> tuple[str, ...]:
        return tuple(schema.parse_sample_key(k)[0] for k in self.keys)

    @property
    def frames(self) -> np.ndarray:
        return np.array([schema.parse_sample_key(k)[1] for k in self.keys], dtype=np.int64)

    def batch(self, index: np.ndarray) -> dict:
        """The batch contract (mmcd_model.data.loader) for the samples at `index`, in that order."""
        index = np.asarray(index, dtype=np.int64)
        out: dict = {BK.KEY: [self.keys[i] for i in index], BK.SCENARIO: [self.scenarios[i] for i in index],
                     BK.BRAKE: torch.from_numpy(self.brake[index].copy())}
        for name, array in self.arrays.items():
            values = torch.from_numpy(np.ascontiguousarray(array[index]))
            out[name] = normalise(values) if name == BK.RGB else values
        return out


def cache_spec(spec: SampleSpec) -> SampleSpec:
    """Every frame is cached; the frame stride chooses among them at training time."""
    return replace(spec, frame_stride=1)


def digest(split: CaseSplit, spec: SampleSpec) -> str:
    h = hashlib.sha256(FORMAT.encode())
    h.update(json.dumps(asdict(cache_spec(spec)), sort_keys=True, default=list).encode())
    for shard in split.shards:
        h.update(f"{shard.path.name}:{file_sha256(shard.path)}\n".encode())
    return h.hexdigest()


def file_sha256(path: Path) -> str:
    return file_digest(path)[0]


def open_or_build(split: CaseSplit, spec: SampleSpec, root: Path) -> DecodedCache:
    """The verified cache of `split` under `root`, built first if it is missing.

    The digest covers the spec and the shards' names and bytes, not the case: case C's and case
    D's train splits hold the same shards (D masks LiDAR in its test split only), so a KD
    student's teacher reads the cache the teacher's own fit built, under whichever case's name."""
    key = digest(split, spec)
    folder = Path(root) / f"{split.case.folder}-{split.split}-{key[:16]}"
    if not (folder / INDEX).is_file():
        same = sorted(p for p in Path(root).glob(f"*-{split.split}-{key[:16]}") if (p / INDEX).is_file())
        if same:
            return open_cache(same[0], key)
        build(split, cache_spec(spec), folder, key)
    return open_cache(folder, key)


def _shapes(spec: SampleSpec, n: int) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    v, k = spec.views, view_targets.MAX_VEHICLES
    shapes = {}
    if spec.use_rgb:
        shapes[BK.RGB] = ((n, v, 3, *spec.image_shape), np.dtype(np.uint8))
        shapes[BK.RGB_MASK] = ((n, v), np.dtype(bool))
    if spec.use_lidar:
        shapes[BK.LIDAR] = ((n, v, spec.lidar_points, 4), np.dtype(np.float32))
        shapes[BK.LIDAR_MASK] = ((n, v), np.dtype(bool))
    shapes[BK.LIDAR_TO_EGO] = ((n, v, 4, 4), np.dtype(np.float32))
    if spec.targets:
        shapes |= {BK.TARGET_AVAILABLE: ((n,), np.dtype(bool)), BK.TARGET_IN_VIEW: ((n, v), np.dtype(bool)),
                   BK.TARGET_CENTRE: ((n, v, 2), np.dtype(np.float32)), BK.TARGET_SEEN: ((n,), np.dtype(bool)),
                   BK.TARGET_HAZARD: ((n, 4), np.dtype(np.float32)), BK.TARGET_ACTORS: ((n,), np.dtype(bool)),
                   BK.TARGET_VEHICLE_KNOWN: ((n, v), np.dtype(bool)),
                   BK.TARGET_VEHICLE_CENTRE: ((n, v, k, 2), np.dtype(np.float32)),
                   BK.TARGET_VEHICLE_VALID: ((n, v, k), np.dtype(bool)),
                   BK.TARGET_BEV_STATE: ((n, k, 4), np.dtype(np.float32)), BK.TARGET_BEV_VALID: ((n, k), np.dtype(bool)),
                   BK.TARGET_DEPTH: ((n, v, *schema.TARGET_DEPTH_SHAPE), np.dtype(np.int32)),
                   BK.TARGET_DEPTH_KNOWN: ((n, v), np.dtype(bool)),
                   BK.TARGET_OCCUPANCY: ((n, *schema.OCCUPANCY_SHAPE), np.dtype(np.uint8)),
                   BK.TARGET_OCCUPANCY_KNOWN: ((n,), np.dtype(bool))}
    return shapes


def build(split: CaseSplit, spec: SampleSpec, folder: Path, key: str) -> None:
    n = split.n_samples
    tmp = folder.with_name(f".{folder.name}.{os.getpid()}.partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        arrays = {name: np.lib.format.open_memmap(tmp / f"{name}.npy", mode="w+", dtype=dtype, shape=shape)
                  for name, (shape, dtype) in _shapes(spec, n).items()}
        for name in arrays:
            reserve(tmp / f"{name}.npy", folder)
        keys, scenarios, brake = [], [], []
        urls = [str(s.path) for s in split.shards]
        for i, raw in enumerate(raw_samples(urls, spec)):
            if i >= n:
                raise UserError(f"{split.folder}: shards hold more samples than their headers list")
            sample = decode_sample_uint8(raw, spec)
            for name, array in arrays.items():
                array[i] = sample[name].numpy()
            keys.append(sample[BK.KEY])
            scenarios.append(sample[BK.SCENARIO])
            brake.append(sample[BK.BRAKE])
        if len(keys) != n:
            raise UserError(f"{split.folder}: read {len(keys)} samples but the shard headers list {n}")
        for array in arrays.values():
            array.flush()
        del arrays
        index = {"format": FORMAT, "digest": key, "split": str(split.folder), "spec": asdict(spec),
                 "shards": {s.path.name: file_sha256(s.path) for s in split.shards},
                 "keys": keys, "scenarios": scenarios, "brake": brake,
                 "arrays": {name: file_sha256(tmp / f"{name}.npy") for name in _shapes(spec, n)}}
        write_json(tmp / INDEX, index)
        if folder.exists() and not (folder / INDEX).is_file():
            shutil.rmtree(folder)  # a leftover without an index is no cache
        try:
            os.replace(tmp, folder)
        except OSError:
            # Another process (a second rank) finished the same cache first: the bytes are the
            # same function of the shards and the spec, so its copy is kept and verified on open.
            if not (folder / INDEX).is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def reserve(path: Path, folder: Path) -> None:
    """Allocate every block of `path`, an array of the cache `folder` being built, now.

    open_memmap leaves a sparse file, and a write through the memory map into a hole on a full
    disk kills the process with SIGBUS instead of raising; reserving first turns a full disk
    into an error that names the folder and the size."""
    size = path.stat().st_size
    try:
        with open(path, "r+b") as f:
            os.posix_fallocate(f.fileno(), 0, size)
    except OSError as e:
        free = shutil.disk_usage(path.parent).free
        raise UserError(f"{folder}: cannot reserve {size / 2**20:.1f} MiB for the decoded cache array "
                        f"{path.name} ({e.strerror or e}; {free / 2**20:.1f} MiB free); free space or pass "
                        "--cache on another disk") from None


def open_cache(folder: Path, expected_digest: str | None = None) -> DecodedCache:
    """Open and verify a cache folder: its index, its digest and every array's sha256."""
    try:
        index = json.loads((folder / INDEX).read_text())
    except (OSError, ValueError) as e:
        raise UserError(f"{folder / INDEX}: unreadable cache index ({e})") from None
    if index.get("format") != FORMAT:
        raise UserError(f"{folder / INDEX}: not a decoded cache (expected format {FORMAT!r})")
    if expected_digest is not None and index.get("digest") != expected_digest:
        raise UserError(f"{folder}: cache digest differs from its shards and spec; delete the folder to rebuild it")
    n = len(index["keys"])
    arrays = {}
    for name, sha in index["arrays"].items():
        path = folder / f"{name}.npy"
        if not path.is_file() or file_sha256(path) != sha:
            raise UserError(f"{path}: cache array is missing or damaged (sha256 differs); delete {folder} to rebuild it")
        array = np.load(path, mmap_mode="r", allow_pickle=False)
        if array.shape[0] != n:
            raise UserError(f"{path}: {array.shape[0]} samples, the index lists {n}")
        arrays[name] = array
    brake = np.asarray(index["brake"], dtype=np.float32)
    return DecodedCache(folder, tuple(index["keys"]), tuple(index["scenarios"]), brake, arrays)
