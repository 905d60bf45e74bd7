"""Case shards → the model's batch contract (docs/data-contract.md §3, docs/model.md §4).

```
batch = {
  "rgb":          (B, V, 3, H, W) float32, ImageNet-normalised   # iff the model uses RGB
  "rgb_mask":     (B, V) bool
  "lidar":        (B, V, P, 4) float32, agent LiDAR frame         # iff the model uses LiDAR
  "lidar_mask":   (B, V) bool
  "lidar_to_ego": (B, V, 4, 4) float32
  "ego_to_world": (B, 4, 4) float64, ego LiDAR frame → world (identity when solo): lets a
                  receiver place a collaborator's older message from the ego's current pose
  "brake":        (B,) float32
  "scenario":     list[str], "key": list[str]
}
```
Agent 0 is always the ego; the rest follow `schema.agent_sort_key`, padded to V (1 when solo).

Members the model does not use are filtered by name in the tar reader (`select_files`), before
their bytes are read: an RGB-only student never reads a `*.lidar.npy` byte.

Training reads the decoded cache (`mmcd_model.data.cache`, built from this decoder) in the order
of `mmcd_model.training.train_order`; eval streams the test shards through this module.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import webdataset as wds

from mmcd_data.errors import UserError
from mmcd_data.dataset import sample_meta, view_targets
from mmcd_data import schema
from mmcd_data.dataset.shards import npy_problem
from mmcd_data.io.text_seed import CRC32, seed_from_text
from mmcd_model.data.preprocess import keep_roi, voxel_downsample
from mmcd_model.nets import batch_keys as BK

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
# OpenCV's thread pool does not survive fork(): a DataLoader worker forked after this process
# resized an image deadlocks in it. The frames are small, so OpenCV runs sequentially (0 = no
# pool); PyTorch itself gives each worker one thread.
cv2.setNumThreads(0)


@dataclass(frozen=True)
class SampleSpec:
    """What one decoded sample holds; sizes come from the model config."""

    use_rgb: bool
    use_lidar: bool
    collaborative: bool
    max_agents: int
    image_shape: tuple[int, int]  # (H, W)
    lidar_points: int
    lidar_roi: tuple[float, ...] = ()  # the LiDAR stage (mmcd_model.data.preprocess); () = raw cloud
    lidar_voxel: float = 0.0
    targets: bool = False  # decode the auxiliary targets (mmcd_data.dataset.view_targets) too
    frame_stride: int = 1  # keep the frames `on_stride` keeps at phase 0

    @property
    def views(self) -> int:
        return self.max_agents if self.collaborative else 1

    def keeps_key(self, key: str) -> bool:
        return self.frame_stride <= 1 or on_stride(schema.parse_sample_key(key)[1], self.frame_stride)

    def keeps_member(self, fname: str) -> bool:
        """Decide from the tar member name alone, before its bytes are read."""
        key, _, member = fname.partition(".")
        if not self.keeps_key(key):
            return False
        agent, modality, problem = schema.member_modality_problem(member)
        if modality == schema.MODALITY_TARGET:
            return self.targets and (self.collaborative or agent in (None, schema.EGO))
        if agent is None:
            return problem is None  # meta.json and brake.cls; anything else is not read
        if not self.collaborative and agent != schema.EGO:
            return False
        if member.endswith(schema.DEPTH_SUFFIX):
            return False  # the camera's depth channel: only the STG baseline reads it (mmcd_model/families/stg.py)
        return self.use_rgb if modality == schema.MODALITY_RGB else self.use_lidar


def on_stride(frames, stride: int, phase: int = 0):
    """Whether a frame index (an int or an array of them) is one a frame stride keeps: index ≡
    phase (mod stride). The one definition: training rotates the phase by epoch
    (`train_order`), so consecutive epochs see every frame; validation rows, the loader's name
    filter and stress keep phase 0, the same frames every time."""
    return frames % stride == phase % stride


# --- decoding one sample -----------------------------------------------------------------------
def decode_sample(raw: dict, spec: SampleSpec) -> dict:
    """One webdataset sample (member name → bytes) → tensors of the batch contract, no batch dim."""
    out = decode_sample_uint8(raw, spec)
    if BK.RGB in out:
        out[BK.RGB] = normalise(out[BK.RGB])
    return out


def decode_sample_uint8(raw: dict, spec: SampleSpec) -> dict:
    """As `decode_sample`, with the images still uint8 RGB (what the decoded cache stores)."""
    where = f"{raw.get('__url__', '?')}:{raw['__key__']}"
    key = raw["__key__"]
    meta = sample_meta.decode(raw.get(schema.MEMBER_META), where)
    agents = _agents(raw, spec)[: spec.views]
    v = spec.views
    out: dict = {BK.KEY: key, BK.SCENARIO: str(meta.get(schema.META_SCENARIO, "")), BK.BRAKE: _brake(raw, where)}
    if spec.use_rgb:
        out[BK.RGB] = torch.zeros(v, 3, *spec.image_shape, dtype=torch.uint8)
        out[BK.RGB_MASK] = torch.zeros(v, dtype=torch.bool)
    if spec.use_lidar:
        out[BK.LIDAR] = torch.zeros(v, spec.lidar_points, 4)
        out[BK.LIDAR_MASK] = torch.zeros(v, dtype=torch.bool)
    out[BK.LIDAR_TO_EGO] = torch.eye(4).repeat(v, 1, 1)
    out[BK.EGO_TO_WORLD] = torch.eye(4, dtype=torch.float64)
    if v > 1:  # the collaborators' transforms need the ego's pose anyway
        out[BK.EGO_TO_WORLD] = torch.from_numpy(_transform(meta, schema.EGO, spec.use_lidar, where))
    ego_ground = _ego_ground(meta, spec, where)
    for i, agent in enumerate(agents):
        rgb = raw.get(schema.member(schema.MEMBER_RGB, agent))
        if spec.use_rgb and rgb is not None:
            out[BK.RGB][i] = torch.from_numpy(decode_image(rgb, spec.image_shape, f"{where}/{agent}"))
            out[BK.RGB_MASK][i] = True
        to_ego = lidar_to_ego(meta, agent, spec.use_lidar, where)
        lidar = raw.get(schema.member(schema.MEMBER_LIDAR, agent))
        if spec.use_lidar and lidar is not None:
            points = decode_points(lidar, f"{where}/{agent}")
            points = keep_roi(points, ego_ground @ to_ego.astype(np.float64), spec.lidar_roi)
            points = voxel_downsample(points, spec.lidar_voxel)
            out[BK.LIDAR][i] = torch.from_numpy(sample_points(points, spec.lidar_points, f"{key}/{agent}"))
            out[BK.LIDAR_MASK][i] = True
        out[BK.LIDAR_TO_EGO][i] = torch.from_numpy(to_ego)
    if spec.targets:
        out.update(target_tensors(view_targets.sample_targets(meta, agents, v)))
        out.update(vehicle_tensors(view_targets.vehicle_targets(meta, agents, v)))
        out.update(lidar_target_tensors(raw, agents, v, where))
    return out


def lidar_target_tensors(raw: dict, agents: list[str], views: int, where: str) -> dict:
    """The split's LiDAR-derived targets (mmcd_data.dataset.lidar_targets) in slot order; a view or a
    sample without its member is zero and not known."""
    depth = torch.zeros(views, *schema.TARGET_DEPTH_SHAPE, dtype=torch.int32)
    known = torch.zeros(views, dtype=torch.bool)
    for i, agent in enumerate(agents):
        data = raw.get(schema.member(schema.MEMBER_TARGET_DEPTH, agent))
        if data is not None:
            depth[i] = torch.from_numpy(target_array(data, schema.TARGET_DEPTH_SUFFIX, f"{where}/{agent}").astype(np.int32))
            known[i] = True
    grid = torch.zeros(schema.OCCUPANCY_SHAPE, dtype=torch.uint8)
    data = raw.get(schema.MEMBER_TARGET_OCCUPANCY)
    if data is not None:
        grid = torch.from_numpy(target_array(data, schema.MEMBER_TARGET_OCCUPANCY, where))
    return {BK.TARGET_DEPTH: depth, BK.TARGET_DEPTH_KNOWN: known,
            BK.TARGET_OCCUPANCY: grid, BK.TARGET_OCCUPANCY_KNOWN: torch.tensor(data is not None)}


def target_array(data: bytes, name: str, where: str) -> np.ndarray:
    """A target member's array, of the layout the contract fixes (the tar reader's one header
    check, `shards.npy_problem` with `schema.npy_layout`)."""
    if problem := npy_problem(data, schema.npy_layout(name)):
        raise UserError(f"{where}: {name} is {problem}")
    return np.load(io.BytesIO(data), allow_pickle=False)


def target_tensors(t: view_targets.SampleTargets) -> dict:
    return {BK.TARGET_AVAILABLE: torch.tensor(t.available), BK.TARGET_IN_VIEW: torch.from_numpy(t.in_view),
            BK.TARGET_CENTRE: torch.from_numpy(t.centre), BK.TARGET_SEEN: torch.tensor(t.hazard_seen),
            BK.TARGET_HAZARD: torch.from_numpy(t.hazard_ego)}


def vehicle_tensors(t: view_targets.VehicleTargets) -> dict:
    return {BK.TARGET_ACTORS: torch.tensor(t.available), BK.TARGET_VEHICLE_KNOWN: torch.from_numpy(t.known),
            BK.TARGET_VEHICLE_CENTRE: torch.from_numpy(t.centre), BK.TARGET_VEHICLE_VALID: torch.from_numpy(t.valid),
            BK.TARGET_BEV_STATE: torch.from_numpy(t.ego_state), BK.TARGET_BEV_VALID: torch.from_numpy(t.ego_valid)}


def _ego_ground(meta: dict, spec: SampleSpec, where: str) -> np.ndarray:
    """Ego LiDAR frame → ego base_link (its mount), for the ROI of the LiDAR stage."""
    if not (spec.use_lidar and spec.lidar_roi):
        return np.eye(4)
    return sample_meta.agent_matrix(meta, schema.EGO, schema.META_LIDAR_MOUNT, where)


def _agents(raw: dict, spec: SampleSpec) -> list[str]:
    names = {schema.parse_member(m)[0] for m in raw if not m.startswith("__")} - {None}
    if schema.EGO not in names:
        names.add(schema.EGO)  # the ego slot exists even if a member is masked; its mask says so
    return sorted(names, key=schema.agent_sort_key)


def _brake(raw: dict, where: str) -> float:
    try:
        value = int(raw[schema.MEMBER_BRAKE].decode().strip())
    except KeyError:
        raise UserError(f"{where}: sample lacks {schema.MEMBER_BRAKE}") from None
    except ValueError:
        raise UserError(f"{where}: {schema.MEMBER_BRAKE} is not 0 or 1") from None
    if value not in (0, 1):
        raise UserError(f"{where}: {schema.MEMBER_BRAKE} is {value}, not 0 or 1")
    return float(value)


def decode_image(jpeg: bytes, shape: tuple[int, int], where: str) -> np.ndarray:
    """JPEG → (3, H, W) uint8 RGB at the model's input shape (OpenCV, not Pillow)."""
    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise UserError(f"{where}: corrupt JPEG")
    # INTER_AREA: the least aliasing when shrinking a camera frame to the model's input size.
    rgb = cv2.resize(bgr, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)[:, :, ::-1]
    return np.ascontiguousarray(rgb.transpose(2, 0, 1))  # (H, W, 3) → (3, H, W)


