"""Two generated sets, trial by trial: are the labels and the ground truth the same?

    python bench/compare_sets.py OLD NEW

OLD and NEW hold trial MCAPs of the same seed (the output of `mmcd-data generate`), for
instance before and after a change to the generator's sensors. Per trial it compares the
`/ego/action` messages (the labels) and the `/ground_truth/actors` messages byte for byte, and
per agent frame the hazard's pixel and LiDAR return counts of `/ground_truth/hazard_visibility`.
Prints one line per figure and ends with one JSON line; exits 1 if the trial lists, the labels or
the actors differ.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import harness  # a sibling in bench/
from mcap.reader import make_reader

LABELS, ACTORS, HAZARD = "/ego/action", "/ground_truth/actors", "/ground_truth/hazard_visibility"


def messages(path: Path) -> dict[str, list[bytes]]:
    """The payloads of the three topics, in log order."""
    out: dict[str, list[bytes]] = {LABELS: [], ACTORS: [], HAZARD: []}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=list(out)):
            out[channel.topic].append(message.data)
    return out


def compare(old: Path, new: Path) -> dict:
    names = sorted(p.name for p in old.glob("*.mcap"))
    if names != sorted(p.name for p in new.glob("*.mcap")):
        raise SystemExit(f"{old} and {new} hold different trials")
    same = {"labels": 0, "actors": 0}
    frames = pixels_equal = returns_equal = pixels_abs_diff = 0
    for name in names:
        a, b = messages(old / name), messages(new / name)
        same["labels"] += a[LABELS] == b[LABELS]
        same["actors"] += a[ACTORS] == b[ACTORS]
        for x, y in zip(a[HAZARD], b[HAZARD], strict=True):
            hx, hy = json.loads(x), json.loads(y)
            for agent, counts in hx["agents"].items():
                other = hy["agents"][agent]
                frames += 1
                pixels_equal += counts["pixels"] == other["pixels"]
                returns_equal += counts["lidar_returns"] == other["lidar_returns"]
                pixels_abs_diff += abs(counts["pixels"] - other["pixels"])
    return {
        "trials": len(names),
        "labels_identical": same["labels"],
        "actors_identical": same["actors"],
        "agent_frames": frames,
        "hazard_pixels_equal": pixels_equal,
        "hazard_pixels_abs_diff": pixels_abs_diff,
        "hazard_returns_equal": returns_equal,
    }


def main() -> None:
    ap = harness.parser(__doc__)
    ap.add_argument("old", type=Path)
    ap.add_argument("new", type=Path)
    args = ap.parse_args()
    r = compare(args.old, args.new)
    n = r["trials"]
    print(
        f"{n} trials; labels identical in {r['labels_identical']}, "
        f"actors in {r['actors_identical']}"
    )
    print(
        f"hazard pixel counts equal in {r['hazard_pixels_equal']} of {r['agent_frames']} agent "
        f"frames (sum of |differences| {r['hazard_pixels_abs_diff']}); LiDAR return counts equal "
        f"in {r['hazard_returns_equal']}"
    )
    harness.finish({"bench": "compare_sets", **r})
    sys.exit(0 if r["labels_identical"] == n and r["actors_identical"] == n else 1)


if __name__ == "__main__":
    main()
