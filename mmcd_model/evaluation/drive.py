"""`mmcd-model drive`: closed-loop evaluation. Each policy drives fresh episodes of the built-in
simulator (`mmcd_data.sim.episode`, docs/generator.md §11) and the tables say how often it
crashes → `drive.json`, `drive.md` and `drive.png` (docs/model.md §12).

An offline score (ADR, IR) counts frames a model labels as the expert did; it cannot say what
happens once the model's own brake moves the ego, which is what a decision is for. Here the ego
brakes by the policy's decision, frame after frame, until it collides, clears the conflict zone
or runs out of time.

- The episodes are trials `0 … trials − 1` of each scenario of `mmcd-data generate --seed SEED`
  (at its share of one half, the odd indices are accident-prone). The default seed is not the
  built-in training set's (seed 0), so a model is never driven through a scene it was fit on.
- Per trial the expert's own episode runs first, without a policy in the way: it sets the time
  limit (twice its time to clear, `episode.time_limit_after`) and the time to clear each
  policy's is compared with. Every policy then drives the same trial under the same limit, all
  of them in lockstep (`episode.run_episodes`): the frames they agree on are rendered once.
- A policy is a reference policy by name (`policies.REFERENCE_POLICIES`) or a checkpoint
  (`mmcd_model.evaluation.online.load_model_policy`, imported only when one is given, with the
  LiDAR failure and fallback of the config); `latency_frames` wraps each in `policies.Latency`.
- `record` writes every policy's episode of every trial as a trial MCAP of the usual profile
  (`episode.record_episode`): `OUT/trials/POLICY/{trial_id}.mcap`, the policy's decision as the
  action and the expert's beside it.

One task per trial (the expert's episode, then every policy's), on `workers` processes
(`mmcd_data.io.engine`): an episode is a pure function of its trial and policy, so `drive.json` is
byte-identical for the same config whatever the worker count (the models decide on one torch
thread, `MODEL_THREADS`). It holds no clock reading; the time taken is printed only.
"""

from __future__ import annotations

import json
import resource
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_data.io import progress
from mmcd_data.io.atomic import output_folder, remove_partials
from mmcd_data.io.engine import map_unordered
from mmcd_data.io.strict_json import to_plain
from mmcd_data.mcap.trial_io import write_trial
from mmcd_data.sim.episode import (
    CLEAR_MARGIN_M,
    EXPERT_CAP_S,
    LIMIT_FACTOR,
    Episode,
    EpisodeOptions,
    record_episodes,
    run_episode,
    run_episodes,
    time_limit_after,
)
from mmcd_data.sim.generate import GenerateConfig, trial_specs
from mmcd_data.sim.policies import REFERENCE_POLICIES, Expert, Policy
from mmcd_data.sim.sensors import CameraSpec, LidarSpec
from mmcd_data.sim.simulate import TrialSpec
from mmcd_model.evaluation import drive_policies, drive_report, drive_stats
from mmcd_model.evaluation.drive_policies import PolicySpec

# The built-in training set is seed 0 (scripts/main_job.sh); trials of another seed are scenes
# no model has been fit on. 1000 is far from the small seeds a user would generate more sets with.
DRIVE_SEED = 1000
TRIALS_DIR = "trials"  # under --out, with --record: one folder per policy


