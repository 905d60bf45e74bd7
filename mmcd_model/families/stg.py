"""The STG baseline (Gao et al., ICRA 2024; the MMCD paper's Table I / II row "STG"): per-vehicle
spatio-temporal object graphs from RGB-D (mmcd_model/families/object_graph.py), merged in the ego
frame, read by a small heterogeneous graph network with a brake / drive head. docs/model.md
"Baselines: STG"
says what is faithful and what is simplified. Plain PyTorch: no graph library.

Interface (for the model-family dispatch of fit / eval / reproduce):

    cfg = STGConfig(collaborative=True)           # False: the single-vehicle variant (a -solo case)
    train = load_graph_set(Path("DATASET/cases/A/train"), cfg)   # UserError without depth
    train.used_trials, train.skipped_trials       # trials with the ego's depth, and without
    model, history = fit_stg(train, cfg)          # history: per-epoch mean BCE
    test = load_graph_set(Path("DATASET/cases/A/test"), cfg)
    p = predict_stg(model, test)                  # (N,) brake probabilities, in test.keys order
    test.brake, test.scenarios, test.keys         # labels and grouping for metrics
    ps_bytes(test)                                # mean bytes of one collaborator's graph message

`build_stg(cfg)` gives the bare `STGNet`; `collate(items)` batches `GraphItem`s; `stg_loss` is the
BCE the fit uses. The case folder is an RGB case (A, or A-solo for the single-vehicle variant):
the depth images ride with the camera (docs/data-contract.md §3.2); the actors' ground truth the
detector needs comes from the dataset's canonical trials (`DATASET/trials/*.mcap`).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from torch import nn

from mmcd_data import schema
from mmcd_data.dataset import sample_meta
from mmcd_data.dataset.samples import decode_npy
from mmcd_data.dataset.shards import iter_shard
from mmcd_data.errors import UserError
from mmcd_model.data.case_folder import check_collaboration, open_split
from mmcd_model.families import object_graph as og

N_CLASSES = len(og.CLASS_CODES) + 1  # + "other"
NODE_FEATURES = 3 + 3 + 2 + 2 + 1 + N_CLASSES  # position, size, cos/sin yaw, velocity, frame, class
POSITION_SCALE_M, SIZE_SCALE_M, VELOCITY_SCALE = 50.0, 10.0, 10.0


@dataclass(frozen=True)
class STGConfig:
    collaborative: bool = True
    graph: og.GraphSpec = field(default_factory=og.GraphSpec)
    hidden: int = 64
    rounds: int = 2  # message-passing rounds
    epochs: int = 30
    batch_size: int = 32
    lr: float = 3e-3
    weight_decay: float = 1e-4
    seed: int = 0


FAMILY = "stg"  # a checkpoint's model_config["family"]: what `saved_config` rebuilds


def check_case(case) -> None:
    if case.name != "A":
        raise UserError(
            f"case {case.folder}: STG reads RGB-D, "
            "an RGB case folder (A, or A-solo for one vehicle)"
        )


def saved_config(model_config: dict, path: Path) -> STGConfig:
    """The `STGConfig` a checkpoint was trained with (its model_config["stg"])."""
    if model_config.get("family") != FAMILY or not isinstance(model_config.get("stg"), dict):
        raise UserError(f"{path}: not an STG checkpoint (its model_config has no STG settings)")
    saved = dict(model_config["stg"])
    known = {f.name for f in fields(STGConfig)}
    graph_known = {f.name for f in fields(og.GraphSpec)}
    unknown = sorted(set(saved) - known) + sorted(set(saved.get("graph", {})) - graph_known)
    if unknown:
        raise UserError(
            f"{path}: STG checkpoint has settings this STG does not know ({', '.join(unknown)})"
        )
    return STGConfig(**{**saved, "graph": og.GraphSpec(**saved.get("graph", {}))})


# --- graphs from a case folder -------------------------------------------------------------------
@dataclass(frozen=True)
class GraphItem:
    """One sample's merged graph as tensors, and the bytes its collaborators sent."""

    x: torch.Tensor  # (N, NODE_FEATURES) float32
    collaborator: torch.Tensor  # (N,) bool: seen by a collaborator, not the ego
    edges: torch.Tensor  # (E, 2) int64
    edge_type: torch.Tensor  # (E,) int64 og.SPATIAL / og.TEMPORAL
    message_bytes: tuple[int, ...]  # len(serialize(graph)) of each collaborator's message


