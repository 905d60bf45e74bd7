"""`mmcd-data ingest SRC... --out DATASET`: recorded trials → the dataset of
docs/data-contract.md §3.

Two stages, each over plain functions:
1. per source (in `workers` processes): fingerprint → load → validate → synchronise → canonical
   `trials/{trial_id}.mcap`. A source whose content and sync settings match a trial already in
   DATASET is skipped (its fingerprint is in `trials/{trial_id}.source.json`), so a rerun resumes.
   The first source (in discovery order) to claim a trial_id wins; a later one is quarantined.
2. from the canonical trials only, in key order: WebDataset shards per scenario, the manifest,
   the quarantine, the card and the resolved config. Same canonical trials → same bytes. A
   trial built in this run is not read back: stage 1 encoded its samples as the file reads back
   (mmcd_data/mcap/readback.py, byte-equality tested); a resumed trial is read from its file.

Every file is written to a temporary name and renamed (mmcd_data/io/atomic.py); leftovers of an
interrupted run are removed when the next starts, and on the way out of this one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import tomllib
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from mmcd_data import __version__, schema, sources
from mmcd_data.dataset import folder_configs
from mmcd_data.dataset.card import (
    GROUND_TRUTH_COUNTS,
    merge_hazard,
    notes_summary,
    optional_streams,
    write_card,
)
from mmcd_data.dataset.manifest import write_manifest
from mmcd_data.dataset.shards import EncodedSample, shard_plan, write_shards
from mmcd_data.errors import DataError, InputRefused, UserError
from mmcd_data.ingest.per_source import (
    NOTE,
    Job,
    Outcome,
    StagedSamples,
    ingest_source,
    quarantine_entry,
    trial_shard_samples,
)
from mmcd_data.ingest.presence import parse_require
from mmcd_data.ingest.scenarios import ScenarioNames, scenario_names
from mmcd_data.io import object_store, progress, writer_lock
from mmcd_data.io.atomic import remove_partials, write_json, write_text
from mmcd_data.io.engine import Done, check_engine, map_ordered
from mmcd_data.recording.sync import SyncConfig

SIDECAR = "{trial_id}.source.json"  # next to the canonical trial: where it came from


@dataclass(frozen=True)
class IngestConfig:
    sources: tuple[str, ...]
    out: str
    fmt: str | None = None  # force a source format instead of detecting it
    topic_map: str | None = None  # TOML file overriding the ROS 2 topic → (agent, modality) map
    workers: int = 1
    max_points: int | None = (
        8192  # LiDAR budget per scan (the model samples 2048 of them, docs/model.md §2)
    )
    comm_range_m: float = schema.DEFAULT_COMM_RANGE_M
    brake_threshold: float = schema.DEFAULT_BRAKE_THRESHOLD
    tolerance_s: float | None = None  # None: half the measured ego frame period
    require: tuple[
        str, ...
    ] = ()  # "agent.modality" every trial must have (mmcd_data/ingest/presence.py)
    samples_per_shard: int = 100
    min_shards: int = (
        8  # per scenario: one for each rank × worker of e.g. 2 ranks × 4 loader workers
    )
    progress: bool = True
    engine: str = "local"  # stage 1 in local processes or as Ray tasks (mmcd_data/io/engine.py)
    ray_address: str | None = (
        None  # Ray: None starts a local instance; "auto" or "ray://HOST:PORT" joins a cluster
    )
    # the scenario of every source of this call, and a TOML of source path → scenario
    # (mmcd_data/ingest/scenarios.py); labels, not sync settings
    scenario: str | None = None
    scenario_map: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "require", parse_require(self.require))
        check_engine(self.engine, self.ray_address)
        self.scenario_names()  # a bad name or map file is refused before anything is read

    def scenario_names(self) -> ScenarioNames:
        return scenario_names(self.scenario, self.scenario_map)

    def sync(self) -> SyncConfig:
        return SyncConfig(
            comm_range_m=self.comm_range_m,
            tolerance_s=self.tolerance_s,
            max_points=self.max_points,
            brake_threshold=self.brake_threshold,
        )


@dataclass
class IngestReport:
    trials: list[str] = field(default_factory=list)
    built: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    renamed: list[str] = field(default_factory=list)  # "old → new": a source under a new scenario
    samples: int = 0
    shards: int = 0
    quarantine: list[dict[str, Any]] = field(default_factory=list)


def sync_digest(cfg: IngestConfig) -> str:
    """What makes a canonical trial: the sync settings and how the source was read. A topic map
    counts by its settings, less its `scenario`: a label (mmcd_data/ingest/scenarios.py), so two
    maps that differ only in it read their bags alike."""
    topic_map = topic_map_settings(cfg.topic_map) if cfg.topic_map else None
    settings = {"sync": dataclasses.asdict(cfg.sync()), "fmt": cfg.fmt, "topic_map": topic_map}
    if cfg.require:  # only when given, so datasets made before the option keep their digest
        settings["require"] = list(cfg.require)
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()


def topic_map_settings(path: str) -> str:
    """A topic-map file's settings as the sync digest counts them: its TOML without `scenario`,
    in a canonical form (a file that is not valid TOML counts by its text: the ROS 2 adapter
    refuses it, naming the file)."""
    text = Path(path).read_bytes().decode("utf-8", "replace")
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        return text
    table.pop("scenario", None)
    return json.dumps(table, sort_keys=True, default=str)


class Workers:
    """`map` in order over `n` processes (inline for one; mmcd_data/io/engine.py), with at most two
    results per worker in flight (a trial's samples are large: never queue them all); stage 1
    may run on Ray instead (`engine`). A job's exception is raised here, in job order; leaving
    the `with` block cancels what has not started and waits for what has, so an interrupted run
    stops writing before its temporaries are removed."""

    def __init__(
        self, n: int, progress: bool, engine: str = "local", ray_address: str | None = None
    ):
        self.n, self.progress, self.engine, self.ray_address = (
            max(1, n),
            progress,
            engine,
            ray_address,
        )
        self.running: list[Iterator[Done]] = []

    def __enter__(self) -> Workers:
        return self

    def __exit__(self, *exc: object) -> None:
        for results in self.running:
            results.close()  # cancels, and waits for the running jobs

    def map(
        self,
        fn: Callable[[Any], Any],
        jobs: list[Any],
        desc: str | None = None,
        engine: bool = False,
    ) -> Iterator[Any]:
        """Results in job order; a progress bar when `desc` is given; on this run's engine when
        `engine` is set, else in local processes."""
        where = (self.engine, self.ray_address) if engine else ("local", None)
        # fork: the jobs hold no threads, and a forked worker starts at once
        results = map_ordered(fn, jobs, self.n, *where, start_method="fork")
        self.running.append(results)
        on = self.progress and desc is not None
        for done in progress.bar(
            results, total=len(jobs), desc=desc, unit="trial", leave=True, on=on
        ):
            yield done.get()


def read_sidecars(trials_dir: Path) -> dict[str, dict[str, Any]]:
    """trial_id → sidecar for every canonical trial that has both files; orphans of an interrupted
    run (a trial without its sidecar or the reverse) are removed."""
    found = {}
    for side in sorted(trials_dir.glob(SIDECAR.format(trial_id="*"))):
        tid = side.name[: -len(SIDECAR.format(trial_id=""))]
        mcap = trials_dir / schema.TRIAL_FILE.format(trial_id=tid)
        if mcap.exists():
            found[tid] = json.loads(side.read_text())
        else:
            side.unlink()
    for mcap in trials_dir.glob("*.mcap"):
        if mcap.stem not in found:
            mcap.unlink()
    return found


def check_settings(
    existing: dict[str, dict[str, Any]], sync_id: str, items: list[sources.SourceItem]
) -> None:
    given = {str(Path(i.path).resolve()) for i in items}
    stale = [
        tid
        for tid, side in existing.items()
        if side["sync"] != sync_id and side["source"] not in given
    ]
    if stale:
        raise UserError(
            f"DATASET holds {len(stale)} trial(s) made with other sync settings, first {stale[0]}; "
            "pass their sources again or ingest into a new --out"
        )


def claim(
    outcomes: Iterable[Outcome],
    existing: dict[str, dict[str, Any]],
    trials_dir: Path,
    sync_id: str,
    report: IngestReport,
    items: list[sources.SourceItem],
) -> dict[str, StagedSamples]:
    """Move staged trials into place in discovery order; the first claimant of a trial_id wins."""
    claimed: dict[str, str] = {}
    staged_samples: dict[str, StagedSamples] = {}
    for o in outcomes:
        source = str(Path(items[o.index].path).resolve()) if not o.rejected else ""
        holder = not o.rejected and (
            claimed.get(o.trial_id)
            or other_source(existing.get(o.trial_id), source, o.staged is None)
        )
        # a source not kept has no notes: "… absent (trial kept)" would not hold
        report.quarantine += [q for q in o.problems if not holder or q.get("severity") != NOTE]
        if o.rejected:
            continue
        if holder:
            report.quarantine.append(
                quarantine_entry(
                    o.path,
                    f"duplicate trial_id {o.trial_id}: already ingested from {holder}",
                    "claim",
                )
            )
            if o.staged:
                Path(o.staged).unlink(missing_ok=True)
                o.staged_samples.discard()
            continue
        claimed[o.trial_id] = source
        if o.staged is None:  # unchanged since it was made: its frame-level problems still hold
            report.quarantine += existing[o.trial_id].get("quarantine", [])
            report.skipped.append(o.trial_id)
            continue
        # the same source under another trial id: ingested before under another scenario name
        for old in sorted(t for t, side in existing.items() if side["source"] == source):
            if old != o.trial_id:
                remove_trial(trials_dir, old)
                del existing[old]
                report.renamed.append(f"{old} → {o.trial_id}")
        os.replace(o.staged, trials_dir / schema.TRIAL_FILE.format(trial_id=o.trial_id))
        side = {
            "trial_id": o.trial_id,
            "scenario": o.scenario,
            "frames": o.frames,
            "source": source,
            "format": items[o.index].fmt,
            "fingerprint": o.fingerprint,
            "sync": sync_id,
            "quarantine": o.problems,
        }
        write_json(trials_dir / SIDECAR.format(trial_id=o.trial_id), side)
        existing[o.trial_id] = side
        staged_samples[o.trial_id] = o.staged_samples
        report.built.append(o.trial_id)
    # a trial no source of this call holds (ingested by an earlier call: another scenario's
    # folder) keeps its notes in the dataset's quarantine, as an unchanged source's do, so the
    # manifest's absent modalities and the card's notes cover every kept trial
    for trial_id in sorted(set(existing) - set(claimed)):
        report.quarantine += existing[trial_id].get("quarantine", [])
    return staged_samples


def remove_trial(trials_dir: Path, trial_id: str) -> None:
    """A canonical trial and its sidecar; the sidecar first, so an interruption leaves an orphan
    trial that `read_sidecars` removes, never a sidecar without its trial."""
    (trials_dir / SIDECAR.format(trial_id=trial_id)).unlink(missing_ok=True)
    (trials_dir / schema.TRIAL_FILE.format(trial_id=trial_id)).unlink(missing_ok=True)


def other_source(side: dict[str, Any] | None, source: str, skipped: bool) -> str | None:
    """The other source an existing canonical trial came from, when it is not this one."""
    if side is None or skipped or side["source"] == source:
        return None
    return side["source"]


# --- stage 2: canonical trials → shards, manifest ------------------------------------------------
def build_shards(
    out_dir: Path,
    existing: dict[str, dict[str, Any]],
    staged_samples: dict[str, StagedSamples],
    cfg: IngestConfig,
    workers: Workers,
) -> tuple[list[dict], dict, dict]:
    by_scenario: dict[str, list[str]] = defaultdict(list)
    for tid, side in existing.items():
        by_scenario[side["scenario"]].append(tid)
    rows, hazard, plan = [], {}, {}
    for scenario, tids in sorted(by_scenario.items()):
        # key order across trials, not trial_id order
        tids.sort(key=lambda t: schema.sample_key(t, 0))
        plan[scenario] = shard_plan(
            sum(existing[t]["frames"] for t in tids), cfg.samples_per_shard, cfg.min_shards
        )
        facts: dict[str, dict] = {}

        # The loop's values are passed in, not closed over; write_shards consumes the generator
        # within this iteration.
        def encoded(
            tids: list[str], scenario: str, facts: dict[str, dict]
        ) -> Iterator[EncodedSample]:
            for samples, counts in scenario_samples(
                out_dir, tids, staged_samples, cfg, workers, scenario
            ):
                merge_hazard(hazard.setdefault(scenario, {}), counts)
                for enc, fact in samples:
                    facts[enc.key] = fact
                    yield enc

        for info in write_shards(
            encoded(tids, scenario, facts), out_dir / schema.SHARDS_DIR, scenario, plan[scenario]
        ):
            shard = f"{schema.SHARDS_DIR}/{info.name}"
            rows += [
                {
                    **facts[e.key],
                    "shard": shard,
                    "offset": e.offset,
                    "sizes": e.sizes,
                    "sha256": info.sha256,
                }
                for e in info.samples
            ]
    return rows, hazard, plan


def scenario_samples(
    out_dir: Path,
    tids: list[str],
    staged_samples: dict[str, StagedSamples],
    cfg: IngestConfig,
    workers: Workers,
    scenario: str,
) -> Iterator[tuple[list[tuple[EncodedSample, dict]], dict]]:
    """Each trial's samples in order: copied from this run's staging, or read back (resumed
    trials)."""
    old = [
        (str(out_dir / schema.TRIALS_DIR / schema.TRIAL_FILE.format(trial_id=t)), cfg.sync())
        for t in tids
        if t not in staged_samples
    ]
    read_back = workers.map(trial_shard_samples, old)
    for t in progress.bar(
        tids, desc=f"shards {scenario}", unit="trial", leave=True, on=cfg.progress
    ):
        yield (
            (staged_samples[t].load(), staged_samples[t].hazard)
            if t in staged_samples
            else next(read_back)
        )


def prune_shards(out_dir: Path, rows: list[dict]) -> None:
    """Remove shards of an earlier run that this run did not write (a scenario now has fewer)."""
    keep = {r["shard"] for r in rows}
    for p in (out_dir / schema.SHARDS_DIR).glob("*.tar"):
        if f"{schema.SHARDS_DIR}/{p.name}" not in keep:
            p.unlink()


def inside(path: Path, folder: Path) -> bool:
    return path.resolve().is_relative_to(folder.resolve())


# --- the command ---------------------------------------------------------------------------------
def run(cfg: IngestConfig) -> IngestReport:
    if object_store.is_url(cfg.out):  # staged locally, then published (docs/data-contract.md §5)
        return object_store.staged(
            cfg.out,
            lambda staging: run_in(cfg, staging),
            need_complete=False,
            command="mmcd-data ingest",
        )
    return run_in(cfg, Path(cfg.out))


def run_in(cfg: IngestConfig, out_dir: Path) -> IngestReport:
    """`run` into the local folder `out_dir`: cfg.out itself, or the staging folder of a URL."""
    options = sources.SourceOptions(
        fmt=cfg.fmt, topic_map=cfg.topic_map, brake_threshold=cfg.brake_threshold
    )
    try:
        items = sources.discover(list(cfg.sources), options)
    except DataError as e:
        raise UserError(str(e)) from None
    items = [
        i for i in items if not inside(Path(i.path), out_dir)
    ]  # DATASET's own trials are outputs
    created = not out_dir.exists()
    trials_dir = out_dir / schema.TRIALS_DIR
    # One writer per dataset (docs/reliability.md §7): a second ingest is refused before it
    # touches anything, and the clean-up below runs only while this run holds the folder.
    with writer_lock.held(out_dir, "mmcd-data ingest"):
        trials_dir.mkdir(parents=True, exist_ok=True)
        try:
            return ingest(cfg, out_dir, trials_dir, items, options)
        except UserError:  # nothing could be ingested, or DATASET is inconsistent with this run
            if created and not any(
                p.is_file() and p.name != writer_lock.LOCK_FILE for p in out_dir.rglob("*")
            ):
                shutil.rmtree(out_dir, ignore_errors=True)  # refused input leaves nothing behind
            raise
        finally:
            remove_partials(out_dir)


def ingest(
    cfg: IngestConfig,
    out_dir: Path,
    trials_dir: Path,
    items: list[sources.SourceItem],
    options: sources.SourceOptions,
) -> IngestReport:
    remove_partials(out_dir)
    report = IngestReport()
    sync_id = sync_digest(cfg)
    existing = read_sidecars(trials_dir)
    check_settings(existing, sync_id, items)
    known = {
        side["fingerprint"]: (tid, side["scenario"])
        for tid, side in existing.items()
        if side["sync"] == sync_id
    }
    names = cfg.scenario_names()
    if unused := names.unused([i.path for i in items]):
        raise UserError(
            f"{names.map_file}: [scenarios] names {unused[0]}, which holds no source of this call"
            + (f" (and {len(unused) - 1} more)" if len(unused) > 1 else "")
        )
    # an absolute folder: a Ray worker on another node does not share this process's
    # working directory
    jobs = [
        Job(
            i,
            item,
            replace(options, scenario=names.of(item.path)),  # None: what the source says
            cfg.sync(),
            sync_id,
            known,
            str(trials_dir.resolve()),
            cfg.require,
        )
        for i, item in enumerate(items)
    ]
    with Workers(cfg.workers, cfg.progress, cfg.engine, cfg.ray_address) as workers:
        staged_samples = claim(
            workers.map(ingest_source, jobs, "ingest", engine=True),
            existing,
            trials_dir,
            sync_id,
            report,
            items,
        )
        if not existing:
            first = (
                report.quarantine[0]
                if report.quarantine
                else {"path": ", ".join(cfg.sources), "problem": "no source"}
            )
            raise InputRefused(
                f"nothing ingested: {len(report.quarantine)} problem(s), first {first['path']}: "
                f"{first['problem']}"
            )
        rows, hazard, plan = build_shards(out_dir, existing, staged_samples, cfg, workers)
    write_manifest(rows, out_dir / schema.MANIFEST, absent_by_modality(report.quarantine, existing))
    prune_shards(out_dir, rows)
    write_text(
        out_dir / schema.QUARANTINE,
        "".join(json.dumps(q, sort_keys=True) + "\n" for q in report.quarantine),
    )
    write_card(
        out_dir,
        rows,
        "MMCD collaborative driving dataset",
        creation(cfg, report, hazard, plan, items),
    )
    folder_configs.DATASET.write(out_dir, resolved_config(cfg, plan))
    report.trials = sorted(existing)
    report.samples, report.shards = len(rows), len({r["shard"] for r in rows})
    return report


def absent_by_modality(entries: list[dict[str, Any]], kept: dict[str, Any]) -> dict[str, list[str]]:
    """ "agent.modality" → the kept trials that lack it, from their notes."""
    out: dict[str, set[str]] = defaultdict(set)
    for e in entries:
        if e.get("absent") and e.get("trial_id") in kept:
            out[e["absent"]].add(e["trial_id"])
    return {k: sorted(v) for k, v in out.items()}


def creation(
    cfg: IngestConfig, report: IngestReport, hazard: dict, plan: dict, items: list
) -> dict[str, Any]:
    return {
        "tool": f"mmcd-data ingest (mmcd {__version__})",
        "source formats": sorted({i.fmt for i in items}),
        "sources in this run": len(items),
        "quarantined entries (this run)": sum(q.get("severity") != NOTE for q in report.quarantine),
        "frames": "built at the ego LiDAR times (camera times when the ego has no LiDAR)",
        "sync tolerance": "half the measured ego frame period"
        if cfg.tolerance_s is None
        else f"{cfg.tolerance_s} s",
        "comm range (m)": cfg.comm_range_m,
        "LiDAR budget (points per scan)": (
            "all points"
            if cfg.max_points is None
            else f"{cfg.max_points}: larger scans keep a random subset "
            "seeded by trial, agent and scan time"
        ),
        "brake threshold": (
            f"brake_raw ≥ {cfg.brake_threshold} → brake = 1, applied by the source adapters to "
            "continuous brake (a ROS 2 topic map may set its own); generated trials carry "
            "the expert's decision"
        ),
        "samples per shard": ", ".join(f"{s}: {n}" for s, n in sorted(plan.items())),
        "min shards per scenario": cfg.min_shards,
        **({"required modalities": ", ".join(cfg.require)} if cfg.require else {}),
        **scenarios_named(cfg),
        **notes_summary(report.quarantine),
        "hazard_visibility": {k: v for k, v in hazard.items() if v.get("brake_frames")},
        "ground_truth": {
            k: {g: v.get(g, 0) for g in GROUND_TRUTH_COUNTS} for k, v in hazard.items()
        },
        **optional_streams(hazard, report.quarantine),
    }


def scenarios_named(cfg: IngestConfig) -> dict[str, str]:
    """The card's line on how this run named its sources' scenarios (only when it did)."""
    named = [f"--scenario {cfg.scenario}"] if cfg.scenario else []
    named += [f"--scenario-map {cfg.scenario_map}"] if cfg.scenario_map else []
    return {"scenarios named by (this run)": ", ".join(named)} if named else {}


def resolved_config(cfg: IngestConfig, plan: dict) -> dict[str, Any]:
    config = dataclasses.asdict(cfg)
    for key in ("scenario", "scenario_map"):  # only when given: a default run's config stays
        if config[key] is None:
            del config[key]
    if (
        cfg.engine == "local"
    ):  # where stage 1 ran changes no output: a default run's config stays as it was
        del config["engine"], config["ray_address"]
    return {
        "command": "ingest",
        "version": __version__,
        "config": config,
        "sync": dataclasses.asdict(cfg.sync()),
        "samples_per_shard_by_scenario": plan,
    }
