"""Generator throughput, its time split, and the time and disk size of the default set
(docs/generator.md §8; results in BENCHMARKS.md).

    python bench/generate.py [--quick] [--workers N]

Sample: one accident-prone trial per ground scenario with the default generate settings, in this
process, after a one-frame warm-up that loads the compiled kernels (reported apart), timed per
stage: expert and traffic, ray setup, ray queries (camera and LiDAR, rasterised), shading (shadow
rays, shading, tone and sensor noise), LiDAR returns, JPEG encoding, MCAP writing. An agent view
is one agent's camera image and LiDAR scan of one frame.
Without --quick it then runs `run()` on the default set (3 ground scenarios × 24 trials, N
workers), sizes the folder and counts its agent views from the MCAP summaries: agent views per
second per core = views / (wall seconds × N), and per CPU second (all processes). Prints a table
and ends with one JSON line.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import harness  # a sibling in bench/

from mmcd_data import schema
from mmcd_data.mcap.trial_io import write_trial
from mmcd_data.sim.generate import GenerateConfig, run, trial_specs
from mmcd_data.sim.simulate import simulate

STAGES = ("expert", "setup", "raycast", "shading", "lidar", "encode", "write")


def sample(cfg: GenerateConfig, out: Path) -> dict:
    """Time one accident-prone trial per ground scenario in this process, stage by stage."""
    timings = {s: 0.0 for s in STAGES}
    frames = agent_frames = 0
    size = 0
    warm = time.perf_counter()
    simulate(replace(trial_specs(replace(cfg, trials=1))[0], frames=1))  # load the kernels
    warm = time.perf_counter() - warm
    start, cpu_start = time.perf_counter(), time.process_time()
    for scenario in schema.GROUND_SCENARIOS:
        spec = trial_specs(replace(cfg, scenarios=(scenario,), trials=2))[
            1
        ]  # index 1: accident-prone
        trial = simulate(spec, timings)
        t0 = time.perf_counter()
        path = out / f"{trial.info.trial_id}.mcap"
        write_trial(trial, path)
        timings["write"] += time.perf_counter() - t0
        size += path.stat().st_size
        frames += len(trial.frames)
        agent_frames += sum(len(f.agents) for f in trial.frames)
    total = time.perf_counter() - start
    cpu = time.process_time() - cpu_start
    return {
        "frames": frames,
        "agent_frames": agent_frames,
        "seconds": total,
        "cpu_seconds": cpu,
        "bytes": size,
        "warm_up_s": warm,
        **timings,
    }


def folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def _cpu_of_children() -> float:
    """User + system CPU seconds of the finished child processes (the workers of `run`)."""
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def agent_views(folder: Path) -> int:
    """Camera images in the folder's trials, from each MCAP's summary (one per agent view)."""
    from mcap.reader import make_reader

    total = 0
    for path in sorted(folder.glob("*.mcap")):
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        counts = summary.statistics.channel_message_counts
        total += sum(
            counts.get(cid, 0)
            for cid, ch in summary.channels.items()
            if ch.topic.endswith("/camera/front")
        )
    return total


def main() -> None:
    ap = harness.parser(__doc__, quick="sample only (3 trials), skip the default set")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    cfg = GenerateConfig(out=Path("unused"), workers=args.workers, progress=False)
    load_start = os.getloadavg()[0]  # other processes on the cores inflate wall time, not CPU time
    tmp = Path(tempfile.mkdtemp(prefix="mmcd-bench-generate-"))
    try:
        s = sample(cfg, tmp / "sample")
        fps = s["frames"] / s["seconds"]
        print(
            f"sample: {s['frames']} frames ({s['agent_frames']} agent views), "
            f"camera {cfg.camera.width}x{cfg.camera.height}, "
            f"LiDAR {cfg.lidar.channels}x{cfg.lidar.azimuths}"
        )
        print(f"{'stage':<10} {'seconds':>8} {'share':>7}")
        for st in STAGES:
            print(f"{st:<10} {s[st]:8.2f} {s[st] / s['seconds']:7.1%}")
        print(
            f"{'total':<10} {s['seconds']:8.2f}   frames/s {fps:.2f}, "
            f"agent views/s {s['agent_frames'] / s['seconds']:.1f}, "
            f"warm-up {s['warm_up_s']:.2f} s (once per process)"
        )
        cpu_per_trial = s["cpu_seconds"] / 3
        print(
            f"CPU time {s['cpu_seconds']:.1f} s "
            f"({cpu_per_trial:.1f} s per {cfg.frames}-frame trial; wall time "
            f"exceeds it when other processes share the cores); budget ≈ 16 CPU-s per trial"
        )
        per_trial_mb = s["bytes"] / 3 / 1e6
        result = {
            "bench": "generate",
            "quick": args.quick,
            "frames_per_s": round(fps, 3),
            "agent_views_per_s": round(s["agent_frames"] / s["seconds"], 3),
            "warm_up_s": round(s["warm_up_s"], 2),
            "split_s": {st: round(s[st], 3) for st in STAGES},
            "sample_mb_per_trial": round(per_trial_mb, 2),
            "cpu_s_per_trial": round(cpu_per_trial, 2),
            "load_avg_1min_start": round(load_start, 2),
            "camera": f"{cfg.camera.width}x{cfg.camera.height}",
            "lidar": f"{cfg.lidar.channels}x{cfg.lidar.azimuths}",
            "frames_per_trial": cfg.frames,
            "cpus": os.cpu_count(),
        }
        if not args.quick:
            out = tmp / "set"
            t0, cpu0 = time.perf_counter(), _cpu_of_children()
            paths = run(replace(cfg, out=out))
            elapsed, cpu = time.perf_counter() - t0, _cpu_of_children() - cpu0
            size = folder_bytes(out)
            views = agent_views(out)
            print(
                f"default set: {len(paths)} trials in {elapsed:.0f} s with {args.workers} workers "
                f"(goal < 600 s), {size / 1e9:.2f} GB (goal < 2 GB); {views} agent views: "
                f"{views / elapsed / args.workers:.1f} per second per core, "
                f"{views / cpu:.1f} per CPU second (goal ≥ 100)"
            )
            result["load_avg_1min_end"] = round(os.getloadavg()[0], 2)
            result.update(
                {
                    "set_trials": len(paths),
                    "set_seconds": round(elapsed, 1),
                    "set_gb": round(size / 1e9, 3),
                    "set_workers": args.workers,
                    "set_agent_views": views,
                    "set_cpu_seconds": round(cpu, 1),
                    "set_agent_views_per_s_per_core": round(views / elapsed / args.workers, 2),
                    "set_agent_views_per_cpu_s": round(views / cpu, 2),
                    "goal_ratio_time": round(elapsed / 600, 3),
                    "goal_ratio_disk": round(size / 2e9, 3),
                }
            )
        harness.finish(result)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
