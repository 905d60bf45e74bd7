"""The closed loop's cost per agent view against generate's, and its peak memory
(docs/model.md §12; its figures belong in BENCHMARKS.md beside generate's).

    python bench/drive.py [--quick] [--tiny] [--ckpt CKPT ...]

Trials: the accident-prone trial (index 1) of each ground scenario, seed 1000 (`drive`'s), with
generate's default sensors (`--tiny`: 32×24 camera, 8×32 LiDAR, 4 background vehicles, for a
smoke run). An agent view is one agent's camera image and LiDAR scan of one frame. Each phase
runs in a fresh process (so its peak resident memory is its own), after a one-frame warm-up that
loads the compiled kernels (reported apart):

- `generate`: `simulate` of the trial, its recorded 60 frames (the bound: the frame loop with
  every agent rendered, as `mmcd-data generate` runs it, without writing);
- `drive-blind`: the expert's episode with no sensors (`drive --policy expert`);
- `drive-sensors`: the expert's episode with the sensors rendered for it as for a model policy
  (the expert still decides: what is timed is the loop, not a network);
- `drive-record`: `record_episode` of the expert's episode and writing its MCAP
  (`drive --record`);
- `drive-model` (with `--ckpt`): the checkpoint's policy (`online.load_model_policy`, on the CPU,
  on `drive.MODEL_THREADS` torch threads as `mmcd-model drive` runs it); with several `--ckpt`,
  all of them in lockstep (`episode.run_episodes`, as `drive` runs them), an agent view being
  one policy's: the rendering of the frames they agree on is shared.

Every episode runs to its outcome under the expert's default time limit, found beforehand (not
timed). `--quick` takes one scenario (red_light) and caps the recording and every episode at 20
frames. Prints a table (ms per agent view, ratio to generate's, peak memory) and ends with one
JSON line.
"""

from __future__ import annotations

import os
import resource
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path

import harness  # a sibling in bench/

from mmcd_data import schema
from mmcd_data.sim.sensors import CameraSpec, LidarSpec
from mmcd_model.evaluation.drive import DRIVE_SEED

SEED = DRIVE_SEED  # fresh trials, as `mmcd-model drive` drives by default
QUICK_FRAMES = 20
PHASES = ("generate", "drive-blind", "drive-sensors", "drive-record")


class Counting:
    """The expert (or any policy), counting the agent views it is shown; `sensors` forces them on
    for a policy that would not read them."""

    def __init__(self, policy, sensors: bool):
        self.policy, self.name = policy, policy.name
        self.needs_sensors = sensors or policy.needs_sensors
        self.views = 0

    def reset(self) -> None:
        self.policy.reset()

    def decide(self, obs) -> bool:
        self.views += len(obs.agents or {})
        return self.policy.decide(obs)


def specs(args) -> list:
    from mmcd_data.sim.episode import episode_spec

    options = {}
    if args.tiny:
        options = dict(
            background=4, lidar=LidarSpec(channels=8, azimuths=32), camera=CameraSpec(32, 24)
        )
    scenarios = ("red_light",) if args.quick else schema.GROUND_SCENARIOS
    frames = QUICK_FRAMES if args.quick else None
    out = []
    for scenario in scenarios:
        spec = episode_spec(scenario, 1, seed=SEED, **options)
        out.append(replace(spec, frames=frames) if frames else spec)
    return out


