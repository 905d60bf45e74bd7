"""`mmcd-model stress` wall time against plain `eval` of the same models on the same test splits.

    python bench/stress.py --runs RUNS --cases DATASET/cases [--stride 4] [--threads 2]

RUNS holds the main grid's runs (C/best.pt, D/best.pt, A/best.pt as `mmcd-model reproduce`
writes them). Measured in one process, back to back: eval of the teacher on C/test, of the
student on D/test and of the baseline on A/test (every frame), then stress of the teacher with
its student on C/test and of the baseline on A/test (every `--stride`-th frame, the full grid).
The bound is the three evals: stress evaluates 57 + 26 cells instead of 3, so a ratio near 1
means the cells cost little beside the encoders. Ends with one JSON line of the figures.
"""

from __future__ import annotations

import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import harness  # a sibling in bench/
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mmcd_model.evaluation import evaluate, stress  # noqa: E402


def timed(fn) -> tuple[float, object]:
    started = time.perf_counter()
    result = fn()
    return time.perf_counter() - started, result


def main() -> None:
    ap = harness.parser(__doc__)
    ap.add_argument("--runs", type=Path, required=True)
    ap.add_argument("--cases", type=Path, required=True)
    ap.add_argument("--stride", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    out = Path(tempfile.mkdtemp(prefix="bench-stress-"))
    ckpt = {n: str(args.runs / n / "best.pt") for n in "CDA"}
    figures = {}
    for name, case in (("C", "C"), ("D", "D"), ("A", "A")):
        seconds, result = timed(
            lambda name=name, case=case: evaluate.run(
                evaluate.EvalConfig(
                    ckpt=ckpt[name],
                    data=str(args.cases / case / "test"),
                    out=str(out / f"eval-{name}.json"),
                )
            )
        )
        figures[f"eval_{name}_s"] = seconds
        figures["test_frames"] = result["n_frames"]
    jobs = (
        (
            "C+D",
            stress.StressConfig(
                ckpt=ckpt["C"],
                student=ckpt["D"],
                data=str(args.cases / "C" / "test"),
                out=str(out / "stress-C"),
                frame_stride=args.stride,
            ),
        ),
        (
            "A",
            stress.StressConfig(
                ckpt=ckpt["A"],
                data=str(args.cases / "A" / "test"),
                out=str(out / "stress-A"),
                frame_stride=args.stride,
            ),
        ),
    )
    for name, cfg in jobs:
        seconds, result = timed(lambda cfg=cfg: stress.run(cfg))
        figures[f"stress_{name}_s"] = seconds
        figures[f"stress_{name}_frames"] = result["n_frames"]
    evals = sum(figures[f"eval_{n}_s"] for n in "CDA")
    stresses = figures["stress_C+D_s"] + figures["stress_A_s"]
    figures.update(
        stride=args.stride,
        threads=args.threads,
        eval_total_s=evals,
        stress_total_s=stresses,
        ratio=stresses / evals,
        load_avg=os.getloadavg()[0],
        peak_rss_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    )
    print(f"\n{'what':<34} {'seconds':>8}")
    for n in "CDA":
        print(f"{'eval ' + n + ' (every frame)':<34} {figures[f'eval_{n}_s']:>8.1f}")
    for name, _ in jobs:
        print(
            f"{'stress ' + name + f' (1 frame in {args.stride})':<34} "
            f"{figures[f'stress_{name}_s']:>8.1f}"
        )
    print(f"{'stress total / eval total':<34} {figures['ratio']:>8.2f}")
    harness.finish(figures)


if __name__ == "__main__":
    main()