@dataclass(frozen=True)
class DriveConfig:
    out: str
    policies: tuple[str, ...] = ()  # reference policies, by name
    ckpts: tuple[str, ...] = ()  # model policies, by checkpoint
    scenarios: tuple[str, ...] = schema.GROUND_SCENARIOS
    trials: int = 10  # per scenario, half of them accident-prone (the odd indices)
    seed: int = DRIVE_SEED
    latency_frames: int = 0  # each decision applied this many frames late (policies.Latency)
    lidar_failure: str | None = None  # whose LiDAR fails in a model policy's input
    lidar_failure_from_s: float | None = None
    lidar_failure_probability: float | None = None
    fallback: str | None = None  # a model policy's fallback checkpoint
    record: bool = False
    device: str = "auto"
    workers: int = 1
    # the trials' traffic and sensors: None is `mmcd-data generate`'s own (its GenerateConfig),
    # which a model trained on the built-in set expects
    background: int | None = None
    lidar: LidarSpec | None = None
    camera: CameraSpec | None = None
    depth: bool = False  # render every camera's depth too (as generate --depth): STG reads it

    def __post_init__(self) -> None:
        generate = GenerateConfig(Path(self.out))
        for name in ("background", "lidar", "camera"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, getattr(generate, name))
        unknown = [p for p in self.policies if p not in REFERENCE_POLICIES]
        if unknown:
            raise UserError(
                f"unknown policy {', '.join(unknown)}; expected one of "
                f"{', '.join(REFERENCE_POLICIES)} (or a checkpoint with --ckpt)"
            )
        if not self.policies and not self.ckpts:
            raise UserError("name a policy to drive: --policy NAME or --ckpt CHECKPOINT")
        for what, names in (("policy", self.policies), ("checkpoint", self.ckpts)):
            twice = sorted({n for n in names if names.count(n) > 1})
            if twice:
                raise UserError(f"{what} {', '.join(twice)} given twice")
        for name in ("trials", "workers"):
            if getattr(self, name) < 1:
                raise UserError(f"--{name} must be at least 1, got {getattr(self, name)}")
        if self.latency_frames < 0:
            raise UserError(f"--latency-frames must be at least 0, got {self.latency_frames}")
        self._check_model_options()
        for path in (*self.ckpts, *([self.fallback] if self.fallback else [])):
            if not Path(path).is_file():
                raise UserError(f"{path}: no such checkpoint file")
        self.trial_specs()  # a bad scenario or sensor setting is refused before anything runs

    def _check_model_options(self) -> None:
        failure = (self.lidar_failure_from_s, self.lidar_failure_probability)
        if self.lidar_failure is None and any(v is not None for v in failure):
            raise UserError(
                "--lidar-failure-from-s and --lidar-failure-probability need --lidar-failure"
            )
        if not self.ckpts and (self.lidar_failure is not None or self.fallback is not None):
            raise UserError(
                "--lidar-failure and --fallback change a model policy's input: give --ckpt"
            )
        if self.lidar_failure_from_s is not None and not self.lidar_failure_from_s >= 0:
            raise UserError(
                f"--lidar-failure-from-s must be at least 0, got {self.lidar_failure_from_s}"
            )
        p = self.lidar_failure_probability
        if p is not None and not 0.0 <= p <= 1.0:
            raise UserError(f"--lidar-failure-probability must lie in [0, 1], got {p}")

    def trial_specs(self) -> list[TrialSpec]:
        """The trials of `mmcd-data generate --seed SEED`, scenario after scenario."""
        return trial_specs(
            GenerateConfig(
                Path(self.out),
                scenarios=self.scenarios,
                trials=self.trials,
                seed=self.seed,
                background=self.background,
                lidar=self.lidar,
                camera=self.camera,
                depth=self.depth,
                progress=False,
            )
        )

    def episode_options(self) -> EpisodeOptions:
        return EpisodeOptions()  # the defaults of docs/generator.md §11: 2 × the expert's time


def policy_specs(cfg: DriveConfig, device: str) -> list[PolicySpec]:
    """The run's policies, reference policies first, each in the order given."""
    failure = None
    if cfg.lidar_failure is not None:
        failure = (
            cfg.lidar_failure,
            cfg.lidar_failure_from_s,
            cfg.lidar_failure_probability,
            cfg.seed,
        )
    return drive_policies.policy_specs(
        cfg.policies,
        cfg.ckpts,
        latency_frames=cfg.latency_frames,
        device=device,
        lidar_failure=failure,
        fallback=cfg.fallback,
    )


# --- one trial: the expert's episode, then every policy's --------------------------------------
@dataclass(frozen=True)
class Task:
    spec: TrialSpec
    policies: tuple[PolicySpec, ...]
    options: EpisodeOptions
    record_in: str | None  # OUT, with --record: the MCAPs go to OUT/trials/POLICY/


