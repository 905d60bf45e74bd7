"""Training throughput with the real loader vs the same model stepping on batches already in memory.

    python bench/train.py [--data DATASET/cases/C] [--preset cpu] [--steps 12] [--quick]

The real loader is the trainer's: batches gathered from the decoded cache (mmcd_model.data.cache,
built first and timed) and augmented as the preset says. Bound, measured in the same run: the
identical model and optimiser stepping over the same batches held in memory (no gathering,
normalising or augmenting). ratio = loader samples/s ÷ in-memory samples/s; the loader's cost is
1 − ratio (goal: < 10 %). Also: eval samples/s (forward only,
with the real loader) and peak memory. Without --data it writes a synthetic case C shaped like the
built-in generator's output (160×120 JPEG, ~6000 points per agent, 5 agents) to a temp folder.
Ends with one JSON line of the figures.
"""

from __future__ import annotations

import io
import json
import resource
import tarfile
import tempfile
import time
from pathlib import Path

import cv2
import harness  # a sibling in bench/
import numpy as np
import torch

from mmcd_data import schema
from mmcd_data.dataset.samples import encode_array
from mmcd_model.data import augment, cache, loader
from mmcd_model.data.case_folder import open_split
from mmcd_model.nets.kd import bce_loss
from mmcd_model.nets.model import build_model
from mmcd_model.training import train, train_order
from mmcd_model.training.presets import load_preset


def synthetic_case(root: Path, samples: int, per_shard: int = 8) -> Path:
    """Case C shards with the generator's sizes; the label is random (only speed is measured)."""
    rng = np.random.default_rng(0)
    agents = ("ego", "cav1", "cav2", "cav3", "cav4")
    folder = root / "cases" / "C"
    for split in schema.SPLITS:
        (folder / split).mkdir(parents=True)
        for first in range(0, samples, per_shard):
            with tarfile.open(folder / split / f"bench-{first // per_shard:05d}.tar", "w") as tar:
                for i in range(first, min(first + per_shard, samples)):
                    _add_sample(tar, rng, schema.sample_key("overtaking-0000", i), agents)
    (folder / schema.RESOLVED_CONFIG).write_text(json.dumps({"case": "C", "solo": False}))
    return folder


def _add_sample(tar: tarfile.TarFile, rng, key: str, agents) -> None:
    meta = {schema.META_SCENARIO: "overtaking", schema.META_AGENTS: {}}
    members = {}
    for k, a in enumerate(agents):
        img = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
        img = cv2.GaussianBlur(img, (9, 9), 3)  # compresses like a rendered frame, not like noise
        members[schema.member(schema.MEMBER_RGB, a)] = cv2.imencode(".jpg", img)[1].tobytes()
        points = rng.normal(0, 20, (6000, 4)).astype(np.float32)
        members[schema.member(schema.MEMBER_LIDAR, a)] = encode_array(points)
        pose = np.eye(4)
        pose[0, 3] = 10.0 * k
        meta[schema.META_AGENTS][a] = {
            schema.META_POSE: pose.tolist(),
            schema.META_LIDAR_MOUNT: np.eye(4).tolist(),
        }
    members[schema.MEMBER_META] = json.dumps(meta).encode()
    members[schema.MEMBER_BRAKE] = str(int(rng.integers(0, 2))).encode()
    for name, payload in sorted(members.items()):
        info = tarfile.TarInfo(f"{key}.{name}")
        info.size = len(payload)
        tar.addfile(info, io.BytesIO(payload))


def step_all(model, opt, batches) -> float:
    """Seconds to train on `batches` (one chunk per step)."""
    started = time.perf_counter()
    for batch in batches:
        opt.zero_grad(set_to_none=True)
        bce_loss(model(batch), batch["brake"]).backward()
        opt.step()
    return time.perf_counter() - started


