"""Visibility goals and brake shares per scenario, from recorded trials (docs/generator.md).

    python bench/visibility.py FOLDER [--json]

FOLDER holds trial MCAPs: the output of `mmcd-data generate`, or a dataset's `trials/` folder
(the canonical trials carry the same ground truth). Reads the action and hazard-visibility
topics of every trial and prints the table of `mmcd_data.sim.visibility` with the goals met.
"""

from __future__ import annotations

import sys
from pathlib import Path

import harness  # a sibling in bench/

from mmcd_data.mcap.trial_io import read_recording
from mmcd_data.sim.visibility import TrialFrames, goals_met, markdown, scenario_table


def trial_frames(path: Path) -> TrialFrames:
    rec = read_recording(path)
    hazard = {s.t_ns: s.value for s in rec.hazard}
    return TrialFrames(
        rec.info.scenario, [s.value for s in rec.actions], [hazard.get(s.t_ns) for s in rec.actions]
    )


def main(argv: list[str] | None = None) -> int:
    ap = harness.parser(__doc__)
    ap.add_argument("folder", type=Path)
    ap.add_argument("--json", action="store_true", help="end with one JSON line of the rows")
    args = ap.parse_args(argv)
    paths = sorted(args.folder.glob("*.mcap"))
    if not paths:
        print(f"{args.folder}: no .mcap trials", file=sys.stderr)
        return 1
    rows = scenario_table(trial_frames(p) for p in paths)
    print(markdown(rows))
    for r in rows:
        print(
            f"{r['scenario']}: "
            + ", ".join(f"{k} {'met' if v else 'MISSED'}" for k, v in goals_met(r).items())
        )
    if args.json:
        harness.finish(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