# torch's intra-op threads while a trial's models decide. One: the same bits whatever the worker
# count and the machine's cores (a kernel may split a sum differently over more threads, and a
# logit near the threshold would then decide otherwise), and workers, not threads, use the cores
# (at batch 1 a second thread gains little, and torch's thread per core in every worker would
# have them contend for the same cores).
MODEL_THREADS = 1


@dataclass(frozen=True)
class TrialResult:
    spec: TrialSpec
    expert: Episode  # the expert's own episode, run to the expert's cap
    episodes: tuple[Episode, ...]  # one per policy, in the run's order
    recordings: tuple[str | None, ...]  # per policy, its MCAP relative to OUT (with --record)


_BUILT: dict[PolicySpec, Policy] = {}  # per process: a model is loaded once, not once per trial


def drive_trial(task: Task) -> TrialResult:
    if not any(p.ckpt for p in task.policies):
        return _drive_trial(task)
    import torch  # a model policy's: a run of reference policies loads no torch

    before = torch.get_num_threads()
    torch.set_num_threads(MODEL_THREADS)
    try:
        return _drive_trial(task)
    finally:
        torch.set_num_threads(before)  # one worker runs in the caller's process


def _drive_trial(task: Task) -> TrialResult:
    spec, options = task.spec, task.options
    expert = run_episode(spec, Expert(), replace(options, time_limit_s=options.expert_cap_s))
    options = replace(options, time_limit_s=time_limit_after(expert, options))
    for p in task.policies:
        if p not in _BUILT:
            _BUILT[p] = p.build()
    # in lockstep (`episode.run_episodes`): the policies share the frames they agree on
    policies = [_BUILT[p] for p in task.policies]
    if task.record_in is None:
        episodes = run_episodes(spec, policies, options)
        return TrialResult(spec, expert, tuple(episodes), (None,) * len(episodes))
    recordings = []
    recorded = record_episodes(spec, policies, options)
    for p, (_, trial) in zip(task.policies, recorded, strict=True):
        relative = Path(
            TRIALS_DIR, p.folder, schema.TRIAL_FILE.format(trial_id=trial.info.trial_id)
        )
        write_trial(trial, Path(task.record_in) / relative)
        recordings.append(relative.as_posix())
    return TrialResult(spec, expert, tuple(e for e, _ in recorded), tuple(recordings))


# --- the run -----------------------------------------------------------------------------------
def run(cfg: DriveConfig) -> dict:
    out = Path(cfg.out)
    output_folder(out)
    remove_partials(out)
    device = _device(cfg) if cfg.ckpts else "cpu"
    policies = policy_specs(cfg, device)
    specs = cfg.trial_specs()
    record_in = str(out) if cfg.record else None
    tasks = [Task(s, tuple(policies), cfg.episode_options(), record_in) for s in specs]
    started = time.perf_counter()
    results: list[TrialResult] = [None] * len(tasks)  # type: ignore[list-item] — filled below
    try:
        for p in policies:  # here first, so a checkpoint that does not load is one line at once
            _BUILT[p] = p.build()
        # spawn, not fork, as in generate: Open3D and torch keep threads a fork must not inherit
        # the map inside the loop's head, so that an early exit closes it (cancelling the work
        # left) before the `finally` below runs
        for done in progress.bar(
            map_unordered(drive_trial, tasks, cfg.workers, start_method="spawn"),
            total=len(tasks),
            desc="drive",
            unit="trial",
        ):
            # an episode that fails is a bug (its inputs were all checked): it ends the run, as
            # tables over the trials that did not fail would read as a complete result
            results[done.index] = done.get()
    finally:
        remove_partials(out)  # a terminated worker cannot clean up after itself
        _BUILT.clear()
    seconds = time.perf_counter() - started
    result = summary(cfg, policies, results)
    paths = drive_report.write(out, result, drive_report.traces_of(policies, results))
    print(drive_report.markdown(result))
    print(_timing(results, seconds, device if cfg.ckpts else None))
    print(f"wrote {', '.join(str(p) for p in paths)}")
    return result