def main() -> None:
    ap = harness.parser(__doc__, quick="4 steps, 1 round")
    ap.add_argument("--data", type=Path, help="a case folder (default: a synthetic case C)")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument(
        "--loader-workers",  # as `mmcd-model fit` names them (docs/cli.md §1)
        type=int,
        default=None,
        help="loader worker processes (default: the preset's)",
    )
    ap.add_argument(
        "--threads", type=int, default=None, help="torch intra-op threads (default: torch's)"
    )
    ap.add_argument("--rounds", type=int, default=2, help="alternating loader / in-memory rounds")
    args = ap.parse_args()
    steps = 4 if args.quick else args.steps
    if args.quick:
        args.rounds = 1
    if args.threads:
        torch.set_num_threads(args.threads)
    tmp = tempfile.TemporaryDirectory()
    # the preset's batch size and frame stride size the synthetic case (no case folder yet)
    preset = load_preset(args.preset).train
    folder = args.data or synthetic_case(
        Path(tmp.name), samples=(steps + 2) * preset.batch_size * preset.frame_stride
    )
    split = open_split(Path(folder) / "train")
    cfg = train.fit_config(str(folder), "unused", args.preset, workers=args.loader_workers)
    mcfg = train.model_config(cfg, split.case)
    spec = loader.spec_for(mcfg, cfg.train.frame_stride)
    started = time.perf_counter()
    cached = cache.open_or_build(split, spec, Path(tmp.name) / "cache")
    build_s = time.perf_counter() - started
    plan = train_order.make_plan(
        np.arange(len(cached)),
        cached.frames,
        cfg.train.frame_stride,
        cfg.train.batch_size,
        1,
        1,
        cfg.seed,
    )
    aug = cfg.train.augment
    torch.manual_seed(0)
    model = build_model(mcfg).train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr)

    step_all(model, opt, [cached.batch(plan.batches(0)[0])])  # warm-up: allocator, kernels
    # Alternate loader and in-memory passes and keep the fastest of each, so a neighbour's burst
    # of CPU on a shared machine does not land on one side only.
    t_loader = t_memory = float("inf")
    for round_ in range(args.rounds):
        loaded = []

        def real_steps(round_=round_, loaded=loaded):
            for i, rows in enumerate(plan.batches(round_)[:steps]):
                batch = augment.apply(cached.batch(rows), aug, plan.generator(round_, i, 0))
                loaded.append(batch)
                yield batch

        t_loader = min(t_loader, step_all(model, opt, real_steps()))
        t_memory = min(t_memory, step_all(model, opt, loaded))
    n = sum(len(b["key"]) for b in loaded)
    loader_sps, memory_sps = n / t_loader, n / t_memory

    model.eval()
    started, n_eval = time.perf_counter(), 0
    with torch.no_grad():
        for batch in loader.eval_batches(
            split.shards[: max(1, len(split.shards) // 2)],
            loader.spec_for(mcfg),
            cfg.train.batch_size,
            cfg.train.workers,
        ):
            model(batch)
            n_eval += len(batch["key"])
    eval_sps = n_eval / (time.perf_counter() - started)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    ratio = loader_sps / memory_sps
    figures = {
        "bench": "train",
        "data": str(folder),
        "case": split.case.folder,
        "preset": args.preset,
        "image_shape": list(mcfg.image_shape),
        "lidar_points": mcfg.lidar_points,
        "batch_size": cfg.train.batch_size,
        "cache_build_s": round(build_s, 2),
        "cache_samples": len(cached),
        "workers": cfg.train.workers,
        "threads": torch.get_num_threads(),
        "steps": len(loaded),
        "rounds": args.rounds,
        "samples": n,
        "train_samples_per_s_loader": round(loader_sps, 2),
        "train_samples_per_s_in_memory": round(memory_sps, 2),
        "ratio": round(ratio, 3),
        "loader_cost": round(1 - ratio, 3),
        "eval_samples_per_s": round(eval_sps, 2),
        "eval_samples": n_eval,
        "peak_rss_mib": round(peak, 1),
    }
    print(f"{'measure':<34} {'value':>10}")
    for k in (
        "cache_build_s",
        "train_samples_per_s_loader",
        "train_samples_per_s_in_memory",
        "ratio",
        "loader_cost",
        "eval_samples_per_s",
        "peak_rss_mib",
    ):
        print(f"{k:<34} {figures[k]:>10}")
    harness.finish(figures)


if __name__ == "__main__":
    main()
