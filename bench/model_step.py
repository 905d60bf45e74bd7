"""Forward / backward time of the MMCD model and its parts on synthetic tensors (no loader).

    python bench/model_step.py [--quick] [--batch 8] [--agents 5] [--image 64] [--points 1024]
                               [--keypoints 512,128] [--neighbors 16,8]

Times one training step (forward, backward, Adam) of the whole RGB+LiDAR model and, in the
same run, of its parts: the bare ResNet-18 trunk (the bound the RGB encoder cannot beat), the
RGB encoder, the LiDAR per-vehicle encoder at several kNN sizes, and the fusion. Prints a table
and ends with one JSON line.
"""

from __future__ import annotations

import resource
import time

import harness  # a sibling in bench/
import torch

from mmcd_model.nets.config import ModelConfig
from mmcd_model.nets.model import build_model


def best_of(fn, repeats: int) -> float:
    fn()  # warm-up: first calls allocate
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def synthetic_batch(b: int, v: int, size: int, points: int) -> dict:
    g = torch.Generator().manual_seed(0)
    tf = torch.eye(4).repeat(b, v, 1, 1)
    tf[:, 1:, :3, 3] = torch.randn(b, v - 1, 3, generator=g) * 20
    return {
        "rgb": torch.randn(b, v, 3, size, size, generator=g),
        "rgb_mask": torch.ones(b, v, dtype=torch.bool),
        "lidar": torch.randn(b, v, points, 4, generator=g) * 15,
        "lidar_mask": torch.ones(b, v, dtype=torch.bool),
        "lidar_to_ego": tf,
        "brake": (torch.rand(b, generator=g) > 0.5).float(),
    }


def train_step(model, batch, opt) -> None:
    loss = torch.nn.functional.binary_cross_entropy_with_logits(model(batch), batch["brake"])
    opt.zero_grad()
    loss.backward()
    opt.step()


def fwd_bwd(module, *inputs):
    def run():
        module.zero_grad()
        out = module(*inputs)
        out = out[-1] if isinstance(out, tuple) else out
        out.float().sum().backward()

    return run


def main() -> None:
    p = harness.parser(__doc__, quick="one repeat, fewer variants")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--agents", type=int, default=5)
    p.add_argument("--image", type=int, default=64)
    p.add_argument("--points", type=int, default=1024)
    p.add_argument("--keypoints", default="512,128", help="keypoints per stage (paper: 512,128)")
    p.add_argument("--neighbors", default="16,8", help="kNN sizes to time (--quick: the first)")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    repeats = 1 if args.quick else 3
    b, v = args.batch, args.agents
    batch = synthetic_batch(b, v, args.image, args.points)
    clouds = batch["lidar"].reshape(b * v, args.points, 4)  # (B·V, P, 4)
    images = batch["rgb"].reshape(b * v, 3, args.image, args.image)  # (B·V, 3, S, S)
    rows = []

    def record(name, seconds, samples=b):
        rows.append(
            {
                "part": name,
                "ms": round(seconds * 1000, 1),
                "samples_per_s": round(samples / seconds, 2),
            }
        )

    keypoints = tuple(int(n) for n in args.keypoints.split(","))
    neighbours = [int(k) for k in args.neighbors.split(",")]
    for k in neighbours[:1] if args.quick else neighbours:
        cfg = ModelConfig(
            image_size=args.image, lidar_points=args.points, keypoints=keypoints, lidar_neighbors=k
        )
        model = build_model(cfg).train()
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        record(
            f"full step RGB+LiDAR, k={k}",
            best_of(lambda model=model, opt=opt: train_step(model, batch, opt), repeats),
        )
        record(
            f"  LiDAR encoder fwd+bwd ({b * v} clouds), k={k}",
            best_of(fwd_bwd(model.lidar.encoder, clouds), repeats),
        )
        messages = model.lidar.encode_present(batch["lidar"], batch["lidar_mask"]).detach()
        fusion_inputs = (messages, batch["lidar_mask"], batch["lidar_to_ego"])
        record(
            f"  LiDAR fusion fwd+bwd, k={k}",
            best_of(fwd_bwd(model.lidar.fusion, *fusion_inputs), repeats),
        )
    record(
        f"  RGB encoder fwd+bwd ({b * v} images)",
        best_of(fwd_bwd(model.rgb.encoder, images), repeats),
    )
    record(
        "  bound: bare ResNet-18 trunk fwd+bwd",
        best_of(fwd_bwd(model.rgb.encoder.trunk, images), repeats),
    )
    rgb_only = build_model(ModelConfig(image_size=args.image, use_lidar=False)).train()
    opt = torch.optim.Adam(rgb_only.parameters(), lr=1e-3)
    record(
        "full step RGB only (student)", best_of(lambda: train_step(rgb_only, batch, opt), repeats)
    )
    model.eval()
    with torch.no_grad():
        record("eval forward RGB+LiDAR, no grad", best_of(lambda: model(batch), repeats))

    width = max(len(r["part"]) for r in rows)
    print(
        f"batch {b} × {v} agents, {args.image} px, {args.points} points, keypoints {keypoints}, "
        f"{args.threads} threads"
    )
    print(f"{'part':<{width}}  {'ms':>9}  {'samples/s':>9}")
    for r in rows:
        print(f"{r['part']:<{width}}  {r['ms']:>9.1f}  {r['samples_per_s']:>9.2f}")
    by_part = {r["part"].strip(): r["ms"] for r in rows}
    rgb_ms = by_part[f"RGB encoder fwd+bwd ({b * v} images)"]
    trunk_ms = by_part["bound: bare ResNet-18 trunk fwd+bwd"]
    print(f"RGB encoder / bare trunk: {rgb_ms / trunk_ms:.2f}×")
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    harness.finish(
        {
            "bench": "model_step",
            "batch": b,
            "agents": v,
            "image": args.image,
            "points": args.points,
            "keypoints": list(keypoints),
            "threads": args.threads,
            "ms": by_part,
            "rgb_encoder_over_trunk": round(rgb_ms / trunk_ms, 3),
            "peak_rss_mib": round(peak_mib, 1),
        }
    )


if __name__ == "__main__":
    main()
