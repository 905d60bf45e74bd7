"""One epoch of training from the decoded cache, the validation score, and the KD teacher's logits.

The teacher of a KD student is frozen, so its logit for a train sample never changes: it is
computed once, in eval mode on the un-augmented sample (`teacher_logits`), and cached beside the
decoded cache, instead of a teacher forward pass every step. The student's input may be augmented
while the teacher's soft target is that of the clean sample, the usual choice when the teacher is
fixed (the target says what the clean scene calls for).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mmcd_data.dataset.samples import encode_array
from mmcd_data.io import progress
from mmcd_data.io.atomic import atomic_path
from mmcd_data.report.metrics import adr_of_counts, balanced_accuracy, decision_counts, ir_of_counts
from mmcd_model.data import augment, inference
from mmcd_model.data.batch import model_view, to_device
from mmcd_model.data.cache import DecodedCache, file_sha256
from mmcd_model.evaluation.metrics import OVERALL, metrics_by_scenario, predictions
from mmcd_model.nets import auxiliary
from mmcd_model.nets import batch_keys as BK
from mmcd_model.nets.config import ModelConfig
from mmcd_model.nets.kd import BrakeWeight, bce_loss, kd_loss
from mmcd_model.training import distributed, train_order
from mmcd_model.training.config import KDSettings, TrainSettings

EVAL_BATCH = 32


def predict(
    model: torch.nn.Module,
    cache: DecodedCache,
    rows: np.ndarray,
    mcfg: ModelConfig,
    device: torch.device,
    forward=None,
) -> torch.Tensor:
    """Eval-mode logits (len(rows),) for cache rows, through the one eval loop
    (`mmcd_model.data.inference`); the model's mode is restored afterwards. `forward(model, view)`
    replaces `model(view)` for another output of the model (e.g. a feature)."""

    def view_forward(m: torch.nn.Module, batch: dict) -> torch.Tensor:
        view = model_view(batch, mcfg)
        return m(view) if forward is None else forward(m, view)

    batches = (cache.batch(rows[i : i + EVAL_BATCH]) for i in range(0, len(rows), EVAL_BATCH))
    return inference.predict_batches(model, batches, device, view_forward)


def teacher_logits(
    teacher, tcfg: ModelConfig, teacher_path: Path, cache: DecodedCache, device: torch.device
) -> torch.Tensor:
    """The frozen teacher's logit for every cache row, computed once and kept in the cache folder
    under the teacher checkpoint's sha256."""
    path = cache.folder / f"teacher-{file_sha256(teacher_path)[:16]}.npy"
    values = _cached_array(path, (len(cache),))
    if values is None:
        values = (
            predict(teacher, cache, np.arange(len(cache)), tcfg, device).numpy().astype(np.float32)
        )
        _save_array(path, values)
    return torch.from_numpy(values)


