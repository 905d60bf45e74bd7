"""Time of the learnability probe (`mmcd-data probe`) on a dataset's case folder, by stage.

    python bench/probe.py DATASET [--case C]

Stages: reading the case's shards alone (the bound: the bytes must be read), reading with every
probe's features (LiDAR grids, image grids, oracle state), and fitting + scoring all probes of
every scenario (one thread, as `probe.run` does). ratio = (features + fit) / read. Prints a table
and ends with one JSON line. Writes nothing into the dataset.
"""

from __future__ import annotations

import time
from pathlib import Path

import harness  # a sibling in bench/
from threadpoolctl import threadpool_limits

from mmcd_data import schema
from mmcd_data.probe import learnability
from mmcd_data.split import cases


def main() -> None:
    ap = harness.parser(__doc__)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--case", default=learnability.DEFAULT_CASE)
    args = ap.parse_args()
    cfg = learnability.ProbeConfig(dataset=args.dataset, case=args.case, write_cards=False)
    rows = learnability.read_case(cfg.case_dir)
    case = schema.case(args.case)
    wanted = frozenset(
        p for p in learnability.PROBES if p not in learnability.skipped_by_case(case)
    )

    t0 = time.perf_counter()
    n_bytes = sum(
        len(v)
        for s in cases.read_samples(cfg.case_dir, rows)
        for k, v in s.items()
        if k != "__key__"
    )
    t_read = time.perf_counter() - t0
    t0 = time.perf_counter()
    tables = learnability.collect(cfg.case_dir, rows, wanted, cfg.grid)
    t_features = time.perf_counter() - t0
    t0 = time.perf_counter()
    with threadpool_limits(limits=1):
        learnability.probe_tables(tables, case, cfg.seed)
    t_fit = time.perf_counter() - t0

    figures = {
        "samples": len(rows),
        "mib": round(n_bytes / 2**20, 1),
        "read_s": round(t_read, 2),
        "features_s": round(t_features, 2),
        "fit_s": round(t_fit, 2),
        "total_s": round(t_features + t_fit, 2),
        "ratio": round((t_features + t_fit) / t_read, 2),
    }
    print(f"{'stage':<22}{'seconds':>9}")
    for label, key in (
        ("read shards (bound)", "read_s"),
        ("read + features", "features_s"),
        ("fit + score", "fit_s"),
        ("probe total", "total_s"),
    ):
        print(f"{label:<22}{figures[key]:>9.2f}")
    print(
        f"{figures['samples']} samples, {figures['mib']} MiB of members; "
        f"ratio total / read {figures['ratio']}"
    )
    harness.finish(figures)


if __name__ == "__main__":
    main()
