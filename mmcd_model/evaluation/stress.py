"""`mmcd-model stress`: a trained model on a case's test split under each perturbation of
`mmcd_model.evaluation.perturb` → `stress.json`, `stress.md` and one PNG per perturbation (README
"Stress").

Every test frame is encoded once per model (`MMCDModel.encode`, each vehicle's own sensors);
each grid cell then perturbs what reaches the ego and runs only the ego's side
(`MMCDModel.decide`), so a cell costs the fusion, not the encoders; a cell whose inputs come out
bit-identical to the clean ones (zero strength; pose noise on an RGB model) reuses the clean
pass. Latency needs earlier frames of the same trial: the shards hold a trial's frames in key
order, so a short per-trial history gives frame t − k. `--frame-stride k` evaluates every k-th
frame of a trial (earlier frames are still decoded for latency).

Rows: `model` (--ckpt), `student` (--student, an RGB-only KD student) and `switching`, a policy
that uses the model while the ego's LiDAR works and the student otherwise (the paper's premise:
a LiDAR may fail at test time). Switching differs from the model only under `lidar_failure`;
elsewhere the ego's LiDAR is always there, so it is reported there only.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch

from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_data.io import progress
from mmcd_model.data import inference, loader
from mmcd_model.data.batch import model_view, to_device
from mmcd_model.data.case_folder import CaseSplit, check_collaboration, check_modalities, open_split
from mmcd_model.evaluation import perturb, stress_report
from mmcd_model.evaluation.evaluate import message_source
from mmcd_model.evaluation.metrics import metrics_by_scenario
from mmcd_model.nets import batch_keys as BK
from mmcd_model.nets import checkpoint as ck
from mmcd_model.nets import message_codec
from mmcd_model.nets.batch_keys import LIDAR_MASK, LIDAR_TO_EGO, RGB_MASK
from mmcd_model.nets.config import ModelConfig, modalities_of
from mmcd_model.training import distributed

MODEL, STUDENT, SWITCHING = "model", "student", "switching"
# PS of the rows that do not recode the message: as the model's own link sends it.
OWN_CODEC = "own"
STALE_KEYS = (RGB_MASK, LIDAR_MASK, LIDAR_TO_EGO, perturb.EGO_TO_WORLD)


@dataclass(frozen=True)
class StressConfig:
    ckpt: str
    data: str  # DATASET/cases/X/test, or its s3:// URL (read from a local copy)
    out: str
    student: str | None = None
    seed: int = 0
    perturbations: tuple[str, ...] = tuple(perturb.PERTURBATIONS)
    frame_stride: int = 1  # evaluate frames whose index in the trial is a multiple of this
    batch_size: int = 16
    device: str = "auto"
    threshold: float = 0.5

    def __post_init__(self) -> None:
        object.__setattr__(self, "perturbations", perturb.check_names(self.perturbations))
        if not self.perturbations:
            raise UserError("name at least one perturbation")
        if self.frame_stride < 1 or self.batch_size < 1:
            raise UserError("frame stride and batch size must be ≥ 1")


@dataclass
class Member:
    role: str
    path: str
    model: torch.nn.Module
    mcfg: ModelConfig
    trained_on: str | None
    # sample key → its messages {modality: (V, ...)}, for the frames of the last chunk: the
    # next chunk's frames t − k are often among them (latency)
    recent: dict = field(default_factory=dict)

    def reads(self) -> tuple[str, ...]:
        """The batch fields `decide` reads besides the messages."""
        return tuple(
            k
            for k, on in (
                (RGB_MASK, self.mcfg.use_rgb),
                (LIDAR_MASK, self.mcfg.use_lidar),
                (LIDAR_TO_EGO, self.mcfg.use_lidar),
            )
            if on
        )


@dataclass
class Grid:
    """Per cell (perturbation, strength, role) the logits of every evaluated frame."""

    logits: dict = field(default_factory=dict)
    targets: list = field(default_factory=list)
    scenarios: list = field(default_factory=list)
    ps: dict = field(default_factory=dict)  # role → codec → {modality: bytes}

    def add(self, cell: tuple, logits: torch.Tensor) -> None:
        self.logits.setdefault(cell, []).append(logits.float().cpu())


def run(cfg: StressConfig) -> dict:
    members, split = load(cfg)
    device = distributed.pick_device(cfg.device)
    for m in members:
        m.model.to(device)
    names = applicable(cfg.perturbations, members[0].mcfg.collaborative)
    started = time.perf_counter()
    grid = evaluate_grid(cfg, members, split, names, device)
    seconds = time.perf_counter() - started
    result = summary(cfg, members, split, names, grid)
    timing = {
        "seconds": seconds,
        "frames": len(grid.targets),
        "frames_per_s": len(grid.targets) / seconds,
        "cells": len(grid.logits),
        "device": str(device),
    }
    stress_report.write(Path(cfg.out), result, timing)
    print(stress_report.markdown(result))
    print(
        f"{timing['frames']} frames × {timing['cells']} cells in {seconds:.1f} s "
        f"({timing['frames_per_s']:.1f} frames/s) on {device}"
    )
    return result


def applicable(names: tuple[str, ...], collaborative: bool) -> tuple[str, ...]:
    """Perturbations of collaborators mean nothing for a solo model: they are left out."""
    return tuple(
        n for n in names if collaborative or not perturb.PERTURBATIONS[n].collaborators_only
    )


# --- models and their checks ------------------------------------------------------------------
def load(cfg: StressConfig) -> tuple[list[Member], CaseSplit]:
    split = open_split(cfg.data, "test")
    model = _member(MODEL, cfg.ckpt)
    check_modalities(split, modalities_of(model.mcfg), exact=True)
    check_collaboration(split, model.mcfg.collaborative)
    members = [model]
    if cfg.student:
        members.append(_student(cfg, model, split))
    return members, split


def _member(role: str, path: str) -> Member:
    model, ckpt = ck.load_checkpoint(Path(path))
    return Member(
        role, path, model, ck.model_config_of(ckpt, Path(path)), ckpt["config"].get("case")
    )


def _student(cfg: StressConfig, teacher: Member, split: CaseSplit) -> Member:
    if not teacher.mcfg.use_lidar:
        raise UserError(
            f"{cfg.ckpt}: --student needs a LiDAR model as --ckpt (the switching policy uses it "
            "while the ego's LiDAR works); this one uses RGB only"
        )
    student = _member(STUDENT, cfg.student)
    if student.mcfg.use_lidar or not student.mcfg.use_rgb:
        raise UserError(
            f"{cfg.student}: a student must be an RGB-only model (case D); this one uses "
            f"{'+'.join(sorted(modalities_of(student.mcfg)))}"
        )
    if schema.MODALITY_RGB not in split.modalities:
        raise UserError(
            f"{split.folder}: case {split.case.folder} test shards hold no RGB, "
            "which the student needs"
        )
    # One decoded batch feeds both models, so they must take the same samples.
    for name in ("collaborative", "max_agents", "image_shape"):
        if getattr(student.mcfg, name) != getattr(teacher.mcfg, name):
            raise UserError(
                f"{cfg.student}: student {name} = {getattr(student.mcfg, name)} but the model's is "
                f"{getattr(teacher.mcfg, name)}; "
                "stress a student with the teacher it was trained with"
            )
    return student


# --- the frames -------------------------------------------------------------------------------
@dataclass
class Chunk:
    samples: list[dict]  # the frames evaluated
    extra: list[dict]  # earlier frames latency needs that are not among them
    stale: dict[
        int, list[int]
    ]  # lag k → per evaluated frame, its frame t − k's row in samples + extra


def frame_chunks(cfg: StressConfig, split: CaseSplit, spec, lags: tuple[int, ...]):
    """Chunks of `batch_size` evaluated frames, in shard order, with their stale frames."""
    urls = [str(s.path) for s in sorted(split.shards, key=lambda s: str(s.path))]
    longest = max(lags, default=0)
    history: list[dict] = []
    finished: set[str] = set()
    pending: list[tuple[dict, dict[int, dict]]] = []
    for sample in loader.decoded(urls, spec):
        key = sample[BK.KEY]
        trial, frame = schema.parse_sample_key(key)
        if history and trial != _trial(history[-1]):
            finished.add(_trial(history[-1]))
            history = []
        if trial in finished:
            raise UserError(
                f"{split.folder}: frames of trial {trial} are not contiguous in the shards ({key})"
            )
        if history and frame <= _frame(history[-1]):
            raise UserError(
                f"{split.folder}: frame {key} comes after {history[-1]['key']}; shards must hold a "
                "trial's frames in key order"
            )
        history.append(sample)
        # history[0] is never needed again once history[1] is at least `longest` frames old
        while len(history) > 1 and _frame(history[1]) <= frame - longest:
            history.pop(0)
        if loader.on_stride(frame, cfg.frame_stride):
            pending.append((sample, {k: _at_or_before(history, frame - k) for k in lags}))
        if len(pending) == cfg.batch_size:
            yield _chunk(pending, lags)
            pending = []
    if pending:
        yield _chunk(pending, lags)


def _trial(sample: dict) -> str:
    return schema.parse_sample_key(sample[BK.KEY])[0]


def _frame(sample: dict) -> int:
    return schema.parse_sample_key(sample[BK.KEY])[1]


def _at_or_before(history: list[dict], frame: int) -> dict:
    """The newest frame ≤ `frame`; before the trial's first frame, the first (clamped)."""
    older = [s for s in history if _frame(s) <= frame]
    return older[-1] if older else history[0]