def teacher_features(
    teacher, tcfg: ModelConfig, teacher_path: Path, cache: DecodedCache, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    """The frozen teacher's per-agent LiDAR feature for every cache row, (N, V, D) and its mask
    (N, V), computed once (eval mode, clean samples) and kept beside its logits."""
    n, v = len(cache), cache.arrays[BK.LIDAR_MASK].shape[1]
    path = cache.folder / f"teacher-features-{file_sha256(teacher_path)[:16]}.npy"
    values = _cached_array(path, (n, v, tcfg.lidar_feature_dim))
    if values is None:
        values = (
            predict(
                teacher,
                cache,
                np.arange(n),
                tcfg,
                device,
                forward=lambda t, view: auxiliary.teacher_agent_features(t, view)[0],
            )
            .numpy()
            .astype(np.float32)
        )
        _save_array(path, values)
    return torch.from_numpy(values), torch.from_numpy(
        np.asarray(cache.arrays[BK.LIDAR_MASK]).copy()
    )


def _cached_array(path: Path, shape: tuple[int, ...]) -> np.ndarray | None:
    if path.is_file():
        values = np.load(path, allow_pickle=False)
        if values.shape == shape:
            return values
    return None


def _save_array(path: Path, values: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(encode_array(values))  # the dataset's one .npy encoder


def brake_weights(brake_weight: float | dict[str, float], scenarios: list[str]) -> BrakeWeight:
    """The loss's brake-frame weight for frames of `scenarios`: the one number, or each frame's
    scenario's number (brake_weight = "balanced_per_scenario", mmcd_model.training.train)."""
    if isinstance(brake_weight, dict):
        return torch.tensor([brake_weight[s] for s in scenarios], dtype=torch.float32)
    return brake_weight


def validation_row(
    model,
    cache: DecodedCache,
    rows: np.ndarray,
    mcfg: ModelConfig,
    device: torch.device,
    brake_weight: float | dict[str, float],
) -> dict:
    """Eval-mode ADR, IR, loss and score on the validation rows. Score = balanced accuracy,
    (ADR + drive-frame recall) / 2: "always brake" and "never brake" both score 0.5, so neither
    can be chosen over a model that separates the two (measured: (ADR + IR) / 2 chose an
    always-brake epoch, 0.5 + brake share / 2)."""
    if len(rows) == 0:
        return {}
    logits = predict(model, cache, rows, mcfg, device)
    targets = torch.from_numpy(cache.brake[rows])
    overall = metrics_by_scenario(logits, targets, [cache.scenarios[i] for i in rows])[OVERALL]
    weight = brake_weights(brake_weight, [cache.scenarios[i] for i in rows])
    return {
        "val_loss": float(bce_loss(logits, targets, weight)),
        "val_adr": overall["adr"],
        "val_ir": overall["ir"],
        "val_score": balanced_accuracy(predictions(logits), targets > 0.5),
    }


@dataclass
class Trainer:
    # the run's [train] settings as they are: epochs, chunks, the rate and its schedule, the
    # gradient clip and the augmentation
    train: TrainSettings
    mcfg: ModelConfig
    # DDP-wrapped when distributed; an auxiliary.TrainingModel (model + heads) when aux.active
    model: torch.nn.Module
    optimizer: torch.optim.Optimizer
    plan: train_order.TrainPlan
    cache: DecodedCache
    ranks: distributed.Ranks
    teacher_logits: torch.Tensor | None = None  # per cache row (KD student)
    kd: KDSettings = KDSettings()  # the soft term's settings, with teacher_logits
    step: int = 0
    brake_weight: float | dict[str, float] = 1.0  # one number, or one per scenario
    aux: auxiliary.AuxWeights = auxiliary.AuxWeights()
    teacher_features: tuple[torch.Tensor, torch.Tensor] | None = (
        None  # per cache row (feature distillation)
    )
    # The progress bar counts epochs from here (a phase of a longer run, e.g. an AML round, whose
    # epoch indices keep the run's data order); the history rows keep the run's own index.
    first_epoch: int = 0

    @property
    def total_steps(self) -> int:
        return self.plan.steps * self.train.epochs

    def loss(self, batch: dict, rows: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        view = model_view(batch, self.mcfg)
        aux_terms: dict[str, torch.Tensor] = {}
        if self.aux.active:
            targets = {k: batch[k] for k in BK.TARGET_KEYS if k in batch}
            features = None
            if self.teacher_features is not None:
                index = torch.from_numpy(rows)
                features = tuple(t[index].to(self.ranks.device) for t in self.teacher_features)
            logits, aux_terms = self.model(view, targets, features)
        else:
            logits = self.model(view)
        weight = brake_weights(
            self.brake_weight, batch[BK.SCENARIO]
        )  # bce_loss moves it to the logits
        if self.teacher_logits is None:
            loss = bce_loss(logits, batch[BK.BRAKE], weight)
        else:
            teacher = self.teacher_logits[torch.from_numpy(rows)].to(logits.device)
            loss = kd_loss(
                logits,
                teacher,
                batch[BK.BRAKE],
                self.kd.temperature,
                self.kd.alpha,
                weight,
                soft_on=self.kd.soft_on,
                weigh_soft=self.kd.weigh_soft,
            )
        return loss + sum(aux_terms.values()), logits

    def epoch(self, epoch: int) -> dict:
        self.model.train()
        # sums over this rank: loss × n, n, brake frames, detected brake frames, correct frames
        stats = torch.zeros(5, dtype=torch.float64)
        started = time.perf_counter()
        batches = self.plan.batches(epoch)
        bar = progress.bar(
            batches,
            desc=f"epoch {epoch + 1 - self.first_epoch}/{self.train.epochs}",
            unit="step",
            here=self.ranks.main,
        )
        for i, global_batch in enumerate(bar):
            self._set_lr()
            self.optimizer.zero_grad(set_to_none=True)
            chunks = self.plan.rank_chunks(global_batch, self.ranks.rank, self.train.chunks)
            for j, (slot, rows) in enumerate(chunks):
                batch = augment.apply(
                    self.cache.batch(rows), self.train.augment, self.plan.generator(epoch, i, slot)
                )
                batch = to_device(batch, self.ranks.device)
                with distributed.no_sync(self.model, last=j == len(chunks) - 1):
                    loss, logits = self.loss(batch, rows)
                    (loss / len(chunks)).backward()
                stats += chunk_stats(loss.detach(), logits.detach(), batch[BK.BRAKE])
            if self.train.grad_clip:
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.train.grad_clip)
            self.optimizer.step()
            self.step += 1
            bar.set_postfix(loss=f"{float(stats[0] / max(stats[1], 1)):.4f}")
        total = distributed.all_sum(stats, self.ranks)
        seconds = time.perf_counter() - started
        n, n_brake = float(total[1]), float(total[2])
        return {
            "epoch": epoch + 1,
            "step": self.step,
            "lr": self._lr(),
            "loss": float(total[0]) / n,
            "adr": adr_of_counts(float(total[3]), n_brake),
            "ir": ir_of_counts(float(total[4]), n),
            "samples": int(n),
            "seconds": seconds,
            "samples_per_s": n / seconds,
        }

    def _lr(self) -> float:
        return train_order.learning_rate(
            self.train.lr, self.train.lr_schedule, self.train.warmup, self.step, self.total_steps
        )

    def _set_lr(self) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = self._lr() * group.get("lr_scale", 1.0)


def chunk_stats(loss: torch.Tensor, logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """loss × n and `decision_counts` of one chunk, summed over the epoch (and its processes) into
    the epoch's ADR and IR. The decision is logit ≥ 0: σ(logit) ≥ 0.5 as eval decides
    (`mmcd_model.evaluation.metrics.predictions`) but for a logit just below 0 (above about
    −1.3e-7), whose float32 σ rounds to 0.5; kept so that log.csv's train columns stay as they
    were."""
    n, n_brake, detected, correct = decision_counts(logits.float().cpu() >= 0, targets.cpu() > 0.5)
    return torch.tensor([float(loss) * n, n, n_brake, detected, correct], dtype=torch.float64)
