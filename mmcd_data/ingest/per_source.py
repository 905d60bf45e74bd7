"""Stage 1 of ingest, per source (run in worker processes): one source → one canonical trial.

fingerprint (with the read, for our own MCAP) → load → validate → synchronise → `write_trial` under
a temporary name, then the trial's samples encoded as the canonical file reads back
(mmcd_data/mcap/readback.py) into a temporary blob. A DataError at any stage rejects this source
only, with a quarantine entry naming the stage; the main process decides which staged trial takes
which trial_id.
"""

from __future__ import annotations

import hashlib
import io
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mmcd_data import sources
from mmcd_data.dataset.card import hazard_counts
from mmcd_data.dataset.manifest import sample_row
from mmcd_data.dataset.samples import trial_samples
from mmcd_data.dataset.shards import EncodedSample, encode_sample
from mmcd_data.errors import DataError
from mmcd_data.ingest.canonical import canonical_samples
from mmcd_data.ingest.presence import absence_problem, absent_modalities, check_required
from mmcd_data.io.digest import hash_stream
from mmcd_data.mcap.profile import SourceChunks
from mmcd_data.mcap.trial_io import read_recording, write_trial
from mmcd_data.recording.sync import SyncConfig, synchronise
from mmcd_data.recording.validate import validate_recording
from mmcd_data.sources.paths import files_under, regular_file
from mmcd_data.trial import Recording, Trial

NOTE = "note"  # severity of an entry for a trial that was kept


@dataclass(frozen=True)
class Job:
    index: int
    item: sources.SourceItem
    options: sources.SourceOptions
    sync: SyncConfig
    sync_id: str
    # fingerprint → (trial_id, scenario) of canonical trials made with this sync_id
    known: dict[str, tuple[str, str]]
    trials_dir: str
    require: tuple[
        str, ...
    ] = ()  # "agent.modality" a trial must have (mmcd_data/ingest/presence.py)


@dataclass
class Outcome:
    index: int
    path: str
    fingerprint: str = ""
    trial_id: str | None = None
    scenario: str | None = None
    frames: int = 0
    staged: str | None = None  # the canonical trial, written under a temporary name
    problems: list[dict[str, str]] = field(default_factory=list)  # quarantine entries
    rejected: bool = False
    staged_samples: StagedSamples | None = None  # its encoded samples, for stage 2


@dataclass
class StagedSamples:
    """The samples of a trial built in this run, staged for stage 2: their tar blocks in a
    temporary file next to the staged trial, and per sample its key, length, sizes and manifest
    facts."""

    blob: str
    samples: list[
        tuple[str, int, dict[str, int], dict[str, Any]]
    ]  # key, blob bytes, sizes, manifest facts
    hazard: dict[str, int]

    def load(self) -> list[tuple[EncodedSample, dict[str, Any]]]:
        data, at, out = Path(self.blob).read_bytes(), 0, []
        for key, n, sizes, facts in self.samples:
            out.append((EncodedSample(key, data[at : at + n], sizes), facts))
            at += n
        Path(self.blob).unlink()
        return out

    def discard(self) -> None:
        Path(self.blob).unlink(missing_ok=True)


def fingerprint(path: str | os.PathLike, source_root: str | os.PathLike | None = None) -> str:
    """sha256 over a source's content (a folder: every file's relative path and bytes, sorted).
    Every file passes the path rule first (sources/paths.py): a symlink out of `source_root` or a
    FIFO refuses the source here, before anything of it is opened."""
    root, h = Path(path), hashlib.sha256()
    top = source_root if source_root is not None else path
    files = [root] if not root.is_dir() else files_under(root, top)
    for p in files:
        h.update(p.relative_to(root).as_posix().encode() + b"\0" if p != root else b"\0")
        with open(regular_file(p, top), "rb") as f:
            hash_stream(h, f)
    return h.hexdigest()


def read_and_fingerprint(
    path: str | os.PathLike, source_root: str | os.PathLike | None = None
) -> tuple[str, bytes]:
    """A single-file source's `fingerprint` and its bytes, from one read: the decoder then reads
    the bytes from memory instead of the file a second time (the file is decoded whole anyway)."""
    top = source_root if source_root is not None else path
    with open(regular_file(path, top), "rb") as f:
        content = f.read()
    h = hashlib.sha256(b"\0")  # as `fingerprint` hashes a single file: an empty relative name
    h.update(content)
    return h.hexdigest(), content


def quarantine_entry(path: str, problem: str, stage: str, **extra: str) -> dict[str, str]:
    return {"path": str(path), "problem": problem, "stage": stage, **extra}