def _chunk(pending: list, lags: tuple[int, ...]) -> Chunk:
    samples = [s for s, _ in pending]
    row = {s[BK.KEY]: i for i, s in enumerate(samples)}
    extra: list[dict] = []
    stale: dict[int, list[int]] = {k: [] for k in lags}
    for _, by_lag in pending:
        for k, s in by_lag.items():
            if s[BK.KEY] not in row:
                row[s[BK.KEY]] = len(samples) + len(extra)
                extra.append(s)
            stale[k].append(row[s[BK.KEY]])
    return Chunk(samples, extra, stale)


def shared_spec(members: list[Member]) -> loader.SampleSpec:
    """One decoded batch feeds every model of the run (its sizes checked alike by `_student`),
    carrying every modality any of them reads."""
    needed = frozenset().union(*(modalities_of(m.mcfg) for m in members))
    spec = loader.spec_for(members[0].mcfg)
    return replace(
        spec, use_rgb=schema.MODALITY_RGB in needed, use_lidar=schema.MODALITY_LIDAR in needed
    )


# --- the grid ---------------------------------------------------------------------------------
def evaluate_grid(
    cfg: StressConfig, members: list[Member], split: CaseSplit, names, device
) -> Grid:
    lags = tuple(perturb.PERTURBATIONS["latency"].strengths) if "latency" in names else ()
    if "link" in names:  # a message that misses its frame is used one frame late
        lags = tuple(sorted({*lags, 1}))
    spec = shared_spec(members)
    grid = Grid()

    def cells(chunk: Chunk) -> None:
        batch = to_device(loader.collate(chunk.samples), device)
        older = to_device(loader.collate(chunk.extra), device) if chunk.extra else None
        grid.targets += batch[BK.BRAKE].cpu().tolist()
        grid.scenarios += batch[BK.SCENARIO]
        ego_lidar = {}
        for m in members:
            ego_lidar[m.role] = _member_cells(cfg, m, batch, older, chunk, names, grid)
        if len(members) > 1 and "lidar_failure" in names:
            _switching(grid, ego_lidar[MODEL])

    chunks = progress.bar(
        frame_chunks(cfg, split, spec, lags), desc=f"stress {split.case.folder}", unit="batch"
    )
    # the one eval loop (mmcd_model.data.inference); a chunk is a grid of passes, not one
    inference.eval_loop([m.model for m in members], chunks, cells)
    return grid