@dataclass(frozen=True)
class GraphSet:
    items: list[GraphItem]
    brake: np.ndarray  # (N,) float32
    keys: list[str]
    scenarios: list[str]
    # STG reads RGB-D: the trials whose samples carry the ego's depth are used, the others (a
    # depth camera left out at ingest, or none recorded: docs/data-contract.md §3.6) are not
    used_trials: tuple[str, ...] = ()
    skipped_trials: tuple[str, ...] = ()

    def usage(self, folder: str | Path) -> str:
        """One line: which trials of `folder` STG uses, and which it cannot (no depth)."""
        n = len(self.used_trials) + len(self.skipped_trials)
        line = f"STG: {folder}: {len(self.used_trials)} of {n} trial(s) have depth and are used"
        if self.skipped_trials:
            line += f"; without depth, not used: {', '.join(self.skipped_trials)}"
        return line


def node_features(g: og.MergedGraph, window: int) -> torch.Tensor:
    cls = np.zeros((len(g.cls), N_CLASSES), np.float32)
    cls[np.arange(len(g.cls)), np.minimum(g.cls, N_CLASSES - 1)] = 1.0
    x = np.column_stack(
        [
            g.position / POSITION_SCALE_M,
            g.size / SIZE_SCALE_M,
            np.cos(g.yaw),
            np.sin(g.yaw),
            g.velocity / VELOCITY_SCALE,
            g.frame[:, None] / max(window - 1, 1),
            cls,
        ]
    )
    return torch.from_numpy(x.astype(np.float32).reshape(-1, NODE_FEATURES))


def _dataset_root(split_folder: Path) -> Path:
    """DATASET/cases/{case}/{split} → DATASET."""
    return Path(split_folder).resolve().parent.parent.parent


def _views(split_folder: Path) -> Iterator[tuple[dict, dict[str, np.ndarray], str]]:
    """(meta.json, agent → depth image, where) of every sample of the split, in shard order."""
    for tar in sorted(Path(split_folder).glob("*.tar")):
        for sample in iter_shard(tar):
            yield sample_view(sample, f"{tar}:{sample['__key__']}")


def sample_view(sample: dict, where: str) -> tuple[dict, dict[str, np.ndarray], str]:
    """(meta.json, agent → depth image, where) of one sample ({"__key__", member: bytes})."""
    depth = {
        schema.parse_member(k)[0]: decode_npy(v)
        for k, v in sample.items()
        if k.endswith(schema.DEPTH_SUFFIX)
    }
    return sample_meta.decode(sample.get(schema.MEMBER_META), where), depth, where


def view_detections(
    meta: dict, depth: dict[str, np.ndarray], actors: Sequence[dict], where: str, cfg: STGConfig
) -> dict[str, tuple[list[og.Detection], np.ndarray]]:
    """Per agent with a camera and a depth image, its detections of `actors` (the frame's
    ground-truth boxes) and its pose: what it builds its own graph from."""
    trial, frame = meta[schema.META_TRIAL_ID], int(meta[schema.META_FRAME])
    per_agent = {}
    for agent, entry in sample_meta.agents(meta).items():
        if agent in depth and entry.get(schema.META_CAMERA) is not None:
            view = og.View(
                sample_meta.agent_matrix(meta, agent, schema.META_POSE, where),
                sample_meta.agent_matrix(meta, agent, schema.META_CAMERA_MOUNT, where),
                entry[schema.META_CAMERA],
                depth[agent],
            )
            per_agent[agent] = (
                og.detect(view, actors, cfg.graph, og.noise_rng(trial, frame, agent)),
                view.pose,
            )
    return per_agent


def frame_rate(meta: dict, before: dict | None) -> float:
    """The rate the graph's velocities use: from the previous frame's time, or the default for
    a trial's first frame."""
    period_ns = int(meta[schema.META_T_NS]) - int(before[schema.META_T_NS]) if before else 0
    return 1e9 / period_ns if period_ns > 0 else schema.DEFAULT_RATE_HZ


