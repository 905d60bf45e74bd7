"""`mmcd-model fit`: train a teacher / plain model with BCE, or an RGB student by distillation.

Paper §III-C and §IV-A: Adam, lr 1e-3, batch 32, 200 epochs (preset `paper`). The case folder
decides the modalities (`ModelConfig.for_case` on the case's test modalities: what the model has
when deployed); Case D trains the RGB student from a frozen teacher that sees the same samples
with both modalities. One process or `torchrun --nproc_per_node N -m mmcd_model.train ...`.

Outputs in `--out`: `last.pt` (every epoch), `best.pt`, `config.json`, `log.csv`, `loss.png`,
`adr.png`, `ir.png`. The paper has no validation split and selecting on the test split would leak,
so `best.pt` is the epoch with the lowest mean training loss (the objective itself), and the
train-set ADR / IR of each epoch are logged beside it.

`--resume` continues from `last.pt` exactly: the data order is a function of (seed, epoch), and
the optimiser and RNG states are restored, so an interrupted run ends with the same weights as an
uninterrupted one (a run stopped mid-epoch repeats that epoch from its start).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from tqdm import tqdm

from mmcd_data.errors import UserError
from mmcd_data import schema
from mmcd_data.atomic import write_json
from mmcd_model import checkpoint as ck
from mmcd_model import data, distributed, runlog, slots
from mmcd_model.case_folder import case_root, check_collaboration, check_modalities, open_split
from mmcd_model.config import ModelConfig
from mmcd_model.presets import load_preset

ABLATIONS = {"no_self_attention": {"self_attention": False}, "concat": {"aggregator": "concat"}}
# Settings that change the run's result: a resumed run must have the same ones.
RESUME_KEYS = ("data", "teacher", "ablation", "rgb_weights", "seed", "batch_size", "lr", "workers",
               "shuffle_buffer", "frame_stride", "kd_temperature", "kd_alpha", "brake_weight", "model")


@dataclass(frozen=True)
class FitConfig:
    data: str  # a case folder, DATASET/cases/X
    out: str
    preset: str = "cpu"
    teacher: str | None = None  # a teacher's best.pt: train a student by distillation (Case D)
    resume: bool = False
    ablation: str | None = None  # "no_self_attention" or "concat" (paper Tables IV, V)
    rgb_weights: str | None = None  # a torchvision resnet18 state dict file for the RGB trunk
    seed: int = 0
    device: str = "auto"
    epochs: int = 200
    batch_size: int = 32
    lr: float = 1e-3
    workers: int = 0
    shuffle_buffer: int = 64
    frame_stride: int = 1
    kd_temperature: float = 3.0
    kd_alpha: float = 0.5
    # Weight of brake frames in the BCE term: a number, or "balanced" = drive frames / brake
    # frames of the train split's manifest. The paper's plain BCE is 1.0 (preset `paper`).
    brake_weight: float | str = 1.0
    model: dict = field(default_factory=dict)  # ModelConfig sizes from the preset

    def __post_init__(self) -> None:
        if self.ablation is not None and self.ablation not in ABLATIONS:
            raise ValueError(f"ablation must be one of {', '.join(ABLATIONS)}, not {self.ablation!r}")
        if self.epochs < 1 or self.batch_size < 1 or self.frame_stride < 1 or self.workers < 0:
            raise ValueError("epochs, batch size and frame stride must be ≥ 1 and workers ≥ 0")
        if self.brake_weight != "balanced" and not (isinstance(self.brake_weight, (int, float)) and self.brake_weight > 0):
            raise ValueError(f"brake_weight must be a positive number or 'balanced', not {self.brake_weight!r}")


def fit_config(data: str, out: str, preset: str = "cpu", epochs: int | None = None, workers: int | None = None,
               **options) -> FitConfig:
    """A FitConfig from a preset plus the command line (which wins where it is given)."""
    p = load_preset(preset)
    t, kd = p["train"], p["kd"]
    keys = ("epochs", "batch_size", "lr", "workers", "shuffle_buffer", "frame_stride", "brake_weight")
    settings = {k: t[k] for k in keys if k in t}
    if "temperature" in kd:
        settings["kd_temperature"] = kd["temperature"]
    if "alpha" in kd:
        settings["kd_alpha"] = kd["alpha"]
    if epochs is not None:
        settings["epochs"] = epochs
    if workers is not None:
        settings["workers"] = workers
    settings.update(options)
    return FitConfig(data=str(data), out=str(out), preset=str(preset), model=p["model"], **settings)


def model_config(cfg: FitConfig, case: schema.Case) -> ModelConfig:
    sizes = dict(cfg.model)
    if "keypoints" in sizes:
        sizes["keypoints"] = tuple(sizes["keypoints"])
    sizes.update(ABLATIONS.get(cfg.ablation, {}))
    try:
        return ModelConfig.for_case(case, "test", **sizes)
    except TypeError as e:
        raise UserError(f"preset {cfg.preset}: bad [model] table ({e})") from None


# --- the teacher -------------------------------------------------------------------------------
def load_teacher(path: Path, student: ModelConfig, device: torch.device) -> tuple[torch.nn.Module, ModelConfig]:
    model, ckpt = ck.load_checkpoint(path)
    tcfg = ck.model_config_of(ckpt, path)
    if not tcfg.use_lidar:
        raise UserError(f"{path}: a teacher must use LiDAR (train it on case C); this one uses RGB only")
    # The loader builds one batch for both, so the teacher must take the student's sample sizes.
    for name in ("collaborative", "max_agents", "image_size", "lidar_points"):
        if getattr(tcfg, name) != getattr(student, name):
            raise UserError(f"{path}: teacher {name} = {getattr(tcfg, name)} but the student's preset has "
                            f"{getattr(student, name)}; train both with the same preset")
    model.to(device).eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model, tcfg


def model_view(batch: dict, mcfg: ModelConfig) -> dict:
    """The batch as a model sees it: a student never receives the LiDAR its teacher gets."""
    drop = set()
    if not mcfg.use_lidar:
        drop |= {"lidar", "lidar_mask"}
    if not mcfg.use_rgb:
        drop |= {"rgb", "rgb_mask"}
    return {k: v for k, v in batch.items() if k not in drop}


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


# --- one epoch ---------------------------------------------------------------------------------
@dataclass
class Trainer:
    cfg: FitConfig
    mcfg: ModelConfig
    model: torch.nn.Module  # DDP-wrapped when distributed
    optimizer: torch.optim.Optimizer
    plan: slots.TrainPlan
    ranks: distributed.Ranks
    teacher: torch.nn.Module | None = None
    teacher_cfg: ModelConfig | None = None
    step: int = 0
    brake_weight: float = 1.0  # resolved from FitConfig.brake_weight

    def loss(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        from mmcd_model.kd import bce_loss, kd_loss

        logits = self.model(model_view(batch, self.mcfg))
        if self.teacher is None:
            return bce_loss(logits, batch["brake"], self.brake_weight), logits
        with torch.no_grad():
            teacher_logits = self.teacher(model_view(batch, self.teacher_cfg))
        loss = kd_loss(logits, teacher_logits, batch["brake"], self.cfg.kd_temperature, self.cfg.kd_alpha,
                       self.brake_weight)
        return loss, logits

    def epoch(self, epoch: int) -> dict:
        self.model.train()
        # sums over this rank: loss × n, n, brake frames, detected brake frames, correct frames
        stats = torch.zeros(5, dtype=torch.float64)
        started = time.perf_counter()
        steps = slots.train_steps(self.plan, epoch, self.ranks.rank, self.cfg.workers)
        bar = tqdm(steps, total=self.plan.steps, desc=f"epoch {epoch + 1}/{self.cfg.epochs}", unit="step",
                   disable=not self.ranks.main, leave=False)
        for chunks in bar:
            self.optimizer.zero_grad(set_to_none=True)
            for i, chunk in enumerate(chunks):
                batch = to_device(chunk, self.ranks.device)
                # A global batch is one chunk per slot; the mean over slots is the batch mean.
                with distributed.no_sync(self.model, last=i == len(chunks) - 1):
                    loss, logits = self.loss(batch)
                    (loss / len(chunks)).backward()
                stats += chunk_stats(loss.detach(), logits.detach(), batch["brake"])
            self.optimizer.step()
            self.step += 1
            bar.set_postfix(loss=f"{float(stats[0] / max(stats[1], 1)):.4f}")
        total = distributed.all_sum(stats, self.ranks)
        seconds = time.perf_counter() - started
        n, n_brake = float(total[1]), float(total[2])
        return {
            "epoch": epoch + 1, "step": self.step, "loss": float(total[0]) / n,
            "adr": float(total[3]) / n_brake if n_brake else float("nan"), "ir": float(total[4]) / n,
            "samples": int(n), "seconds": seconds, "samples_per_s": n / seconds,
        }


def chunk_stats(loss: torch.Tensor, logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    predicted = logits.float().cpu() >= 0  # σ(z) ≥ 0.5, as mmcd_model.metrics
    brake = targets.cpu() > 0.5
    n = len(targets)
    return torch.tensor([float(loss) * n, n, int(brake.sum()), int((predicted & brake).sum()),
                         int((predicted == brake).sum())], dtype=torch.float64)


# --- the run -----------------------------------------------------------------------------------
def run(cfg: FitConfig) -> dict:
    """Train; returns the metrics history (per epoch)."""
    ranks = distributed.start(cfg.device)
    try:
        return _run(cfg, ranks)
    finally:
        distributed.stop(ranks)


def _run(cfg: FitConfig, ranks: distributed.Ranks) -> dict:
    out = Path(cfg.out)
    split = open_split(Path(cfg.data), "train")
    case = split.case
    mcfg = model_config(cfg, case)
    if case.name == "D" and cfg.teacher is None:
        raise UserError(f"{cfg.data}: case D trains the RGB student by distillation: pass --teacher runs/teacher/best.pt")
    if cfg.teacher is not None and case.name != "D":
        raise UserError(f"{cfg.data}: --teacher distils into an RGB student on case D; this folder is case {case.folder}")
    teacher, tcfg = (None, None)
    if cfg.teacher is not None:
        teacher, tcfg = load_teacher(Path(cfg.teacher), mcfg, ranks.device)
    needed = modalities_of(mcfg) | (modalities_of(tcfg) if tcfg else frozenset())
    check_modalities(split, needed, exact=True)
    check_collaboration(split, mcfg.collaborative)
    spec = data.spec_for(mcfg, cfg.frame_stride, needed)
    plan = slots.make_plan(split.shards, spec, cfg.batch_size, ranks.world_size, cfg.workers, cfg.seed, cfg.shuffle_buffer)

    from mmcd_model.model import build_model

    torch.manual_seed(cfg.seed)  # the same initial weights on every rank and every rerun
    model = build_model(mcfg)
    if cfg.rgb_weights:
        from mmcd_model.resnet import load_torchvision_weights

        if model.rgb is None:
            raise UserError(f"{cfg.rgb_weights}: --rgb-weights needs a model that uses RGB (case {case.folder} does not)")
        load_torchvision_weights(model.rgb.encoder.trunk, cfg.rgb_weights)
    model.to(ranks.device)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    history, start_epoch, step = _resume_or_start(cfg, out, model, optimizer, mcfg)
    weight = resolve_brake_weight(cfg.brake_weight, Path(cfg.data))
    trainer = Trainer(cfg, mcfg, distributed.wrap(model, ranks), optimizer, plan, ranks, teacher, tcfg, step, weight)
    if ranks.main:
        write_json(out / schema.RESOLVED_CONFIG, resolved(cfg, mcfg, case, plan) | {"brake_weight": weight})
    for epoch in range(start_epoch, cfg.epochs):
        row = trainer.epoch(epoch)
        history.append(row)
        if ranks.main:
            _save_epoch(cfg, out, model, optimizer, mcfg, case, plan, history, trainer.step)
            print(f"epoch {row['epoch']}/{cfg.epochs}  loss {row['loss']:.4f}  ADR {row['adr']:.3f}  "
                  f"IR {row['ir']:.3f}  {row['samples_per_s']:.1f} samples/s", flush=True)
        distributed.barrier(ranks)
    return {"history": history, "out": str(out)}


def parse_brake_weight(text: str) -> float | str:
    """'balanced' or a number, as the command line gives it."""
    if text == "balanced":
        return text
    try:
        return float(text)
    except ValueError:
        raise UserError(f"--brake-weight must be a number or 'balanced', not {text!r}") from None


def resolve_brake_weight(setting: float | str, data: Path) -> float:
    """A number as given; "balanced" = drive frames / brake frames among the train split's rows of
    the case manifest (the split the model learns from: the test split is never looked at)."""
    if setting != "balanced":
        return float(setting)
    from mmcd_data.manifest import read_manifest

    root, _ = case_root(data)
    path = root / schema.MANIFEST
    if not path.is_file():
        raise UserError(f"{path}: brake_weight = 'balanced' needs the case manifest (run `mmcd-data split`)")
    train = [r for r in read_manifest(path) if str(r["shard"]).startswith("train/")]
    brake = sum(int(r["brake"]) for r in train)
    if not train or brake == 0:
        raise UserError(f"{path}: brake_weight = 'balanced' needs brake frames in the train split; it has none")
    return (len(train) - brake) / brake


def modalities_of(mcfg: ModelConfig) -> frozenset[str]:
    return frozenset(m for m, on in ((schema.MODALITY_RGB, mcfg.use_rgb), (schema.MODALITY_LIDAR, mcfg.use_lidar)) if on)


def resolved(cfg: FitConfig, mcfg: ModelConfig, case: schema.Case, plan: slots.TrainPlan) -> dict:
    return {"fit": asdict(cfg), "case": case.folder, "model_config": mcfg.to_dict(),
            "steps_per_epoch": plan.steps, "train_samples": plan.n_samples, "slots": plan.slots}


def _resume_or_start(cfg: FitConfig, out: Path, model, optimizer, mcfg: ModelConfig) -> tuple[list, int, int]:
    last = out / "last.pt"
    if not cfg.resume:
        if last.exists():
            raise UserError(f"{last}: the output folder already holds a run; pass --resume to continue it or use another --out")
        return [], 0, 0
    if not last.exists():
        return [], 0, 0  # nothing to resume yet: a fresh start, so a rerun command is idempotent
    ckpt = ck.read_checkpoint(last)
    saved = ckpt["config"].get("fit", {})
    now = asdict(cfg)
    differ = [k for k in RESUME_KEYS if saved.get(k) != now.get(k)]
    if differ:
        raise UserError(f"{last}: was trained with different {', '.join(differ)}; resume with the same settings")
    if ck.model_config_of(ckpt, last) != mcfg:
        raise UserError(f"{last}: checkpoint model shape differs from this run's model config")
    ck.load_weights(model, ckpt["model"], last)
    optimizer.load_state_dict(ckpt["optimizer"])
    ck.restore_rng(ckpt["rng"])
    return list(ckpt["metrics"]["history"]), int(ckpt["epoch"]), int(ckpt["step"])


def _save_epoch(cfg, out: Path, model, optimizer, mcfg, case, plan, history: list[dict], step: int) -> None:
    best_loss = min(r["loss"] for r in history)
    is_best = history[-1]["loss"] == best_loss
    best_epoch = next(r["epoch"] for r in history if r["loss"] == best_loss)
    ckpt = {
        "model": model.state_dict(), "optimizer": optimizer.state_dict(), "step": step,
        "epoch": history[-1]["epoch"], "config": resolved(cfg, mcfg, case, plan), "model_config": mcfg.to_dict(),
        "metrics": {"history": history, "best_epoch": best_epoch, "selection": "lowest mean training loss"},
        "rng": ck.rng_state(),
    }
    ck.save_checkpoint(out / "last.pt", ckpt)
    if is_best:
        ck.save_checkpoint(out / "best.pt", ckpt)
    runlog.write_csv(out / "log.csv", history)
    runlog.write_plots(out, history)


def main() -> None:
    """`torchrun --nproc_per_node N -m mmcd_model.train --data ... --out ...` (the fit options)."""
    import typer

    from cli.model_commands import fit

    typer.run(fit)


if __name__ == "__main__":
    main()