def _member_cells(
    cfg, m: Member, batch: dict, older: dict | None, chunk: Chunk, names, grid: Grid
) -> dict:
    """Every cell of one model on one chunk; returns, per LiDAR failure strength, where the
    ego's LiDAR was still there (the switching policy's rule)."""
    view = model_view(batch, m.mcfg)
    messages = m.model.encode(view)
    clean = m.model.decide(messages, view)
    if m.role not in grid.ps:
        _measure_ps(grid, m, view, messages)
    needs_stale = "latency" in names or "link" in names
    stale = _stale_views(m, view, messages, older, chunk) if needs_stale else {}
    ego_lidar = {}
    for name in names:
        for strength in perturb.PERTURBATIONS[name].strengths:
            if name in perturb.RANDOM:
                got, b = perturb.RANDOM[name](strength, messages, view, cfg.seed)
            elif name == "latency":
                got, b = perturb.latency(messages, view, *stale[strength])
            elif name == "link":
                channel, size = perturb.LINKS[strength], m.model.message.layout.bytes
                one_frame_old = perturb.latency(messages, view, *stale[1])
                got, b = perturb.link(channel, size, messages, view, cfg.seed, one_frame_old)
            else:
                got, b = perturb.compression(strength, messages, view, m.model.message.layout)
            # the same inputs give the same logits: a cell that changed nothing the model reads
            # (zero strength, or a LiDAR perturbation on an RGB model) reuses the clean pass
            same = _unchanged(got, messages) and all(torch.equal(b[k], view[k]) for k in m.reads())
            grid.add((name, strength, m.role), clean if same else m.model.decide(got, b))
            if name == "lidar_failure" and LIDAR_MASK in b:
                ego_lidar[strength] = b[LIDAR_MASK][:, 0].cpu()
    return ego_lidar