def normalise(rgb: torch.Tensor) -> torch.Tensor:
    """uint8 (..., 3, H, W) RGB → float32, ImageNet-normalised (the one place it is done)."""
    mean = torch.from_numpy(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.from_numpy(IMAGENET_STD).view(3, 1, 1)
    return (rgb.float() / 255.0 - mean) / std


def decode_points(npy: bytes, where: str) -> np.ndarray:
    try:
        points = np.load(io.BytesIO(npy), allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise UserError(f"{where}: LiDAR member is not a plain .npy ({e})") from None
    if points.ndim != 2 or points.shape[1] != len(schema.LIDAR_COLUMNS):
        raise UserError(f"{where}: LiDAR array has shape {points.shape}, expected (N, 4)")
    return points.astype(np.float32, copy=False)


def sample_points(points: np.ndarray, n: int, seed_key: str) -> np.ndarray:
    """Exactly n points, the same ones for the same sample key: a subset without replacement when
    there are enough, else every point plus repeats (repeats change neither max-pool nor FPS)."""
    rng = np.random.default_rng(seed_from_text(seed_key, digest=CRC32))
    have = len(points)
    if have == 0:
        return np.zeros((n, 4), np.float32)
    if have >= n:
        idx = np.sort(rng.choice(have, n, replace=False))
    else:
        idx = np.concatenate([np.arange(have), rng.integers(0, have, n - have)])
    return np.ascontiguousarray(points[idx])


def lidar_to_ego(meta: dict, agent: str, need_mount: bool, where: str) -> np.ndarray:
    """T = inv(pose_ego @ mount_ego) @ pose_a @ mount_a: agent LiDAR frame → ego LiDAR frame."""
    if agent == schema.EGO:
        return np.eye(4, dtype=np.float32)
    ego = _transform(meta, schema.EGO, need_mount, where)
    other = _transform(meta, agent, need_mount, where)
    return (np.linalg.inv(ego) @ other).astype(np.float32)


def _transform(meta: dict, agent: str, need_mount: bool, where: str) -> np.ndarray:
    pose = sample_meta.agent_matrix(meta, agent, schema.META_POSE, where)
    mount = sample_meta.agent_matrix(meta, agent, schema.META_LIDAR_MOUNT, where, required=need_mount)
    # RGB-only without a mount: the transform is informational, base_link is close enough
    return pose if mount is None else pose @ mount


def collate(samples: list[dict]) -> dict:
    out = {}
    for k in samples[0]:
        values = [s[k] for s in samples]
        if k in BK.STRING_KEYS:
            out[k] = values
        elif k == BK.BRAKE:
            out[k] = torch.tensor(values, dtype=torch.float32)
        else:
            out[k] = torch.stack(values)
    return out


# --- streams of samples ------------------------------------------------------------------------
def raw_samples(urls: list[str], spec: SampleSpec) -> Iterator[dict]:
    """Shards in the given order → raw samples holding only the members `spec` keeps."""
    pipeline = wds.DataPipeline(
        wds.SimpleShardList(urls),
        wds.tarfile_to_samples(select_files=spec.keeps_member),
    )
    for raw in pipeline:
        if spec.keeps_key(raw["__key__"]):
            yield raw


def decoded(urls: list[str], spec: SampleSpec) -> Iterator[dict]:
    for raw in raw_samples(urls, spec):
        yield decode_sample(raw, spec)


def chunks(samples: Iterator[dict], size: int, drop_last: bool) -> Iterator[dict]:
    buf: list[dict] = []
    for s in samples:
        buf.append(s)
        if len(buf) == size:
            yield collate(buf)
            buf = []
    if buf and not drop_last:
        yield collate(buf)


def spec_for(model_cfg, frame_stride: int = 1, targets: bool = False) -> SampleSpec:
    """The sample a model needs (a KD teacher gets its own, mmcd_model.training.trainer.teacher_logits);
    `targets` adds the auxiliary targets, which only training asks for."""
    return SampleSpec(
        use_rgb=model_cfg.use_rgb,
        use_lidar=model_cfg.use_lidar,
        collaborative=model_cfg.collaborative,
        max_agents=model_cfg.max_agents,
        image_shape=model_cfg.image_shape,
        lidar_points=model_cfg.lidar_points,
        lidar_roi=model_cfg.lidar_roi,
        lidar_voxel=model_cfg.lidar_voxel,
        targets=targets,
        frame_stride=frame_stride,
    )


# --- evaluation: every sample once -------------------------------------------------------------
class _EvalShards(torch.utils.data.IterableDataset):
    def __init__(self, urls: list[str], spec: SampleSpec, batch_size: int):
        self.urls, self.spec, self.batch_size = urls, spec, batch_size

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        urls = self.urls if info is None else self.urls[info.id :: info.num_workers]
        yield from chunks(decoded(urls, self.spec), self.batch_size, drop_last=False)


def eval_batches(shards, spec: SampleSpec, batch_size: int, workers: int) -> Iterator[dict]:
    urls = [str(s.path) for s in sorted(shards, key=lambda s: str(s.path))]
    workers = min(workers, len(urls))
    loader = torch.utils.data.DataLoader(
        _EvalShards(urls, spec, batch_size), batch_size=None, num_workers=workers,
    )
    yield from loader
