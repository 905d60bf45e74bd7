"""`mmcd-data generate`: record built-in scenario trials, one MCAP per trial (docs/data-contract.md
§2, docs/generator.md §8).

Each trial is a pure function of (seed, scenario, index), so the files are byte-identical for the
same seed whatever the worker count or order; each is written under a temporary name and renamed
(`trial_io.write_trial`), so an interrupted run leaves only complete files.

Defaults are sized to the budget of docs/generator.md §8 (3 ground scenarios × 24 trials in < 10 min
on two cores, < 2 GB): 6 s trials at 10 Hz, a 224×168 camera (JPEG: ≈11 kB a view) and a 32-channel
LiDAR cast at 256 azimuths (≈5 000 returns of 16 bytes a view, 90 % of the bytes; the design's
1024 azimuths (docs/generator.md §4) is one option away but would quadruple the disk).
bench/generate.py measures it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

from mmcd_data import schema
from mmcd_data.dataset import folder_configs
from mmcd_data.errors import UserError
from mmcd_data.io import progress
from mmcd_data.io.atomic import output_folder, remove_partials
from mmcd_data.io.engine import check_engine, map_unordered
from mmcd_data.mcap.trial_io import write_trial
from mmcd_data.sim.sensors import CameraSpec, LidarSpec
from mmcd_data.sim.simulate import TrialSpec, simulate


@dataclass(frozen=True)
class GenerateConfig:
    out: Path
    scenarios: tuple[str, ...] = schema.GROUND_SCENARIOS
    trials: int = 24  # per scenario
    seed: int = 0
    workers: int = 2
    frames: int = 60  # per trial
    rate_hz: float = schema.DEFAULT_RATE_HZ
    background: int = 30  # background vehicles per trial
    lidar: LidarSpec = field(default_factory=lambda: LidarSpec(azimuths=256))
    camera: CameraSpec = field(default_factory=CameraSpec)
    # Share of accident-prone trials. COOPERNAUT's data has about 3 in 12; we record half so
    # both classes of the trial-level stratified split have data (docs/generator.md §1).
    accident_share: float = 0.5
    accident: bool | None = None  # force every trial accident-prone (True) or normal (False)
    progress: bool = True
    depth: bool = False  # also record each camera's 16-bit depth image (docs/generator.md §4)
    engine: str = "local"  # local processes or Ray tasks (mmcd_data/io/engine.py)
    ray_address: str | None = (
        None  # Ray: None starts a local instance; "auto" or "ray://HOST:PORT" joins a cluster
    )

    def __post_init__(self) -> None:
        unknown = [s for s in self.scenarios if s not in schema.SCENARIOS]
        if unknown or not self.scenarios:
            raise UserError(
                f"unknown scenario {', '.join(unknown) or '(none)'}; expected all, aerial or "
                f"a comma list of {', '.join(schema.SCENARIOS)}"
            )
        for name in ("trials", "workers", "frames", "background"):
            low = 0 if name == "background" else 1
            if getattr(self, name) < low:
                raise UserError(f"--{name} must be at least {low}, got {getattr(self, name)}")
        if not 0.0 <= self.accident_share <= 1.0:
            raise UserError(f"accident share must lie in [0, 1], got {self.accident_share}")
        if self.rate_hz <= 0:
            raise UserError(f"rate must be positive, got {self.rate_hz}")
        check_engine(self.engine, self.ray_address)


def parse_scenarios(text: str) -> tuple[str, ...]:
    """'all' → the ground scenarios, 'aerial' → the aerial ones, else a comma list of names."""
    out: list[str] = []
    for name in (part.strip() for part in text.split(",")):
        expanded = {"all": schema.GROUND_SCENARIOS, "aerial": schema.AERIAL_SCENARIOS}.get(
            name, (name,)
        )
        out += [s for s in expanded if s not in out]
    return tuple(out)


def accident_prone(index: int, share: float) -> bool:
    """Spread accident-prone trials evenly: exactly round-down(share·n) of the first n indices."""
    return int((index + 1) * share) > int(index * share)


def trial_specs(cfg: GenerateConfig) -> list[TrialSpec]:
    return [
        TrialSpec(
            scenario,
            i,
            cfg.seed,
            accident_prone(i, cfg.accident_share) if cfg.accident is None else cfg.accident,
            cfg.frames,
            cfg.rate_hz,
            cfg.background,
            cfg.lidar,
            cfg.camera,
            depth=cfg.depth,
        )
        for scenario in cfg.scenarios
        for i in range(cfg.trials)
    ]


def trial_path(out: Path, spec: TrialSpec) -> Path:
    return out / schema.TRIAL_FILE.format(trial_id=schema.trial_id(spec.scenario, spec.index))


def generate_one(spec: TrialSpec, out: Path) -> Path:
    path = trial_path(out, spec)
    write_trial(simulate(spec), path)
    return path


def _generate_one_star(args: tuple[TrialSpec, Path]) -> Path:
    return generate_one(*args)


def run(cfg: GenerateConfig) -> list[Path]:
    """Generate every trial of `cfg` into cfg.out; returns the paths written, in spec order."""
    out = Path(cfg.out)
    output_folder(out)
    remove_partials(out)
    specs = trial_specs(cfg)
    folder_configs.GENERATED.write(out, _resolved(cfg))
    failed: list[str] = []
    try:
        # one task per trial (mmcd_data/io/engine.py); spawn, not fork, for local processes: Open3D
        # keeps threads that a forked child must not inherit
        for done in progress.bar(
            map_unordered(
                _generate_one_star,
                [(s, out) for s in specs],
                cfg.workers,
                cfg.engine,
                cfg.ray_address,
                start_method="spawn",
            ),
            total=len(specs),
            desc="generate",
            unit="trial",
            leave=True,
            on=cfg.progress,
        ):
            if done.error is not None:
                spec = specs[done.index]
                failed.append(
                    f"{schema.trial_id(spec.scenario, spec.index)} ({done.describe_error()})"
                )
    finally:
        remove_partials(out)  # a terminated worker cannot clean up after itself
    if failed:
        raise UserError(
            f"{len(failed)} of {len(specs)} trials failed, the others are in {out}: "
            f"{'; '.join(failed)}"
        )
    return [trial_path(out, s) for s in specs]


def _resolved(cfg: GenerateConfig) -> dict:
    d = asdict(cfg)
    d["out"] = str(cfg.out)
    d["scenarios"] = list(cfg.scenarios)
    if not cfg.depth:
        del d["depth"]  # an option that is off leaves the config of a default run as it was
    if cfg.engine == "local":
        del d["engine"], d["ray_address"]  # likewise: where trials ran does not change them
    return {"command": "generate", **d}
