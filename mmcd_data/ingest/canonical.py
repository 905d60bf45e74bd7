"""A synchronised trial's samples as the dataset stores them, the one way both paths make them.

Ingest (stage 1, `ingest/per_source.stage_samples`) turns every trial it has just synchronised
into samples here: the trial as its canonical MCAP reads back, synchronised once
(`mcap.readback.as_trial`), then one WebDataset sample per frame (`samples.trial_samples`). The
closed loop (`mmcd_model/evaluation/online.py`) turns one live frame of an episode into the
sample its recording would hold by the same call, on a trial of that one frame
(`sim.drive.Observation.live_trial`), so a model in the loop gets the bytes the shards hold for that
frame: the same JPEG, the same LiDAR budget, the same poses through the same quaternions.

What a frame's sample reads of other frames: nothing, wherever re-synchronising the canonical
file is an identity (`readback.frames_rematch_themselves`: frames farther apart than the
matching tolerance, every ego sensor at every frame), which always holds for the generator's
trials at the default tolerance. Elsewhere `as_trial` synchronises the whole recording, and
there a frame may match a neighbour's message (a tolerance wider than half a period) or estimate
a speed from the poses either side of it (a source without speeds): a live frame has no next
frame, so only recorded trials take that branch.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from mmcd_data.dataset.samples import trial_samples
from mmcd_data.mcap.readback import as_trial
from mmcd_data.recording.sync import SyncConfig
from mmcd_data.trial import Trial


def canonical_samples(
    trial: Trial, path: str, sync: SyncConfig, known=None
) -> tuple[Trial, Iterator[dict[str, Any]]]:
    """The trial as the canonical file `write_trial(trial, path, reuse)` reads back and
    synchronises (`known` = `reuse.quaternions`, as in `readback.as_trial`), and its samples, one
    per frame, keyed by the frames' own indices."""
    view = as_trial(trial, path, sync, known)
    return view, trial_samples(view)


def frame_sample(trial: Trial, path: str, sync: SyncConfig) -> dict[str, Any]:
    """The one sample of a trial of one frame (a live frame: `Observation.live_trial`)."""
    if len(trial.frames) != 1:
        raise ValueError(f"a trial of one frame expected, got {len(trial.frames)}")
    (sample,) = canonical_samples(trial, path, sync)[1]
    return sample