def saved_result(cfg: DriveConfig) -> dict | None:
    """The `drive.json` already in `cfg.out` if it is the one `run(cfg)` would write: the same
    settings and policies (a checkpoint's weights by digest), else None."""
    path = Path(cfg.out) / drive_report.DRIVE_JSON
    if not path.is_file():
        return None
    try:
        saved = json.loads(path.read_text())
    except ValueError:
        return None
    policies = policy_specs(cfg, _device(cfg) if cfg.ckpts else "cpu")
    wanted = to_plain({"config": resolved(cfg), "policies": [p.describe() for p in policies]})
    mine = {k: saved.get(k) for k in wanted}
    return saved if mine == wanted else None


def _device(cfg: DriveConfig) -> str:
    from mmcd_model.training import distributed  # torch: only for a model policy

    return str(distributed.pick_device(cfg.device))


def _timing(results: list[TrialResult], seconds: float, device: str | None) -> str:
    """What the run cost, for stdout only (drive.json holds no clock reading)."""
    episodes = [e for r in results for e in r.episodes]
    frames = sum(e.frame + 1 for e in episodes)  # every frame observed, the outcome's too
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux
    where = f" on {device}" if device else ""
    return (
        f"episodes: {len(episodes)} ({frames} frames), and the expert's reference episode of "
        f"each of {len(results)} trials, in {seconds:.1f} s{where}: "
        f"{1e3 * seconds / max(frames, 1):.1f} ms a policy frame; peak memory of this process "
        f"{peak_mib:.0f} MiB"
    )


def summary(cfg: DriveConfig, policies: list[PolicySpec], results: list[TrialResult]) -> dict:
    """drive.json: the seed, the settings, the policies, every episode and the aggregates."""
    rows = [
        episode_row(p.label, episode, r.expert, recording)
        for r in results
        for p, episode, recording in zip(policies, r.episodes, r.recordings, strict=True)
    ]
    return {
        "command": "drive",
        "seed": cfg.seed,
        "config": resolved(cfg),
        "policies": [p.describe() for p in policies],
        "expert": [_reference(r.expert) for r in results],
        "episodes": rows,
        "aggregates": drive_stats.aggregate(rows, [p.label for p in policies]),
    }


def episode_row(label: str, episode: Episode, expert: Episode, recording: str | None) -> dict:
    """One episode's summary, named by its policy's label, beside the expert's time to clear."""
    row = {**episode.summary(), "policy": label}
    row["expert_time_to_clear_s"] = expert.time_to_clear_s
    own = episode.time_to_clear_s
    row["time_to_clear_ratio"] = (
        own / expert.time_to_clear_s if own is not None and expert.time_to_clear_s else None
    )
    if recording is not None:
        row["recording"] = recording  # relative to OUT, so the bytes do not depend on where
    return row


def _reference(expert: Episode) -> dict:
    """The expert's own episode of a trial: what set its time limit."""
    keys = ("scenario", "index", "accident", "outcome", "time_s", "time_to_clear_s")
    return {k: expert.summary()[k] for k in keys}


def resolved(cfg: DriveConfig) -> dict:
    """The settings that decide the episodes (not where they ran or were written)."""
    d = asdict(cfg)
    for name in ("out", "workers", "policies", "ckpts"):
        del d[name]
    if not cfg.ckpts:
        del d["device"]
    if not cfg.depth:
        del d["depth"]  # as generate's config: a run without it reads as it always has
    d["scenarios"] = list(cfg.scenarios)
    d["episode"] = {
        "limit_factor": LIMIT_FACTOR,
        "expert_cap_s": EXPERT_CAP_S,
        "clear_margin_m": CLEAR_MARGIN_M,
    }
    d["accident_share"] = GenerateConfig(Path(cfg.out)).accident_share  # the trials' own
    return d
