"""`mmcd-model eval`: a checkpoint on a case's test split → `metrics.json` and a table.

Paper §IV-A metrics, per scenario and overall: ADR (recall of brake frames), IR (accuracy) and PS
(the bytes one collaborator sends: the real `collaborator_message` of a test frame coded as it
crosses the link, `MMCDModel.message_bytes`; the paper's sizes give 1.0 KiB for RGB, 65.5 KiB for
LiDAR). A model whose link is lossy is scored on what the ego decoded from those bytes. The test
data must hold exactly the modalities the model uses (a Case D student on Case D test shards; a
teacher on Case C test shards): anything else is the wrong case and a clear error. Also reported:
eval samples/s and peak memory.
"""

from __future__ import annotations

import resource
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from mmcd_data.io import progress
from mmcd_data.io.atomic import write_json
from mmcd_data.io.strict_json import to_plain
from mmcd_data.report.missing import format_figure
from mmcd_model.data import loader
from mmcd_model.data.case_folder import check_collaboration, check_modalities, open_split
from mmcd_model.data.inference import predict_batches
from mmcd_model.evaluation.metrics import (
    OVERALL,
    format_size,
    metrics_by_scenario,
)
from mmcd_model.nets import batch_keys as BK
from mmcd_model.nets import checkpoint as ck
from mmcd_model.nets.config import modalities_of
from mmcd_model.training import distributed

METRICS_FILE = "metrics.json"


@dataclass(frozen=True)
class EvalConfig:
    ckpt: str
    data: str  # DATASET/cases/X/test (or the case folder: its test split)
    out: str | None = None  # default: metrics.json beside the checkpoint
    batch_size: int = 16
    workers: int = 0
    device: str = "auto"
    threshold: float = 0.5

    @property
    def out_path(self) -> Path:
        return Path(self.out) if self.out else Path(self.ckpt).parent / METRICS_FILE


def run(cfg: EvalConfig) -> dict:
    model, ckpt = ck.load_checkpoint(Path(cfg.ckpt))
    mcfg = ck.model_config_of(ckpt, Path(cfg.ckpt))
    split = open_split(cfg.data, "test")
    check_modalities(split, modalities_of(mcfg), exact=True)
    check_collaboration(split, mcfg.collaborative)
    device = distributed.pick_device(cfg.device)
    model.to(device)
    targets, scenarios, message = [], [], None

    def keep(batch: dict, _logits) -> None:
        nonlocal message
        targets.append(batch[BK.BRAKE].cpu())
        scenarios.extend(batch[BK.SCENARIO])
        if message is None:
            message = collaborator_message(model, batch)

    started = time.perf_counter()
    batches = loader.eval_batches(split.shards, loader.spec_for(mcfg), cfg.batch_size, cfg.workers)
    logits = predict_batches(
        model,
        progress.bar(batches, desc=f"eval {split.case.folder}", unit="batch"),
        device,
        each=keep,
    )
    seconds = time.perf_counter() - started
    result = report(
        cfg,
        ckpt,
        split,
        mcfg,
        logits,
        torch.cat(targets),
        scenarios,
        message,
        seconds,
        device,
    )
    write_json(cfg.out_path, to_plain(result))
    print(table(result))
    return result


def collaborator_message(model, batch: dict) -> dict | None:
    """PS is measured on a real message (see `message_source`)."""
    source = message_source(model, batch)
    if source is None:
        return None
    sample, agent = source
    message = model.collaborator_message(batch, agent, sample)
    sizes = model.message.layout.encoded_sizes(message)
    sent = len(model.message_bytes(message))
    if sent != sum(sizes.values()):  # the parts' lengths are the message's: a bug otherwise
        raise AssertionError(f"message of {sent} B, its parts add up to {sum(sizes.values())} B")
    return {"agent": agent, "sizes": sizes}


def message_source(model, batch: dict) -> tuple[int, int] | None:
    """(sample, agent) whose message PS is measured on: the first collaborator present in this
    batch for every modality the model uses; in a solo setting the ego's own message (what it
    would share); None when a collaborative batch has no such collaborator."""
    masks = [batch[f"{m}_mask"] for m in sorted(model.modalities)]
    present = torch.stack(masks).all(dim=0)  # (B, V)
    present[:, 0] = False
    found = present.nonzero()
    if len(found):
        return int(found[0][0]), int(found[0][1])
    return (0, 0) if not model.collaborative else None


def report(cfg, ckpt, split, mcfg, logits, targets, scenarios, message, seconds, device) -> dict:
    by_scenario = metrics_by_scenario(logits, targets, scenarios, cfg.threshold)
    sizes = message["sizes"] if message else {}
    usage, children = peak_memory_mib()
    return {
        "checkpoint": str(cfg.ckpt),
        "data": split.named_as,
        "case": split.case.folder,
        "trained_on": ckpt["config"].get("case"),
        "model_config": mcfg.to_dict(),
        "config": asdict(cfg),
        "scenarios": {k: v for k, v in by_scenario.items() if k != OVERALL},
        "overall": by_scenario[OVERALL],
        "ps_bytes": sizes,
        "ps_bytes_total": sum(sizes.values()) if sizes else None,
        "ps_source": "none in the data" if message is None else f"agent {message['agent']}",
        "n_frames": int(targets.numel()),
        "n_brake_frames": int(targets.sum()),
        "seconds": seconds,
        "samples_per_s": targets.numel() / seconds,
        "peak_rss_mib": usage,
        "peak_rss_workers_mib": children,
        "device": str(device),
    }


def peak_memory_mib() -> tuple[float, float]:
    """Peak resident memory of this process and of its loader workers, MiB (Linux reports KiB)."""
    return (
        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
    )


def table(result: dict) -> str:
    ps = " + ".join(f"{k} {format_size(v)}" for k, v in sorted(result["ps_bytes"].items())) or "n/a"
    lines = [
        f"{result['checkpoint']} on {result['data']} (case {result['case']}), PS {ps}",
        f"{'scenario':<22} {'ADR':>7} {'IR':>7} {'frames':>7} {'brake':>7}",
    ]
    rows = [*sorted(result["scenarios"].items()), ("overall", result["overall"])]
    for name, m in rows:
        lines.append(
            f"{name:<22} {format_figure(m['adr'], '.4f'):>7} {format_figure(m['ir'], '.4f'):>7} "
            f"{m['n']:>7} {m['n_brake']:>7}"
        )
    lines.append(
        f"{result['samples_per_s']:.1f} samples/s, peak memory {result['peak_rss_mib']:.0f} MiB"
    )
    return "\n".join(lines)
