"""Training-only heads: auxiliary perception targets and cross-modal feature distillation.

The brake bit is one bit per frame; a trunk trained from scratch on it and 10 trials per
scenario learns which trial it sees (docs/benchmarks-history.md, f05672a, "Why the RGB-side
models stay weak").
Driving models of this field add dense targets the simulator knows (TransFuser: depth,
semantics, boxes, bird's-eye maps). These heads give the RGB model targets that say *where*
(mmcd_data.dataset.view_targets):

- `cell`: per present view, which cell of the trunk's H' × W' map holds the hazard's box centre,
  or "not in this view" (a softmax over H'·W' + 1 classes; the extra logit comes from the
  pooled map);
- `state`: the hazard's position and velocity in the ego's ground frame, regressed from each
  view that sees it (its feature with its pose embedded, so the view must be placed) and from the
  aggregated f_rgb, with a logit for "some view sees it";
- `vehicles`: per present view, which cells of the trunk's map hold the box centre of some
  vehicle that view sees (any vehicle, not only the hazard: a per-cell logit, BCE), so the trunk
  learns what a car looks like everywhere, in every trial;
- `bev`: from the aggregated f_rgb, a bird's-eye grid of the ego's ground frame (`BEV`), per
  cell whether a vehicle that some view sees stands there (BCE) and its velocity (smooth-L1), so
  the aggregator learns to place what the views see — the input of the bird's-eye oracle that
  decides the default set's red light at 0.94 balanced accuracy (BENCHMARKS.md);
- `depth` (from the recording's own LiDAR, mmcd_data.dataset.lidar_targets, so a dataset without the
  simulator's ground truth has it too): per present view, each cell of the trunk's map regresses
  the log of the mean and of the nearest depth of the LiDAR returns projected into it, so the
  trunk learns the scene's geometry (TransFuser's depth head, at the map's resolution);
- `occupancy` (idem): from the aggregated f_rgb, per cell of the split's bird's-eye grid
  (schema.OCCUPANCY_GRID) whether something of a vehicle's height stands there: some agent's
  LiDAR has returns at a vehicle's height and none higher (a wall or a tree has), BCE over the
  cells some return fell in, so the aggregator learns where the vehicles are around the ego;
- `distill` (a KD student only): each agent's RGB feature, through a linear map, towards the
  frozen teacher's LiDAR feature of the same agent and frame (max-pool of its keypoint
  features), by cosine distance: LiDAR → RGB at the feature level, the spirit of MMCD's KD.

Each term has a weight (`AuxWeights`, the preset's `[train] aux` table; 0 = off). The heads are
not part of the deployed model: `best.pt` holds the model alone, so eval, stress and PS are
those of a model trained without them; `last.pt` keeps the heads for an exact `--resume`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import nn

from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_model.nets import batch_keys as BK

STATE_SCALE = torch.tensor([30.0, 30.0, 10.0, 10.0])  # x, y (m), vx, vy (m/s) → about unit size


@dataclass(frozen=True)
class BevGrid:
    """The `bev` head's grid in the ego's ground frame: the LiDAR stage's box of the cpu preset
    (5 m behind to 60 m ahead, ±20 m to the side, where the scenarios' hazards are), 5 m cells."""

    x: tuple[float, float] = (-5.0, 60.0)
    y: tuple[float, float] = (-20.0, 20.0)
    cell_m: float = 5.0

    @property
    def shape(self) -> tuple[int, int]:
        return (
            round((self.x[1] - self.x[0]) / self.cell_m),
            round((self.y[1] - self.y[0]) / self.cell_m),
        )

    @property
    def cells(self) -> int:
        return self.shape[0] * self.shape[1]

    def index(self, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(…, 2) x, y (m) → the row-major cell index and whether the point is on the grid."""
        nx, ny = self.shape
        ix = torch.floor((xy[..., 0] - self.x[0]) / self.cell_m).long()
        iy = torch.floor((xy[..., 1] - self.y[0]) / self.cell_m).long()
        inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        return ix.clamp(0, nx - 1) * ny + iy.clamp(0, ny - 1), inside


BEV = BevGrid()


LIDAR_HEADS = ("always", "without_ground_truth")


@dataclass(frozen=True)
class AuxWeights:
    cell: float = 0.0  # per-view "where is the hazard" over the trunk's map
    state: float = 0.0  # the hazard's ego-frame position and velocity, per view and per sample
    distill: float = 0.0  # RGB → teacher LiDAR feature per agent (KD student only)
    vehicles: float = 0.0  # per-view "where are the vehicles" over the trunk's map
    bev: float = 0.0  # the seen vehicles on an ego-frame grid, from f_rgb
    depth: float = 0.0  # per-view depth over the trunk's map, from the view's own LiDAR
    occupancy: float = 0.0  # vehicle-high LiDAR returns on an ego-frame grid, from f_rgb
    # When the LiDAR-derived heads (depth, occupancy) train: "always", or "without_ground_truth":
    # only where no head of the simulator's ground truth (cell, state, vehicles, bev) trains, for
    # want of its targets in the split or because its weight is 0
    lidar_heads: str = "always"

    def __post_init__(self) -> None:
        weights = (self.cell, self.state, self.distill, self.vehicles, self.bev, self.depth)
        if min(*weights, self.occupancy) < 0:
            raise UserError(f"auxiliary weights must be ≥ 0, got {self}")
        if self.lidar_heads not in LIDAR_HEADS:
            raise UserError(
                f"aux lidar_heads must be one of {', '.join(map(repr, LIDAR_HEADS))}, "
                f"not {self.lidar_heads!r}"
            )

    @property
    def hazard_targets(self) -> bool:
        """Whether the hazard's ground truth (hazard_actor in meta.json) is needed."""
        return bool(self.cell or self.state)

    @property
    def vehicle_targets(self) -> bool:
        """Whether every vehicle's ground truth (actors in meta.json) is needed."""
        return bool(self.vehicles or self.bev)

    @property
    def ground_truth_heads(self) -> bool:
        """Whether a head of the simulator's ground truth trains."""
        return self.hazard_targets or self.vehicle_targets

    @property
    def lidar_targets(self) -> bool:
        """Whether the split's LiDAR-derived targets are needed."""
        return bool(self.depth or self.occupancy)

    @property
    def targets(self) -> bool:
        """Whether any targets are needed (the distillation needs none)."""
        return self.hazard_targets or self.vehicle_targets or self.lidar_targets

    @property
    def active(self) -> bool:
        return bool(self.targets or self.distill)


# What each group of heads reads, and the weights it switches off where a split has none of it: a
# ROS 2 bag without `/carla/objects` or an AutoCast trace never has the simulator's ground truth
# (docs/data-contract.md §3.3), a split built with `--no-lidar-targets` or from a dataset without
# LiDAR no LiDAR-derived targets (§4.3); a dataset without them is the normal case, not an error.
GROUND_TRUTH = (
    "ground truth in meta.json, which its targets come from (a recording without the "
    "simulator's objects)"
)
LIDAR_DERIVED = (
    "in its train shards, which `mmcd-data split` derives from each sample's LiDAR and "
    "mounts (none without a LiDAR, or with --no-lidar-targets)"
)
TARGET_GROUPS = (
    (BK.TARGET_AVAILABLE, f"the hazard's (hazard_actor) {GROUND_TRUTH}", ("cell", "state")),
    (BK.TARGET_ACTORS, f"every vehicle's (actors) {GROUND_TRUTH}", ("vehicles", "bev")),
    (BK.TARGET_DEPTH_KNOWN, f"a camera depth map (target_depth.npy) {LIDAR_DERIVED}", ("depth",)),
    (BK.TARGET_OCCUPANCY_KNOWN, f"the occupancy grid (target_occupancy.npy) {LIDAR_DERIVED}",
     ("occupancy",)),
)  # fmt: skip


def usable_weights(w: AuxWeights, arrays: dict, folder) -> tuple[AuxWeights, dict[str, str]]:
    """The weights a split's targets can train, and why each other one is off: a head whose
    targets no sample of the split has is switched off (weight 0) with its reason; a head whose
    targets some samples have trains on those only (the losses mask by availability).
    `arrays` are the decoded cache's."""
    off: dict[str, str] = {}
    for key, what, names in TARGET_GROUPS:
        asked = [n for n in names if getattr(w, n)]
        if asked and not arrays[key].any():
            off |= dict.fromkeys(asked, f"no sample of {folder} has {what}")
    usable = replace(w, **dict.fromkeys(off, 0.0))
    if usable.lidar_heads == "without_ground_truth" and usable.ground_truth_heads:
        # not a lack of targets, the preset's choice: the ground-truth heads train instead
        usable = replace(usable, depth=0.0, occupancy=0.0)
    return usable, off


class AuxiliaryHeads(nn.Module):
    def __init__(
        self, map_channels: int, feature_dim: int, teacher_dim: int = 0, lidar: bool = False
    ) -> None:
        super().__init__()
        self.cell = nn.Conv2d(map_channels, 1, 1)  # per-cell logit: the hazard's centre is here
        self.absent = nn.Linear(map_channels, 1)  # logit of "not in this view", from the pooled map
        self.view_state = nn.Linear(feature_dim, 4)
        self.sample_state = nn.Linear(feature_dim, 5)  # seen logit + x, y, vx, vy
        self.distill = nn.Linear(feature_dim, teacher_dim) if teacher_dim else None
        self.vehicles = nn.Conv2d(map_channels, 1, 1)  # per-cell logit: some vehicle's centre
        self.bev = nn.Linear(feature_dim, 3 * BEV.cells)  # per cell: occupied logit, vx, vy
        if lidar:  # only when asked: a run without them draws the same initial weights as before
            self.depth = nn.Conv2d(map_channels, 2, 1)  # per cell: log mean and nearest depth
            self.occupancy = nn.Linear(feature_dim, OCCUPANCY_CELLS)  # per cell: above ground


class TrainingModel(nn.Module):
    """The model and its training-only heads as one module, so that one DDP wrapper and one
    optimiser cover both. forward(batch) → (logits, auxiliary loss terms)."""

    def __init__(self, model: nn.Module, heads: AuxiliaryHeads, weights: AuxWeights) -> None:
        super().__init__()
        self.model, self.heads, self.weights = model, heads, weights

    def forward(self, batch: dict, targets: dict, teacher_features: tuple | None = None):
        logits, parts = self.model.forward_parts(batch)
        return logits, aux_losses(self.heads, self.weights, parts, batch, targets, teacher_features)


def aux_losses(
    heads: AuxiliaryHeads,
    w: AuxWeights,
    parts: dict,
    batch: dict,
    targets: dict,
    teacher_features: tuple | None,
) -> dict[str, torch.Tensor]:
    """Each active term's weighted loss (a scalar tensor), by name."""
    losses = {}
    mask = batch[BK.RGB_MASK]  # (B, V)
    if w.targets:
        available = targets[BK.TARGET_AVAILABLE].bool()  # (B,)
        views = mask & available.unsqueeze(1)  # (B, V): views with an image and ground truth
        in_view = targets[BK.TARGET_IN_VIEW].bool() & views
        if w.cell:
            losses["cell"] = w.cell * cell_loss(
                heads, parts["rgb_maps"], mask, views, in_view, targets[BK.TARGET_CENTRE]
            )
        if w.state:
            losses["state"] = w.state * state_loss(heads, parts, available, in_view, targets)
    if w.vehicle_targets:
        actors = targets[BK.TARGET_ACTORS].bool()  # (B,)
        if w.vehicles:
            known = targets[BK.TARGET_VEHICLE_KNOWN].bool() & mask & actors.unsqueeze(1)
            losses["vehicles"] = w.vehicles * vehicle_map_loss(
                heads, parts["rgb_maps"], mask, known, targets
            )
        if w.bev:
            losses["bev"] = w.bev * bev_loss(heads, parts["rgb"], actors, targets)
    if w.depth:
        losses["depth"] = w.depth * depth_loss(heads, parts["rgb_maps"], mask, targets)
    if w.occupancy:
        losses["occupancy"] = w.occupancy * occupancy_loss(heads, parts["rgb"], targets)
    if w.distill and teacher_features is not None:
        losses["distill"] = w.distill * distill_loss(
            heads, parts["rgb_views"], mask, *teacher_features
        )
    return losses


def cell_index(centre: torch.Tensor, map_shape: tuple[int, int]) -> torch.Tensor:
    """(…, 2) (u, v) in [0, 1] → the row-major index of the map cell that holds it."""
    h, w = map_shape
    col = (centre[..., 0] * w).long().clamp(0, w - 1)
    row = (centre[..., 1] * h).long().clamp(0, h - 1)
    return row * w + col


def cell_loss(
    heads: AuxiliaryHeads,
    maps: torch.Tensor,
    mask: torch.Tensor,
    views: torch.Tensor,
    in_view: torch.Tensor,
    centre: torch.Tensor,
) -> torch.Tensor:
    """Cross-entropy over H'·W' cells + "absent", for present views with ground truth. `maps` are
    the present images' maps (P, C, H', W') in row-major order of `mask`."""
    p, _, h, w = maps.shape
    logits = torch.cat(
        (heads.cell(maps).flatten(1), heads.absent(maps.mean(dim=(2, 3)))), dim=1
    )  # (P, H'W' + 1)
    target = torch.where(
        in_view, cell_index(centre, (h, w)), torch.full_like(in_view, h * w, dtype=torch.long)
    )
    keep = views[mask]  # (P,): of the present images, those with ground truth
    if not bool(keep.any()):
        return logits.sum() * 0.0
    return F.cross_entropy(logits[keep], target[mask][keep])


def state_loss(
    heads: AuxiliaryHeads,
    parts: dict,
    available: torch.Tensor,
    in_view: torch.Tensor,
    targets: dict,
) -> torch.Tensor:
    """Smooth-L1 on the hazard's scaled ego-frame state from every view that sees it and from
    f_rgb where some view does, plus BCE on "some view sees it" for samples with ground truth."""
    scale = STATE_SCALE.to(parts["rgb"].device)
    truth = targets[BK.TARGET_HAZARD] / scale  # (B, 4)
    seen = targets[BK.TARGET_SEEN].bool() & available
    zero = parts["rgb"].sum() * 0.0
    per_view = heads.view_state(parts["rgb_placed"])  # (B, V, 4)
    loss = zero
    if bool(in_view.any()):
        loss = loss + F.smooth_l1_loss(
            per_view[in_view], truth.unsqueeze(1).expand_as(per_view)[in_view]
        )
    sample = heads.sample_state(parts["rgb"])  # (B, 5)
    if bool(available.any()):
        loss = loss + F.binary_cross_entropy_with_logits(
            sample[available, 0], seen[available].float()
        )
    if bool(seen.any()):
        loss = loss + F.smooth_l1_loss(sample[seen, 1:], truth[seen])
    return loss


def vehicle_map_loss(
    heads: AuxiliaryHeads,
    maps: torch.Tensor,
    mask: torch.Tensor,
    known: torch.Tensor,
    targets: dict,
) -> torch.Tensor:
    """BCE per cell of the trunk's map: 1 where some vehicle the view sees has its box centre,
    over the present views whose visibility is known (`sparse_bce`)."""
    p, _, h, w = maps.shape
    logits = heads.vehicles(maps).flatten(1)  # (P, H'W')
    keep = known[mask]  # (P,)
    if not bool(keep.any()):
        return logits.sum() * 0.0
    truth = vehicle_map_truth(targets, mask, (h, w)).to(logits.dtype)[keep]
    return sparse_bce(logits[keep], truth)


def sparse_bce(logits: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """BCE over cells of which few are positive: positives weighted by the negative / positive
    ratio (at most 20), so that an all-empty map is no answer."""
    positives = truth.sum().clamp(min=1.0)
    pos_weight = ((truth.numel() - positives) / positives).clamp(max=20.0)
    return F.binary_cross_entropy_with_logits(logits, truth, pos_weight=pos_weight)


def vehicle_map_truth(
    targets: dict, mask: torch.Tensor, map_shape: tuple[int, int]
) -> torch.Tensor:
    """(P, H'W') bool for the present views: the cells holding a seen vehicle's box centre."""
    cells = cell_index(targets[BK.TARGET_VEHICLE_CENTRE][mask], map_shape)  # (P, K)
    valid = targets[BK.TARGET_VEHICLE_VALID][mask].bool()
    return cell_counts(cells, valid, map_shape[0] * map_shape[1]) > 0


def cell_counts(cells: torch.Tensor, valid: torch.Tensor, n_cells: int) -> torch.Tensor:
    """(B, n_cells) float: per row, how many of its valid slots (B, K) fall in each cell."""
    count = torch.zeros(len(cells), n_cells, device=cells.device)
    return count.scatter_add_(1, torch.where(valid, cells, 0), valid.to(count.dtype))


def bev_truth(targets: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, cells) bool, the `BEV` cells a seen vehicle stands in, and (B, 2, cells) the mean of
    their scaled velocities (0 elsewhere)."""
    state = targets[BK.TARGET_BEV_STATE]  # (B, K, 4)
    cells, inside = BEV.index(state[..., :2])
    valid = targets[BK.TARGET_BEV_VALID].bool() & inside  # (B, K)
    index = torch.where(valid, cells, 0)
    count = cell_counts(cells, valid, BEV.cells)
    velocity = torch.zeros(len(state), 2, BEV.cells, device=state.device)
    scaled = state[..., 2:] / STATE_SCALE[2:].to(state.device) * valid.unsqueeze(-1)
    velocity.scatter_add_(2, index.unsqueeze(1).expand(-1, 2, -1), scaled.transpose(1, 2))
    return count > 0, velocity / count.clamp(min=1.0).unsqueeze(1)


def bev_loss(
    heads: AuxiliaryHeads, feature: torch.Tensor, actors: torch.Tensor, targets: dict
) -> torch.Tensor:
    """BCE per cell of the ego-frame grid (occupied by a vehicle some view sees, `sparse_bce`)
    and smooth-L1 on the scaled velocity of occupied cells, for samples with the actors' ground
    truth."""
    out = heads.bev(feature).view(len(feature), 3, BEV.cells)  # (B, 3, cells)
    if not bool(actors.any()):
        return out.sum() * 0.0
    occupied, mean_velocity = bev_truth(targets)
    truth = occupied.to(out.dtype)[actors]
    loss = sparse_bce(out[actors, 0], truth)
    where = occupied & actors.unsqueeze(1)  # (B, cells)
    if bool(where.any()):
        loss = loss + F.smooth_l1_loss(
            out[:, 1:].transpose(1, 2)[where], mean_velocity.transpose(1, 2)[where]
        )
    return loss


def depth_truth(depth_mm: torch.Tensor, map_shape: tuple[int, int]) -> tuple[torch.Tensor, ...]:
    """(P, 2, H', W') log of the mean and of the nearest depth (m) of the returns in each cell of
    the trunk's map, and (P, H', W') whether any return fell in it, from (P, rows, cols) mm maps
    (0 = none) on a finer grid over the same image."""
    metres = depth_mm.float() / 1000.0
    valid = (metres > 0).float().unsqueeze(1)  # (P, 1, rows, cols)
    count = F.adaptive_avg_pool2d(valid, map_shape)
    log_m = torch.log(metres.clamp(min=1e-3)).unsqueeze(1) * valid
    mean = F.adaptive_avg_pool2d(log_m, map_shape) / count.clamp(min=1e-6)
    far = torch.where(valid.bool(), metres.unsqueeze(1), torch.full_like(valid, 1e4))
    nearest = torch.log(-F.adaptive_max_pool2d(-far, map_shape))
    return torch.cat((mean, nearest), dim=1), count.squeeze(1) > 0


def depth_loss(
    heads: AuxiliaryHeads, maps: torch.Tensor, mask: torch.Tensor, targets: dict
) -> torch.Tensor:
    """Smooth-L1 on each map cell's log mean and log nearest depth, over the cells of present
    views with a depth map that some LiDAR return fell in."""
    out = heads.depth(maps)  # (P, 2, H', W')
    known = targets[BK.TARGET_DEPTH_KNOWN][mask].bool()  # (P,)
    if not bool(known.any()):
        return out.sum() * 0.0
    truth, hit = depth_truth(targets[BK.TARGET_DEPTH][mask][known], tuple(out.shape[2:]))
    if not bool(hit.any()):
        return out.sum() * 0.0
    pred = out[known].permute(0, 2, 3, 1)[hit]  # (cells, 2)
    return F.smooth_l1_loss(pred, truth.permute(0, 2, 3, 1)[hit])


# A cell holds something of a vehicle's height with at least this many returns in that band and
# none above it: one is often a stray beam (a kerb, a slope), and at the LiDARs' 8192 points a car
# 50 m away keeps a handful. Anything above the ground counted as occupied, walls included, was
# measured first and taught the aggregator where the buildings stand (BENCHMARKS.md, "Targets
# from the recording's own LiDAR").
OCCUPIED_MIN_RETURNS = 2
OCCUPANCY_CELLS = schema.OCCUPANCY_SHAPE[1] * schema.OCCUPANCY_SHAPE[2]


def occupancy_truth(grid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, cells) whether something of a vehicle's height stands in each cell, and whether the
    cell was seen at all (some return in any band), from (B, 3, X, Y) counts by height band
    (schema.OCCUPANCY_BANDS_M: the road, a vehicle's height, higher)."""
    counts = grid.flatten(2).float()  # (B, 3, cells)
    vehicle = (counts[:, 1] >= OCCUPIED_MIN_RETURNS) & (counts[:, 2] == 0)
    return vehicle, counts.sum(1) > 0


def occupancy_loss(heads: AuxiliaryHeads, feature: torch.Tensor, targets: dict) -> torch.Tensor:
    """BCE per seen cell of the ego-frame grid (`sparse_bce`), for samples with the grid."""
    out = heads.occupancy(feature)  # (B, cells)
    known = targets[BK.TARGET_OCCUPANCY_KNOWN].bool()
    occupied, seen = occupancy_truth(targets[BK.TARGET_OCCUPANCY])
    where = seen & known.unsqueeze(1)
    if not bool(where.any()):
        return out.sum() * 0.0
    return sparse_bce(out[where], occupied[where].to(out.dtype))


def distill_loss(
    heads: AuxiliaryHeads,
    views: torch.Tensor,
    mask: torch.Tensor,
    teacher: torch.Tensor,
    teacher_mask: torch.Tensor,
) -> torch.Tensor:
    """Mean cosine distance between each agent's mapped RGB feature and the teacher's LiDAR feature
    of the same agent, over agents that have both."""
    both = mask & teacher_mask.bool()
    if not bool(both.any()):
        return views.sum() * 0.0
    mapped = heads.distill(views[both])  # (n, D_lidar)
    return (1.0 - F.cosine_similarity(mapped, teacher[both].to(mapped.dtype), dim=-1)).mean()


def teacher_agent_features(teacher, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """The teacher's per-agent LiDAR feature: the max-pool of that agent's keypoint features
    (what it would send, before fusion), (B, V, D), and which agents have a cloud (B, V)."""
    mask = batch[BK.LIDAR_MASK]
    keypoints = teacher.lidar.encode_present(batch[BK.LIDAR], mask)  # (B, V, K, D + 3)
    return keypoints[..., :-3].amax(dim=2), mask