def _stale_views(m: Member, view: dict, messages: dict, older: dict | None, chunk: Chunk) -> dict:
    """Per lag k: (messages, batch fields, same-frame flags) of frame t − k, row for row."""
    all_messages, fields = messages, {k: view[k] for k in STALE_KEYS if k in view}
    n = len(chunk.samples)
    keys = list(view[BK.KEY])
    if older is not None:
        older_view = model_view(older, m.mcfg)
        _encode_missing(m, older_view, n)
        keys += older_view[BK.KEY]
        more = {
            mod: torch.stack([m.recent[k][mod] for k in older_view[BK.KEY]]) for mod in messages
        }
        all_messages = {mod: torch.cat((t, more[mod])) for mod, t in messages.items()}
        fields = {k: torch.cat((t, older_view[k])) for k, t in fields.items()}
    m.recent = {k: {mod: t[i] for mod, t in all_messages.items()} for i, k in enumerate(keys)}
    out = {}
    for k, rows in chunk.stale.items():
        index = torch.tensor(rows, device=next(iter(messages.values())).device)
        same = index == torch.arange(n, device=index.device)
        out[k] = (
            {mod: t[index] for mod, t in all_messages.items()},
            {f: t[index] for f, t in fields.items()},
            same,
        )
    return out


def _encode_missing(m: Member, view: dict, size: int) -> None:
    """Encode the frames of `view` not in `m.recent`, `size` at a time (the earlier frames of a
    chunk can be 3× as many as the chunk, and the LiDAR encoder's memory grows with the batch)."""
    missing = [i for i, k in enumerate(view[BK.KEY]) if k not in m.recent]
    for start in range(0, len(missing), size):
        rows = missing[start : start + size]
        piece = {
            k: (v[rows] if isinstance(v, torch.Tensor) else [v[i] for i in rows])
            for k, v in view.items()
        }
        encoded = m.model.encode(piece)
        for j, i in enumerate(rows):
            m.recent[view[BK.KEY][i]] = {mod: t[j] for mod, t in encoded.items()}


