"""A small dataset laid out as docs/data-contract.md §3.1 (trials/, shards/, manifest.parquet),
built from the real writers (mcap.trial_io, samples, shards, manifest) so split / verify / info
tests do not depend on ingest."""

from __future__ import annotations

from pathlib import Path

from mmcd_data import schema
from mmcd_data.dataset import manifest, samples, shards
from mmcd_data.mcap import trial_io
from support.synthetic_trial import make_trial


def dataset_trial(
    scenario: str, index: int, braking: bool, n_frames: int = 3, agents=("ego", "cav1")
):
    trial = make_trial(
        n_frames=n_frames,
        agents=agents,
        trial_id=schema.trial_id(scenario, index),
        scenario=scenario,
        n_points=16,
    )
    for f in trial.frames:  # a steady trial never brakes; a braking one brakes on its odd frames
        f.action["brake"] = f.action["brake"] if braking else 0
        f.action["brake_raw"] = float(f.action["brake"])
    return trial


def build_dataset(
    root: Path,
    trials: dict[str, list[bool]],
    n_frames: int = 3,
    samples_per_shard: int = 4,
    agents=("ego", "cav1"),
) -> list[dict]:
    """`trials` maps scenario → one braking flag per trial. Returns the manifest rows."""
    rows = []
    for scenario, flags in trials.items():
        built = [dataset_trial(scenario, i, b, n_frames, agents) for i, b in enumerate(flags)]
        for t in built:
            trial_io.write_trial(
                t, root / schema.TRIALS_DIR / schema.TRIAL_FILE.format(trial_id=t.info.trial_id)
            )
        stream = [s for t in built for s in samples.trial_samples(t)]
        by_key = {
            s["__key__"]: (t, f) for t in built for s, f in zip(samples.trial_samples(t), t.frames)
        }
        for info in shards.write_shards(
            stream, root / schema.SHARDS_DIR, scenario, samples_per_shard
        ):
            for e in info.samples:
                t, f = by_key[e.key]
                rows.append(
                    {
                        "key": e.key,
                        "trial_id": t.info.trial_id,
                        "scenario": scenario,
                        "frame": f.index,
                        "t_ns": f.t_ns,
                        "brake": int(f.action["brake"]),
                        "agents": sorted(f.agents, key=schema.agent_sort_key),
                        "modalities": samples.sample_modalities(dict.fromkeys(e.sizes)),
                        "shard": f"{schema.SHARDS_DIR}/{info.name}",
                        "offset": e.offset,
                        "sizes": dict(e.sizes),
                        "sha256": info.sha256,
                    }
                )
    manifest.write_manifest(rows, root / schema.MANIFEST)
    return rows
