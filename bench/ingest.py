"""Ingest throughput against a bound measured in the same run (results in BENCHMARKS.md).

    python bench/ingest.py [--quick] [--source DIR] [--workers N]

Without --source it generates a set with `mmcd-data generate` (quick: 2 overtaking trials;
full: the default set, 3 ground scenarios × 24 trials). The bound reads every message of the
same trials with the same CRC-validating MCAP reader and writes their bytes to one tar, no other
work. Ingest runs end to end (workers=1 unless told, as the bound is one process) under cProfile,
which attributes its time to: source read + decode, validation (JPEG decode, finite checks),
sync, canonical MCAP write, the in-memory canonical view, sample encoding (npy, JSON), tar
blocks, shard write + sha256, source fingerprint (with the one read of our own MCAP), manifest,
card. Prints a table and ends with one JSON line.
"""

from __future__ import annotations

import cProfile
import pstats
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import harness  # a sibling in bench/
from mcap.records import Message

from mmcd_data import schema
from mmcd_data.dataset.shards import tar_header
from mmcd_data.ingest.dataset import IngestConfig, run
from mmcd_data.mcap.reader import iter_records

# (label, functions whose cumulative time it is); listed inner-first where they nest
STAGES = [
    ("source read + decode", ("/sources/", "load")),
    ("validate (JPEG, points)", ("validate.py", "validate_recording")),
    ("sync (match, downsample)", ("sync.py", "synchronise")),
    ("canonical MCAP write", ("trial_io.py", "write_trial")),
    ("MCAP read (source, resumed)", ("trial_io.py", "read_recording")),
    ("canonical view (in memory)", ("readback.py", "as_trial")),
    ("encode samples (npy, json)", ("samples.py", "trial_samples")),
    ("tar blocks", ("shards.py", "encode_sample")),
    ("shard write + sha256", ("shards.py", "write_shard")),
    ("source fingerprint", ("ingest_trial.py", "fingerprint")),
    ("source read + fingerprint", ("ingest_trial.py", "read_and_fingerprint")),
    ("manifest", ("manifest.py", "write_manifest")),
    ("card", ("card.py", "write_card")),
]


def generate(out: Path, quick: bool) -> None:
    if quick:
        cmd = [
            "mmcd-data",
            "generate",
            "--scenario",
            "overtaking",
            "--trials",
            "2",
            "--seed",
            "0",
            "--out",
            str(out),
        ]
    else:
        cmd = [
            "mmcd-data",
            "generate",
            "--scenario",
            "all",
            "--trials",
            "24",
            "--seed",
            "0",
            "--out",
            str(out),
        ]
    subprocess.run(cmd, check=True)


def bound(trials: list[Path], out: Path) -> tuple[float, int, int]:
    """Read every message (CRCs validated, as ingest's reader does) and tar its bytes."""
    start, n_bytes, n_msgs = time.perf_counter(), 0, 0
    with open(out, "wb") as f:
        for path in trials:
            for record in iter_records(path):
                if isinstance(record, Message):
                    name = f"{path.stem}_{n_msgs:06d}.meta.json"
                    f.write(tar_header(name, len(record.data)))
                    f.write(record.data)
                    f.write(b"\0" * (-len(record.data) % tarfile.BLOCKSIZE))
                    n_bytes += len(record.data)
                    n_msgs += 1
        f.write(b"\0" * 2 * tarfile.BLOCKSIZE)
    return time.perf_counter() - start, n_bytes, n_msgs


def plain_ingest(src: Path, out: Path, workers: int) -> float:
    """A fresh ingest without the profiler (its overhead would count against ingest)."""
    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    run(IngestConfig(sources=(str(src),), out=str(out), workers=workers, progress=False))
    return time.perf_counter() - start


def stage_times(stats: pstats.Stats) -> dict[str, float]:
    found = {}
    for (file, _, func), (_, _, _, cum, _) in stats.stats.items():
        for label, (suffix, name) in STAGES:
            if func == name and suffix in file:
                found[label] = found.get(label, 0.0) + cum
    return found


def main() -> None:
    ap = harness.parser(__doc__, quick="2 overtaking trials instead of the default set")
    ap.add_argument(
        "--source", type=Path, help="existing folder of MCAP trials instead of generating"
    )
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument(
        "--repeat",
        type=int,
        default=3,
        help="best of N for bound and ingest (a shared machine is noisy)",
    )
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-ingest-"))
    try:
        src = args.source or tmp / "src"
        if args.source is None:
            generate(src, args.quick)
        trials = sorted(src.glob("*.mcap"))
        source_bytes = sum(p.stat().st_size for p in trials)
        t_bound, msg_bytes, n_msgs = min(
            bound(trials, tmp / "bound.tar") for _ in range(args.repeat)
        )
        prof = cProfile.Profile()
        start = time.perf_counter()
        prof.enable()
        report = run(
            IngestConfig(
                sources=(str(src),), out=str(tmp / "ds"), workers=args.workers, progress=False
            )
        )
        prof.disable()
        t_ingest = time.perf_counter() - start
        stages = stage_times(pstats.Stats(prof)) if args.workers == 1 else {}
        shard_bytes = sum(p.stat().st_size for p in (tmp / "ds" / schema.SHARDS_DIR).glob("*.tar"))
        t_plain = min(plain_ingest(src, tmp / "ds", args.workers) for _ in range(args.repeat))
        print_table(
            len(trials),
            report.samples,
            source_bytes,
            t_bound,
            n_msgs,
            t_plain,
            t_ingest,
            stages,
            shard_bytes,
        )
        figures = {
            "trials": len(trials),
            "samples": report.samples,
            "source_mb": source_bytes / 1e6,
            "message_mb": msg_bytes / 1e6,
            "bound_s": t_bound,
            "bound_samples_per_s": report.samples / t_bound,
            "bound_mb_per_s": source_bytes / 1e6 / t_bound,
            "ingest_s": t_plain,
            "ingest_samples_per_s": report.samples / t_plain,
            "ingest_mb_per_s": source_bytes / 1e6 / t_plain,
            "ratio": t_bound / t_plain,
            "workers": args.workers,
            "shard_mb": shard_bytes / 1e6,
            "repeat": args.repeat,
            "stages_s": {k: round(v, 3) for k, v in stages.items()},
        }
        harness.finish(figures)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def print_table(
    n_trials, n_samples, source_bytes, t_bound, n_msgs, t_plain, t_prof, stages, shard_bytes
) -> None:
    mb = source_bytes / 1e6
    print(f"{n_trials} trials, {n_samples} samples, {mb:.1f} MB of MCAP source, {n_msgs} messages")
    print(f"{'':28} {'seconds':>8} {'samples/s':>10} {'MB/s':>8}")
    print(
        f"{'bound (read + tar)':28} {t_bound:8.2f} {n_samples / t_bound:10.1f} {mb / t_bound:8.1f}"
    )
    print(f"{'ingest':28} {t_plain:8.2f} {n_samples / t_plain:10.1f} {mb / t_plain:8.1f}")
    print(
        f"ratio ingest / bound throughput: {t_bound / t_plain:.2f}   "
        f"(shards {shard_bytes / 1e6:.1f} MB)"
    )
    if stages:
        print(
            f"\nwhere ingest's time goes (cProfile, {t_prof:.2f} s with profiler on; "
            "stages overlap where"
        )
        print("they nest: 'source read' includes the MCAP read of an MCAP source):")
        for label, _ in STAGES:
            if label in stages:
                print(f"  {label:30} {stages[label]:7.2f} s  {100 * stages[label] / t_prof:5.1f} %")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