def _unchanged(got: dict, messages: dict) -> bool:
    return all(got[mod] is t or torch.equal(got[mod], t) for mod, t in messages.items())


def _measure_ps(grid: Grid, m: Member, view: dict, messages: dict) -> None:
    """PS per message form, from the bytes of the message eval measures PS on."""
    source = message_source(m.model, view)
    if source is None:
        return  # no collaborator in this chunk: try the next
    sample, agent = source
    message = m.model.collaborator_message(view, agent, sample)
    layout = m.model.message.layout
    grid.ps[m.role] = {
        codec: layout.with_codec(codec).encoded_sizes(message) for codec in message_codec.CODECS
    }
    grid.ps[m.role][OWN_CODEC] = layout.encoded_sizes(message)


def _switching(grid: Grid, ego_lidar: dict) -> None:
    for strength, present in ego_lidar.items():
        teacher = grid.logits[("lidar_failure", strength, MODEL)][-1]
        student = grid.logits[("lidar_failure", strength, STUDENT)][-1]
        grid.add(("lidar_failure", strength, SWITCHING), torch.where(present, teacher, student))


# --- the summary ------------------------------------------------------------------------------
def cell_logits(grid: Grid, cell: tuple) -> torch.Tensor:
    return torch.cat(grid.logits[cell])


def summary(cfg: StressConfig, members: list[Member], split: CaseSplit, names, grid: Grid) -> dict:
    targets = torch.tensor(grid.targets)
    roles = [m.role for m in members] + ([SWITCHING] if len(members) > 1 else [])
    perturbations = {}
    for name in names:
        p = perturb.PERTURBATIONS[name]
        points = []
        for strength in p.strengths:
            cells = {}
            for role in roles:
                if (name, strength, role) not in grid.logits:
                    continue
                by = metrics_by_scenario(
                    cell_logits(grid, (name, strength, role)),
                    targets,
                    grid.scenarios,
                    cfg.threshold,
                )
                ps = _cell_ps(grid, role, strength if name == "compression" else OWN_CODEC)
                cells[role] = {
                    "overall": by["all"],
                    "scenarios": {k: v for k, v in by.items() if k != "all"},
                    "ps_bytes": ps,
                    "ps_bytes_total": sum(ps.values()) if ps else None,
                }
                if name == "link":
                    size = next(x for x in members if x.role == role).model.message.layout.bytes
                    cells[role]["link"] = perturb.LINKS[strength].facts(size)
            points.append({"strength": strength, "models": cells})
        perturbations[name] = {"parameter": p.parameter, "points": points}
    skipped = [n for n in cfg.perturbations if n not in names]
    return {
        "format": "mmcd.stress/1",
        "config": summary_config(cfg),
        "data": split.named_as,  # as given: an s3:// split is named by its URL, not its copy
        "case": split.case.folder,
        "models": {
            m.role: {
                "checkpoint": m.path,
                "trained_on": m.trained_on,
                "modalities": sorted(modalities_of(m.mcfg)),
            }
            for m in members
        },
        "switching": "model where the ego's LiDAR is present, else student"
        if len(members) > 1
        else None,
        "n_frames": len(grid.targets),
        "n_brake_frames": int(targets.sum()),
        "perturbations": perturbations,
        "skipped": {n: "a solo model has no collaborators" for n in skipped},
    }


def summary_config(cfg: StressConfig) -> dict:
    return {**asdict(cfg), "perturbations": list(cfg.perturbations)}


def _cell_ps(grid: Grid, role: str, codec: str) -> dict:
    """PS of a row: switching needs both models' messages from every collaborator."""
    roles = [MODEL, STUDENT] if role == SWITCHING else [role]
    out: dict[str, int] = {}
    for r in roles:
        for modality, n in grid.ps.get(r, {}).get(codec, {}).items():
            out[f"{r}.{modality}" if role == SWITCHING else modality] = n
    return out
