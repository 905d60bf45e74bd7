"""Is the brake decision learnable from where every vehicle is, when nobody says which is the
hazard? An upper bound for auxiliary targets that place every vehicle (not only the hazard).

    python bench/bev_oracle.py TRIALS_DIR --pin manifests/splits/builtin-seed0.json
        [--holdout RUN/validation.json]

Reads each trial's ground truth (`/ground_truth/actors`: every vehicle's box and velocity) and
the ego's pose, and turns each frame into a bird's-eye grid in the ego's ground frame
(x −10…50 m, y −20…20 m, 4 m cells): per cell the number of vehicle centres and their mean
velocity (vx, vy) in that frame — perfect perception of every vehicle, the hazard not marked,
no ego speed (as the learnability probe's perception probes, docs/generator.md §7). The probe's
boosted trees (`mmcd_data.probe.learnability.oracle_classifier`, balanced classes, no tuning) are
fitted on the pin's train trials of each scenario and scored on its test trials: ADR / IR and
balanced accuracy (the mean of ADR and drive-frame recall). With `--holdout` (a fit's
validation pin) it fits on the train trials the pin does not hold out and scores the held-out
ones instead: what perfect perception gets from the trials a fit with those validation trials
learns from. The test trials are then not read. Beside it, the same with the
hazard's own cell marked (a fourth channel), the probe's "told which car" case. Ends with one
JSON line.
"""

from __future__ import annotations

from pathlib import Path

import harness  # a sibling in bench/
import numpy as np

from mmcd_data.mcap.trial_io import read_recording
from mmcd_data.probe.features import GridSpec, occupancy_counts
from mmcd_data.probe.learnability import oracle_classifier, score
from mmcd_data.report.metrics import balanced_accuracy
from mmcd_data.split import pins
from mmcd_model.training import validation

# ego base_link: 10 m behind to 50 m ahead, 20 m to either side, the probe's 4 m cells
GRID = GridSpec(x_min=-10.0, x_max=50.0, y_min=-20.0, y_max=20.0)


def frame_grids(actors: dict, ego_pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One frame's grids, plain (count, mean vx, mean vy per cell) and with a fourth channel
    (the hazard's cell), from every vehicle but the ego (the one whose centre is nearest its
    pose) and the UAV."""
    vehicles = [b for b in actors["actors"] if b["class"] != "uav"]
    centres = np.array([b["center"] for b in vehicles], np.float64)
    others = np.arange(len(vehicles)) != np.argmin(
        np.linalg.norm(centres[:, :2] - ego_pose[:2, 3], axis=1)
    )
    ego_from_world = np.linalg.inv(ego_pose)
    rot = ego_from_world[:3, :3]
    at = (centres @ rot.T + ego_from_world[:3, 3])[others]
    velocity = np.array([b.get("velocity", (0.0, 0.0, 0.0)) for b in vehicles])[others] @ rot.T
    count = occupancy_counts(at, GRID)
    mean = [occupancy_counts(at, GRID, velocity[:, k]) / np.maximum(count, 1) for k in (0, 1)]
    plain = np.concatenate([count, *mean]).astype(np.float32)
    hazard = np.array([b["id"] == actors.get("hazard") for b in vehicles])[others]
    return plain, np.concatenate([plain, (occupancy_counts(at[hazard], GRID) > 0)])


def trial_rows(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(plain grids, grids with the hazard marked, brake labels) of one trial's frames."""
    rec = read_recording(path)
    actors = {s.t_ns: s.value for s in rec.actors}
    ego = {s.t_ns: s.value for s in rec.poses["ego"]}
    plain, marked, brake = [], [], []
    for a in rec.actions:
        if a.t_ns not in actors or a.t_ns not in ego:
            continue
        grids = frame_grids(actors[a.t_ns], np.asarray(ego[a.t_ns], np.float64))
        plain.append(grids[0])
        marked.append(grids[1])
        brake.append(int(a.value["brake"]))
    return np.array(plain), np.array(marked), np.array(brake, bool)


def scores(train: tuple, test: tuple, seed: int) -> dict:
    said = oracle_classifier(seed).fit(*train).predict(test[0]).astype(bool)
    return score(said, test[1]) | {"balanced": round(balanced_accuracy(said, test[1]), 4)}


def split_trials(scenario: dict, held: frozenset | None) -> dict[str, list[str]]:
    """{"train": fitted on, "test": scored on}: the pin's own, or with `held` (validation trials)
    the train trials outside it and those in it."""
    if held is None:
        return {"train": scenario["train"], "test": scenario["test"]}
    return {
        "train": [t for t in scenario["train"] if t not in held],
        "test": [t for t in scenario["train"] if t in held],
    }


def main() -> None:
    p = harness.parser(__doc__)
    p.add_argument(
        "trials", type=Path, help="folder of trial MCAPs (generated, or a dataset's trials/)"
    )
    p.add_argument("--pin", type=Path, required=True, help="split pin (train / test trials)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--holdout", type=Path, help="a fit's validation.json: score its held-out train trials"
    )
    a = p.parse_args()
    pin = pins.read(a.pin, pins.SPLIT_FORMAT)  # a clear error for a file that is not a split pin
    held = validation.held_out(validation.read_pin(a.holdout)) if a.holdout else None
    out = {}
    harness.print_header(
        ["scenario", "every vehicle, hazard not marked", "hazard's cell marked", "positions only"]
    )
    for scenario in sorted(pin["scenarios"]):
        parts = {}
        for part, trials in split_trials(pin["scenarios"][scenario], held).items():
            rows = [trial_rows(a.trials / f"{t}.mcap") for t in trials]
            parts[part] = [np.concatenate([r[k] for r in rows]) for k in range(3)]
        train, test = parts["train"], parts["test"]
        plain = scores((train[0], train[2]), (test[0], test[2]), a.seed)
        marked = scores((train[1], train[2]), (test[1], test[2]), a.seed)
        n = train[0].shape[1] // 3  # the count channel of (count, mean vx, mean vy)
        still = scores((train[0][:, :n], train[2]), (test[0][:, :n], test[2]), a.seed)
        out[scenario] = {"plain": plain, "marked": marked, "positions": still}
        cells = [
            f"{r['adr']:.3f} / {r['ir']:.3f} ({r['balanced']:.3f})" for r in (plain, marked, still)
        ]
        harness.print_row([scenario, *cells])
    harness.finish(out)


if __name__ == "__main__":
    main()
