"""Is the brake decision learnable from where every vehicle is, when nobody says which is the
hazard? An upper bound for auxiliary targets that place every vehicle (not only the hazard).

    python bench/bev_oracle.py TRIALS_DIR --pin manifests/splits/builtin-seed0.json

Reads each trial's ground truth (`/ground_truth/actors`: every vehicle's box and velocity) and
the ego's pose, and turns each frame into a bird's-eye grid in the ego's ground frame
(x −10…50 m, y −20…20 m, 4 m cells): per cell the number of vehicle centres and their mean
velocity (vx, vy) in that frame — perfect perception of every vehicle, the hazard not marked,
no ego speed (as the learnability probe's perception probes, docs/generator.md §7). The probe's
boosted trees (`mmcd_data.probe.learnability.oracle_classifier`, balanced classes, no tuning) are
fitted on the pin's train trials of each scenario and scored on its test trials: ADR / IR and
balanced accuracy (the mean of ADR and drive-frame recall). Beside it, the same with the
hazard's own cell marked (a fourth channel), the probe's "told which car" case. Ends with one
JSON line.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from mmcd_data.mcap.trial_io import read_recording
from mmcd_data.probe.learnability import oracle_classifier

X_RANGE, Y_RANGE, CELL_M = (-10.0, 50.0), (-20.0, 20.0), 4.0
NX = int((X_RANGE[1] - X_RANGE[0]) / CELL_M)
NY = int((Y_RANGE[1] - Y_RANGE[0]) / CELL_M)


def frame_grid(actors: dict, ego_from_world: np.ndarray, mark_hazard: bool) -> np.ndarray:
    """(channels · NX · NY,) grid of one frame: count, mean vx, mean vy [, hazard here]."""
    grid = np.zeros((4 if mark_hazard else 3, NX, NY), np.float32)
    rot = ego_from_world[:3, :3]
    ego_id = actors.get("ego_id")
    for box in actors["actors"]:
        if box["class"] == "uav" or box["id"] == ego_id:
            continue
        c = ego_from_world @ np.append(np.asarray(box["center"], np.float64), 1.0)
        i = int((c[0] - X_RANGE[0]) // CELL_M)
        j = int((c[1] - Y_RANGE[0]) // CELL_M)
        if not (0 <= i < NX and 0 <= j < NY):
            continue
        v = rot @ np.asarray(box.get("velocity", (0.0, 0.0, 0.0)), np.float64)
        grid[0, i, j] += 1
        grid[1, i, j] += v[0]
        grid[2, i, j] += v[1]
        if mark_hazard and box["id"] == actors.get("hazard"):
            grid[3, i, j] = 1
    occupied = grid[0] > 0
    grid[1][occupied] /= grid[0][occupied]
    grid[2][occupied] /= grid[0][occupied]
    return grid.ravel()


def trial_rows(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(plain grids, grids with the hazard marked, brake labels) of one trial's frames."""
    rec = read_recording(path)
    actors = {s.t_ns: s.value for s in rec.actors}
    ego = {s.t_ns: s.value for s in rec.poses["ego"]}
    plain, marked, brake = [], [], []
    for a in rec.actions:
        if a.t_ns not in actors or a.t_ns not in ego:
            continue
        pose = np.asarray(ego[a.t_ns], np.float64)
        boxes = actors[a.t_ns]
        # the ego's own box: the vehicle whose centre is nearest its pose
        ego_id = min(
            (b for b in boxes["actors"] if b["class"] != "uav"),
            key=lambda b: np.linalg.norm(np.asarray(b["center"][:2]) - pose[:2, 3]),
        )["id"]
        frame = boxes | {"ego_id": ego_id}
        plain.append(frame_grid(frame, np.linalg.inv(pose), False))
        marked.append(frame_grid(frame, np.linalg.inv(pose), True))
        brake.append(int(a.value["brake"]))
    return np.array(plain), np.array(marked), np.array(brake, bool)


def scores(train: tuple, test: tuple, seed: int) -> dict:
    clf = oracle_classifier(seed).fit(train[0], train[1])
    said = clf.predict(test[0]).astype(bool)
    truth = test[1]
    adr = float(said[truth].mean()) if truth.any() else float("nan")
    drive_recall = float((~said[~truth]).mean())
    ir = float((said == truth).mean())
    return {
        "adr": round(adr, 4),
        "ir": round(ir, 4),
        "balanced": round((adr + drive_recall) / 2, 4),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "trials", type=Path, help="folder of trial MCAPs (generated, or a dataset's trials/)"
    )
    p.add_argument("--pin", type=Path, required=True, help="split pin (train / test trials)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    pin = json.loads(a.pin.read_text())
    out = {}
    print("| scenario | every vehicle, hazard not marked | hazard's cell marked |")
    print("|---|---|---|")
    for scenario in sorted(pin["scenarios"]):
        parts = {}
        for part in ("train", "test"):
            rows = [trial_rows(a.trials / f"{t}.mcap") for t in pin["scenarios"][scenario][part]]
            parts[part] = [np.concatenate([r[k] for r in rows]) for k in range(3)]
        train, test = parts["train"], parts["test"]
        plain = scores((train[0], train[2]), (test[0], test[2]), a.seed)
        marked = scores((train[1], train[2]), (test[1], test[2]), a.seed)
        out[scenario] = {"plain": plain, "marked": marked}
        cells = [f"{r['adr']:.3f} / {r['ir']:.3f} ({r['balanced']:.3f})" for r in (plain, marked)]
        print(f"| {scenario} | " + " | ".join(cells) + " |", flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