def phase(name: str, specs: list, quick: bool, ckpts: list[str]) -> dict:
    """One phase in this (fresh) process: seconds, frames, agent views, peak memory."""
    from mmcd_data.mcap.trial_io import write_trial
    from mmcd_data.sim.episode import (
        EpisodeOptions,
        expert_time_limit,
        record_episode,
        run_episodes,
    )
    from mmcd_data.sim.policies import Expert
    from mmcd_data.sim.simulate import simulate

    warm = time.perf_counter()
    simulate(replace(specs[0], frames=1))  # load the compiled kernels
    warm = time.perf_counter() - warm
    models = []
    if name == "drive-model":
        import torch

        from mmcd_model.evaluation.drive import MODEL_THREADS
        from mmcd_model.evaluation.online import load_model_policy

        torch.set_num_threads(MODEL_THREADS)
        models = [load_model_policy(Path(c), device="cpu") for c in ckpts]
    limits = [
        QUICK_FRAMES / s.rate_hz if quick else expert_time_limit(s, EpisodeOptions()) for s in specs
    ]
    frames = views = 0
    tmp = Path(tempfile.mkdtemp(prefix="mmcd-bench-drive-"))
    start, cpu = time.perf_counter(), time.process_time()
    for spec, limit in zip(specs, limits):
        options = EpisodeOptions(time_limit_s=limit)
        if name == "generate":
            trial = simulate(spec)
            frames += len(trial.frames)
            views += sum(len(f.agents) for f in trial.frames)
        elif name == "drive-record":
            episode, trial = record_episode(spec, Expert(), options)
            write_trial(trial, tmp / f"{trial.info.trial_id}.mcap")
            frames += episode.frame + 1
            views += sum(len(f.agents) for f in trial.frames)
        else:
            counting = [Counting(m, sensors=True) for m in models] or [
                Counting(Expert(), sensors=name != "drive-blind")
            ]
            episodes = run_episodes(spec, counting, options)
            frames += sum(e.frame + 1 for e in episodes)
            views += sum(c.views for c in counting)
    seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
    for p in tmp.glob("*.mcap"):
        p.unlink()
    tmp.rmdir()
    return {
        "phase": name,
        "seconds": seconds,
        "cpu_seconds": cpu,
        "frames": frames,
        "agent_views": views,
        "warm_up_s": warm,
        "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,  # kB on Linux
    }


def in_fresh_process(*args) -> dict:
    with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
        return pool.submit(phase, *args).result()


def main() -> None:
    ap = harness.parser(__doc__, quick="one scenario, 20 frames")
    ap.add_argument("--tiny", action="store_true", help="tiny sensors (a smoke run)")
    ap.add_argument(
        "--ckpt",
        action="append",
        default=[],
        help="also time this checkpoint's policy in the loop (repeatable: in lockstep)",
    )
    args = ap.parse_args()
    load_start = os.getloadavg()[0]  # other processes on the cores inflate wall time, not CPU
    trials = specs(args)
    names = PHASES + (("drive-model",) if args.ckpt else ())
    rows = {n: in_fresh_process(n, trials, args.quick, args.ckpt) for n in names}
    bound = rows["generate"]
    per_view = {
        n: 1e3 * r["cpu_seconds"] / r["agent_views"] if r["agent_views"] else None
        for n, r in rows.items()
    }
    cam, lidar = trials[0].camera, trials[0].lidar
    print(
        f"trials: {', '.join(schema.trial_id(s.scenario, s.index) for s in trials)} "
        f"(seed {SEED}), camera {cam.width}x{cam.height}, LiDAR {lidar.channels}x{lidar.azimuths}"
    )
    print(
        f"{'phase':<14} {'frames':>7} {'views':>7} {'CPU s':>7} {'CPU ms/view':>11} "
        f"{'× gen':>6} {'CPU ms/frame':>12} {'peak MiB':>9}"
    )
    for n, r in rows.items():
        v = per_view[n]
        ratio = f"{v / per_view['generate']:6.2f}" if v and per_view["generate"] else "     –"
        print(
            f"{n:<14} {r['frames']:7d} {r['agent_views']:7d} {r['cpu_seconds']:7.2f} "
            f"{v if v is not None else float('nan'):11.2f} {ratio} "
            f"{1e3 * r['cpu_seconds'] / max(r['frames'], 1):12.2f} {r['peak_mib']:9.0f}"
        )
    print(f"warm-up (once per process): {bound['warm_up_s']:.2f} s")
    result = {
        "bench": "drive",
        "quick": args.quick,
        "tiny": args.tiny,
        "models": len(args.ckpt),
        "camera": f"{cam.width}x{cam.height}",
        "lidar": f"{lidar.channels}x{lidar.azimuths}",
        "load_avg_1min_start": round(load_start, 2),
        "load_avg_1min_end": round(os.getloadavg()[0], 2),
        "cpus": os.cpu_count(),
        **{
            f"{n}_{k}": round(r[k], 3)
            for n, r in rows.items()
            for k in ("cpu_seconds", "frames", "agent_views", "peak_mib")
        },
        **{f"{n}_ms_per_view": None if v is None else round(v, 3) for n, v in per_view.items()},
        **{
            f"{n}_ratio_to_generate": round(v / per_view["generate"], 3)
            for n, v in per_view.items()
            if v is not None and per_view["generate"] and n != "generate"
        },
    }
    harness.finish(result)


if __name__ == "__main__":
    sys.exit(main())