def load_graph_set(split_folder: Path, cfg: STGConfig) -> GraphSet:
    """Every sample of a case split as a merged graph: each vehicle's detections (from its depth
    image and the trial's ground-truth boxes), its graph over the window, serialized and read back
    (a collaborator's graph reaches the ego only as bytes), merged in the ego frame."""
    data = open_split(Path(split_folder))
    check_collaboration(data, cfg.collaborative)
    root = _dataset_root(data.folder)
    detections: dict[tuple[str, int], dict[str, tuple[list[og.Detection], np.ndarray]]] = {}
    metas: dict[tuple[str, int], dict] = {}
    actors_of: tuple[str, dict] = ("", {})
    trials: dict[str, bool] = {}  # trial → whether a sample of it has the ego's depth
    for meta, depth, where in _views(data.folder):
        trial, frame = meta[schema.META_TRIAL_ID], int(meta[schema.META_FRAME])
        if actors_of[0] != trial:
            actors_of = (trial, _trial_actors(root, trial))
        actors = actors_of[1].get(int(meta[schema.META_T_NS]), [])
        # the ego builds its own graph from its RGB-D (docs/model.md §9): without its depth a
        # trial's graphs would be empty or a collaborator's only, labels without an input
        trials[trial] = trials.get(trial, False) or schema.EGO in depth
        detections[(trial, frame)] = view_detections(meta, depth, actors, where, cfg)
        metas[(trial, frame)] = meta
    used = tuple(sorted(t for t, has in trials.items() if has))
    if not used:
        raise UserError(
            f"{root}: no depth images ({schema.MEMBER_DEPTH.format(agent=schema.EGO)}) in any of "
            f"the {len(trials)} trial(s) of {data.folder}; STG reads RGB-D: generate the set with "
            "`mmcd-data generate --depth` (or ingest a source with depth cameras)"
        )
    items, brake, keys, scenarios = [], [], [], []
    for (trial, frame), meta in sorted(metas.items()):
        if trial not in used:
            continue
        rate = frame_rate(meta, metas.get((trial, frame - 1)))
        items.append(sample_graph(detections, trial, frame, meta, rate, cfg))
        brake.append(float(meta[schema.META_BRAKE]))
        keys.append(schema.sample_key(trial, frame))
        scenarios.append(str(meta[schema.META_SCENARIO]))
    skipped = tuple(sorted(t for t in trials if t not in used))
    return GraphSet(items, np.array(brake, np.float32), keys, scenarios, used, skipped)


def _trial_actors(root: Path, trial: str) -> dict[int, list[dict]]:
    path = root / schema.TRIALS_DIR / schema.TRIAL_FILE.format(trial_id=trial)
    if not path.is_file():
        raise UserError(
            f"{path}: no canonical trial; the STG detector reads the actors' ground truth from it"
        )
    return og.actors_by_time(path)


def sample_graph(
    detections, trial: str, frame: int, meta: dict, rate: float, cfg: STGConfig
) -> GraphItem:
    """The merged graph of (trial, frame) from every agent's detections over the window
    (`detections[(trial, f)]` as `view_detections` gives them): each collaborator's graph
    serialized and read back, as it reaches the ego."""
    window = range(frame - cfg.graph.window + 1, frame + 1)
    graphs, sizes = [], []
    agents = [
        a
        for a in sorted(sample_meta.agents(meta), key=schema.agent_sort_key)
        if cfg.collaborative or a == schema.EGO
    ]
    for agent in agents:
        now = detections[(trial, frame)].get(agent)
        if now is None:
            continue
        dets = [detections.get((trial, f), {}).get(agent, (None,))[0] for f in window]
        g = og.vehicle_graph(agent, dets, now[1], rate, cfg.graph)
        if agent != schema.EGO:
            message = og.serialize(g)
            sizes.append(len(message))
            g = og.deserialize(message)  # what the ego receives
        graphs.append(g)
    merged = og.merge(
        graphs,
        np.asarray(sample_meta.agents(meta)[schema.EGO][schema.META_POSE]),
        cfg.graph.spatial_radius_m,
    )
    return GraphItem(
        node_features(merged, cfg.graph.window),
        torch.from_numpy(merged.owner != 0),
        torch.from_numpy(merged.edges),
        torch.from_numpy(merged.edge_type),
        tuple(sizes),
    )


# --- the network ---------------------------------------------------------------------------------
def collate(items: Sequence[GraphItem]) -> dict[str, torch.Tensor]:
    """Graphs → one disjoint union: node features, node type, edges offset, graph index per node."""
    offsets = np.cumsum([0] + [len(it.x) for it in items[:-1]])
    return {
        "x": torch.cat([it.x for it in items]).reshape(-1, NODE_FEATURES),
        "collaborator": torch.cat([it.collaborator for it in items]),
        "edges": torch.cat([it.edges + int(o) for it, o in zip(items, offsets)]).reshape(-1, 2),
        "edge_type": torch.cat([it.edge_type for it in items]),
        "graph": torch.cat(
            [torch.full((len(it.x),), i, dtype=torch.int64) for i, it in enumerate(items)]
        ),
        "n_graphs": torch.tensor(len(items)),
    }