def note_entries(rec: Recording, trial_id: str) -> list[dict[str, str]]:
    """What a kept trial lacks or had repaired, as quarantine entries of severity `note`
    (`absent: agent.modality`, or the adapter's `note: kind`); the card counts them."""
    out = [
        quarantine_entry(
            rec.path,
            absence_problem(a, m),
            "load",
            trial_id=trial_id,
            severity=NOTE,
            absent=f"{a}.{m}",
        )
        for a, m in absent_modalities(rec)
    ]
    out += [
        quarantine_entry(rec.path, text, "load", trial_id=trial_id, severity=NOTE, note=kind)
        for kind, text in sorted(rec.notes.items())
    ]
    return out


def ingest_source(job: Job) -> Outcome:
    out = Outcome(job.index, str(job.item.path))
    stage = "fingerprint"
    try:
        own_file = job.item.fmt == sources.FORMAT_MCAP and not Path(job.item.path).is_dir()
        if own_file:  # our own profile: its bytes are read once, hashed here and decoded below
            out.fingerprint, content = read_and_fingerprint(job.item.path, job.item.source_root)
        else:
            out.fingerprint = fingerprint(job.item.path, job.item.source_root)
        if out.fingerprint in job.known:
            trial_id, scenario = job.known[out.fingerprint]
            if job.options.scenario in (None, scenario):  # else: renamed, so built again
                out.trial_id = trial_id
                return out
        stage = "load"
        reuse = SourceChunks() if job.item.fmt == sources.FORMAT_MCAP else None
        if (
            reuse is not None
        ):  # our own profile, read here to keep its chunks (the path rule as in sources.load)
            regular_file(job.item.path, job.item.source_root, allow_empty=False)
            rec = read_recording(job.item.path, reuse, io.BytesIO(content) if own_file else None)
            check_own_scenario(job, rec)
        else:
            rec = sources.load(job.item, job.options)
        stage = "validate"
        check_required(rec, job.require)
        validate_recording(rec)
        stage = "sync"
        problems: list[str] = []
        trial = synchronise(rec, job.sync, problems)
        out.problems = note_entries(rec, trial.info.trial_id)
        out.problems += [
            quarantine_entry(out.path, p, "sync", trial_id=trial.info.trial_id) for p in problems
        ]
        stage = "write"
        staged = Path(job.trials_dir) / f".{trial.info.trial_id}.{job.index}.staged.partial"
        write_trial(
            trial, staged, reuse
        )  # an unchanged chunk of our own source is not compressed again
        out.staged_samples = stage_samples(trial, staged, job.sync, reuse)
    except DataError as e:
        out.problems.append(quarantine_entry(e.path, e.problem, stage))
        out.rejected = True
        return out
    except Exception as e:  # noqa: BLE001 — an adapter's unexpected failure rejects this source only
        if stage == "write":
            raise  # our own output failed (disk full, say): not the source's fault
        out.problems.append(quarantine_entry(out.path, f"{type(e).__name__}: {e}", stage))
        out.rejected = True
        return out
    out.trial_id, out.scenario, out.frames, out.staged = (
        trial.info.trial_id,
        trial.info.scenario,
        len(trial.frames),
        str(staged),
    )
    return out


def check_own_scenario(job: Job, rec: Recording) -> None:
    """Our own trials keep the scenario they were made in: it is what their traffic is, so a
    `--scenario` naming another is refused for that source, not applied."""
    if job.options.scenario not in (None, rec.info.scenario):
        raise DataError(
            job.item.path,
            f"an mmcd trial of scenario {rec.info.scenario!r}; --scenario "
            f"{job.options.scenario!r} names recordings that carry no scenario of their own",
        )


def stage_samples(
    trial: Trial, staged: Path, sync: SyncConfig, reuse: SourceChunks | None = None
) -> StagedSamples:
    """Encode the samples of the trial as its canonical file reads back
    (mmcd_data/ingest/canonical.py,
    which the closed loop's live frames go through too), into a temporary file next to it, so
    stage 2 copies them instead of re-reading the MCAP."""
    view, stream = canonical_samples(
        trial, str(staged), sync, reuse.quaternions if reuse is not None else None
    )  # synchronised once
    blob = staged.with_name(staged.name.replace(".staged.partial", ".samples.partial"))
    samples = []
    with open(blob, "wb") as f:
        for s in stream:
            enc = encode_sample(s)
            f.write(enc.blob)
            samples.append((enc.key, len(enc.blob), enc.sizes, sample_row(s)))
    return StagedSamples(str(blob), samples, hazard_counts(view))


def trial_shard_samples(
    job: tuple[str, SyncConfig],
) -> tuple[list[tuple[EncodedSample, dict]], dict]:
    """A canonical trial read back and re-synchronised (an identity: its streams already sit on
    the frame times and within the budget), as encoded samples with their manifest facts."""
    path, sync = job
    trial = synchronise(read_recording(path), sync)
    out = [(encode_sample(s), sample_row(s)) for s in trial_samples(trial)]
    return out, hazard_counts(trial)
