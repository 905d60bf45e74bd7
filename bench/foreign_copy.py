"""A copy of generated trials in a user's format, for benchmarking ingest of foreign recordings.

    python bench/foreign_copy.py SRC_DIR OUT_DIR [--format carla|autocast] [--depth 80x60]
                                 [--workers N]

Every `*.mcap` trial of SRC_DIR (our profile, docs/data-contract.md §2) is re-recorded by
tests/support/foreign_formats.py into one folder per scenario, the scenario read from the trial's
`mmcd.trial` metadata (the recordings themselves do not carry it):

- `carla` (default): OUT_DIR/<scenario>/<name>/ a rosbag2 folder (metadata.yaml + <name>_0.mcap)
  as carla-ros-bridge publishes the trial; `<name>` is the trial id without the scenario
  ('overtaking-0003' → '0003'). OUT_DIR/topic_maps/<scenario>.toml names the scenario and the
  roles: `mmcd-data ingest OUT_DIR/<scenario> --topic-map OUT_DIR/topic_maps/<scenario>.toml`
  gives back the original trial ids. `--depth WxH` adds a depth camera of that size.
- `autocast`: OUT_DIR/<scenario>/AutoCast_<N>/<name>/ an AutoCast episode (N = 6, 8, 10 for
  overtaking, left turn, red light, as COOPERNAUT names them; other scenarios have no AutoCast
  scene and sit in OUT_DIR/<scenario>/<name>/, read as unknown).

OUT_DIR/index.json lists each trial: its id, scenario, the path written, the role or actor id of
each agent, and the seconds it took. Prints a line per trial, the total, and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import harness  # a sibling in bench/

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from support import foreign_formats as ff  # noqa: E402  (the converters live with the tests that check them)

from mmcd_data.mcap.trial_io import read_recording  # noqa: E402

TOPIC_MAPS = "topic_maps"
INDEX = "index.json"


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--depth {text!r}: expected WxH, e.g. 80x60") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"--depth {text!r}: sides must be at least 1")
    return w, h


def convert(src: str, out: str, fmt: str, depth: tuple[int, int] | None) -> dict:
    """One trial → its copy; what was written, and how long reading and writing took."""
    t0 = time.perf_counter()
    rec = read_recording(src)
    t_read = time.perf_counter() - t0
    scenario, trial_id = rec.info.scenario, rec.info.trial_id
    name = ff.short_name(trial_id, scenario)
    if fmt == "carla":
        path = ff.write_carla_bag(rec, Path(out) / scenario / name, ff.BagOptions(depth=depth))
        agents = {a: ff.role_of(a) for a in rec.agents}
    else:
        parent = ff.autocast_parent(Path(out) / scenario, scenario)
        result = ff.write_autocast_episode(rec, parent / name)
        path, agents = result.episode, result.agents
    size = sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())
    return {
        "trial_id": trial_id,
        "scenario": scenario,
        "source": src,
        "path": str(path),
        "agents": agents,
        "bytes": size,
        "read_s": round(t_read, 3),
        "total_s": round(time.perf_counter() - t0, 3),
    }


def main(argv: list[str] | None = None) -> int:
    ap = harness.parser(__doc__)
    ap.add_argument("src", type=Path, help="folder of our *.mcap trials")
    ap.add_argument("out", type=Path, help="where the copy goes (must not hold a copy yet)")
    ap.add_argument("--format", choices=("carla", "autocast"), default="carla")
    ap.add_argument("--depth", type=parse_size, default=None, help="WxH depth camera (carla)")
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args(argv)
    if args.depth is not None and args.format != "carla":
        ap.error("--depth is a carla-ros-bridge camera: AutoCast's layout has no depth")
    trials = sorted(p for p in args.src.glob("*.mcap") if not p.name.startswith("."))
    if not trials:
        ap.error(f"{args.src}: no *.mcap trials")
    if args.out.exists() and any(args.out.iterdir()):
        ap.error(f"{args.out} is not empty: a copy goes into a new folder")
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    jobs = [(str(p), str(args.out), args.format, args.depth) for p in trials]
    if args.workers > 1:
        with ProcessPoolExecutor(args.workers) as pool:
            done = list(pool.map(convert, *zip(*jobs)))
    else:
        done = [convert(*job) for job in jobs]
    for d in done:
        print(f"{d['trial_id']}: {d['path']} ({d['bytes'] / 1e6:.1f} MB, {d['total_s']:.2f} s)")
    if args.format == "carla":
        (args.out / TOPIC_MAPS).mkdir(exist_ok=True)
        for scenario in sorted({d["scenario"] for d in done}):
            (args.out / TOPIC_MAPS / f"{scenario}.toml").write_text(ff.topic_map_toml(scenario))
    wall = time.perf_counter() - t0
    index = {"format": args.format, "depth": args.depth, "wall_s": round(wall, 3), "trials": done}
    (args.out / INDEX).write_text(json.dumps(index, indent=1, sort_keys=True) + "\n")
    per = sorted(d["total_s"] for d in done)
    print(
        f"{len(done)} trials ({args.format}) in {wall:.1f} s with {args.workers} worker(s); "
        f"per trial median {per[len(per) // 2]:.2f} s, {sum(d['bytes'] for d in done) / 1e6:.0f} MB"
    )
    summary = {
        "format": args.format,
        "trials": len(done),
        "wall_s": round(wall, 3),
        "median_trial_s": per[len(per) // 2],
        "bytes": sum(d["bytes"] for d in done),
        "workers": args.workers,
    }
    harness.finish(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