class HeteroRound(nn.Module):
    """One round: per edge type its own message weights (both directions of an undirected edge),
    mean-aggregated; per node type (ego's own / a collaborator's) its own self weights."""

    def __init__(self, hidden: int):
        super().__init__()
        self.message = nn.ModuleList([nn.Linear(hidden, hidden) for _ in (og.SPATIAL, og.TEMPORAL)])
        self.self_weight = nn.ModuleList([nn.Linear(hidden, hidden) for _ in range(2)])
        self.norm = nn.LayerNorm(hidden)

    def forward(
        self, h: torch.Tensor, edges: torch.Tensor, edge_type: torch.Tensor, node_type: torch.Tensor
    ) -> torch.Tensor:
        out = torch.where(node_type[:, None] == 1, self.self_weight[1](h), self.self_weight[0](h))
        src = torch.cat([edges[:, 0], edges[:, 1]])
        dst = torch.cat([edges[:, 1], edges[:, 0]])
        kind = torch.cat([edge_type, edge_type])
        for t, lin in enumerate(self.message):
            sel = kind == t
            agg = torch.zeros_like(h).index_add_(0, dst[sel], lin(h[src[sel]]))
            count = torch.zeros(len(h), device=h.device).index_add_(
                0, dst[sel], torch.ones(int(sel.sum()), device=h.device)
            )
            out = out + agg / count.clamp(min=1)[:, None]
        return h + torch.relu(self.norm(out))


class STGNet(nn.Module):
    """Node features → per-type encoders → `rounds` heterogeneous rounds → mean + max pool per
    graph → brake logit. An empty graph (nothing detected) pools to zeros."""

    def __init__(self, hidden: int = 64, rounds: int = 2):
        super().__init__()
        self.encode = nn.ModuleList(
            [nn.Sequential(nn.Linear(NODE_FEATURES, hidden), nn.ReLU()) for _ in range(2)]
        )
        self.rounds = nn.ModuleList([HeteroRound(hidden) for _ in range(rounds)])
        self.head = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        x, node_type = batch["x"], batch["collaborator"].long()
        h = torch.where(
            node_type[:, None] == 1, self.encode[1](x), self.encode[0](x)
        )  # (N, hidden)
        for r in self.rounds:
            h = r(h, batch["edges"], batch["edge_type"], node_type)
        b, graph = int(batch["n_graphs"]), batch["graph"]
        count = torch.zeros(b, device=h.device).index_add_(
            0, graph, torch.ones(len(h), device=h.device)
        )
        mean = (
            torch.zeros(b, h.shape[1], device=h.device).index_add_(0, graph, h)
            / count.clamp(min=1)[:, None]
        )
        top = torch.zeros(b, h.shape[1], device=h.device).scatter_reduce(
            0, graph[:, None].expand_as(h), h, "amax", include_self=False
        )
        return self.head(torch.cat([mean, top], 1)).squeeze(1)  # (B,) logits


def build_stg(cfg: STGConfig) -> STGNet:
    return STGNet(cfg.hidden, cfg.rounds)


def stg_loss(logits: torch.Tensor, brake: torch.Tensor, pos_weight: float = 1.0) -> torch.Tensor:
    return nn.functional.binary_cross_entropy_with_logits(
        logits, brake, pos_weight=torch.tensor(pos_weight)
    )


def fit_stg(
    train: GraphSet, cfg: STGConfig, model: STGNet | None = None
) -> tuple[STGNet, list[float]]:
    """AdamW on the BCE, classes weighted by their train frequency (as the probes are), seeded."""
    torch.manual_seed(cfg.seed)
    model = model or build_stg(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    positives = float(train.brake.sum())
    pos_weight = (len(train.brake) - positives) / positives if positives else 1.0
    order_rng = np.random.default_rng(cfg.seed)
    history = []
    for _ in range(cfg.epochs):
        model.train()
        losses = []
        for idx in np.array_split(
            order_rng.permutation(len(train.items)), max(1, -(-len(train.items) // cfg.batch_size))
        ):
            batch = collate([train.items[i] for i in idx])
            loss = stg_loss(model(batch), torch.from_numpy(train.brake[idx]), pos_weight)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        history.append(float(np.mean(losses)))
    return model, history


@torch.no_grad()
def predict_stg(model: STGNet, data: GraphSet, batch_size: int = 256) -> np.ndarray:
    model.eval()
    out = [
        torch.sigmoid(model(collate(data.items[i : i + batch_size]))).numpy()
        for i in range(0, len(data.items), batch_size)
    ]
    return np.concatenate(out) if out else np.zeros(0, np.float32)


def ps_bytes(data: GraphSet) -> float:
    """Mean bytes of one collaborator's serialized graph message (0 when none was sent): the PS of
    Table II, beside the paper's 4.9 KB."""
    sizes = [s for it in data.items for s in it.message_bytes]
    return float(np.mean(sizes)) if sizes else 0.0
