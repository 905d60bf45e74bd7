"""Scaling of `generate` and `ingest` over engines and workers (docs/generator.md §10; results
in BENCHMARKS.md).

    python bench/scale.py [--quick] [--trials N] [--frames N]

Runs the same trial set (every ground scenario, seed 0) through `mmcd-data generate` and then
`mmcd-data ingest` on:
- the local engine with 1 and 2 worker processes;
- Ray with 1 and 2 workers (a local Ray instance of that many CPUs, started by the engine);
- two Ray nodes on this machine: a head and a worker started as separate `ray start --block`
  processes with one CPU each, stopped at the end (only the processes this script started).
Reports trials/s and the speed-up over the local engine's one worker, checks that every run
wrote the same bytes, and times the per-task overhead of each engine on tasks that do nothing
(so per-trial cost + overhead predicts N nodes: trials/s ≈ N·cpus / (cost + overhead)). Ray's
start-up is timed apart from the runs. Wall-clock figures: run it on an otherwise idle machine
(the JSON line records the load average at the start and the end). Prints a table and ends with
one JSON line.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import harness  # a sibling in bench/

from mmcd_data.ingest.dataset import IngestConfig
from mmcd_data.ingest.dataset import run as ingest_run
from mmcd_data.io import engine
from mmcd_data.sim.generate import GenerateConfig
from mmcd_data.sim.generate import run as generate_run

OVERHEAD_TASKS = 200


def digest(folder: Path, pattern: str) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.glob(pattern)):
        h.update(p.name.encode() + b"\0" + p.read_bytes())
    return h.hexdigest()


def noop(item: str) -> str:
    return item


def overhead_s(name: str, workers: int, address: str | None) -> float:
    """Worker-seconds per task that does nothing: what the engine adds to each trial (scheduling,
    (de)serialising, the round trip). The difference of a call of 2n and one of n tasks, so the
    fixed cost of a call (a local pool's start) cancels out."""

    def timed(n: int) -> float:
        t0 = time.perf_counter()
        for done in engine.map_unordered(
            noop, [str(i) for i in range(n)], workers, name, address, start_method="fork"
        ):
            done.get()
        return time.perf_counter() - t0

    timed(2 * workers)  # warm the workers
    return max(0.0, timed(2 * OVERHEAD_TASKS) - timed(OVERHEAD_TASKS)) / OVERHEAD_TASKS * workers


def one_run(
    label: str, name: str, workers: int, address: str | None, cfg: GenerateConfig, tmp: Path
) -> dict:
    out, ds = tmp / label / "trials", tmp / label / "ds"
    t0 = time.perf_counter()
    trials = generate_run(replace(cfg, out=out, workers=workers, engine=name, ray_address=address))
    gen_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    ingest_run(
        IngestConfig(
            sources=(str(out),),
            out=str(ds),
            workers=workers,
            engine=name,
            ray_address=address,
            progress=False,
        )
    )
    ing_s = time.perf_counter() - t0
    row = {
        "run": label,
        "engine": name,
        "workers": workers,
        "trials": len(trials),
        "generate_s": round(gen_s, 2),
        "generate_trials_per_s": round(len(trials) / gen_s, 3),
        "ingest_s": round(ing_s, 2),
        "ingest_trials_per_s": round(len(trials) / ing_s, 3),
        "overhead_ms_per_task": round(1000 * overhead_s(name, workers, address), 2),
        "trials_digest": digest(out, "*.mcap"),
        "shards_digest": digest(ds / "shards", "*.tar"),
    }
    shutil.rmtree(tmp / label, ignore_errors=True)
    return row


def ray_session(workers: int, address: str | None) -> float:
    """Connect (starting a local instance when `address` is None); returns the seconds it took."""
    t0 = time.perf_counter()
    engine.start_ray(workers, address)
    return time.perf_counter() - t0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_two_nodes(tmp: Path) -> tuple[list[subprocess.Popen], str]:
    """A head and a worker node, one CPU each, as two `ray start --block` processes."""
    ray_cli = str(Path(sys.executable).with_name("ray"))
    port = free_port()
    address = f"127.0.0.1:{port}"
    common = ["--num-cpus", "1", "--block", "--disable-usage-stats"]
    logs = open(tmp / "ray-nodes.log", "w")
    head = subprocess.Popen(
        [
            ray_cli,
            "start",
            "--head",
            "--port",
            str(port),
            "--include-dashboard=false",
            "--node-ip-address",
            "127.0.0.1",
            *common,
        ],
        stdout=logs,
        stderr=subprocess.STDOUT,
    )
    procs = [head]
    wait_for_port(port, head)
    procs.append(
        subprocess.Popen(
            [ray_cli, "start", "--address", address, "--node-ip-address", "127.0.0.1", *common],
            stdout=logs,
            stderr=subprocess.STDOUT,
        )
    )
    return procs, address


def wait_for_port(port: int, proc: subprocess.Popen, timeout_s: float = 120) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"ray start exited with {proc.returncode}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.5)
    raise RuntimeError(f"the Ray head did not listen on port {port} within {timeout_s} s")


def wait_for_nodes(n: int, timeout_s: float = 120) -> None:
    ray = engine.import_ray()
    deadline = time.monotonic() + timeout_s
    while sum(node["Alive"] for node in ray.nodes()) < n:
        if time.monotonic() > deadline:
            raise RuntimeError(f"fewer than {n} Ray nodes joined within {timeout_s} s")
        time.sleep(0.5)


def stop(procs: list[subprocess.Popen], address: str) -> None:
    for p in reversed(
        procs
    ):  # `ray start --block` stops the node's processes when it is terminated
        p.terminate()
    for p in procs:
        try:
            p.wait(timeout=60)
        except subprocess.TimeoutExpired:
            p.kill()
    # `ray start --head` records its address for `ray.init()` to find; `ray stop` would remove
    # the record, terminating the head does not: remove it when it is this run's
    current = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"
    if current.is_file() and current.read_text().strip().endswith(":" + address.rsplit(":", 1)[1]):
        current.unlink()


def main() -> None:
    ap = harness.parser(__doc__, quick="2 trials per scenario of 8 frames (a smoke run)")
    ap.add_argument("--trials", type=int, help="trials per scenario (default 2 quick, 8 full)")
    ap.add_argument(
        "--frames", type=int, help="frames per trial (default 8 quick, the generator's full)"
    )
    args = ap.parse_args()
    base = GenerateConfig(out=Path("unused"), progress=False)
    cfg = replace(
        base,
        trials=args.trials or (2 if args.quick else 8),
        frames=args.frames or (8 if args.quick else base.frames),
    )
    ray = engine.import_ray()
    tmp = Path(tempfile.mkdtemp(prefix="mmcd-bench-scale-"))
    rows, startup = [], {}
    load_start = os.getloadavg()[0]
    try:
        # imports and first-use caches of this process, so the first timed run does not pay them
        generate_run(
            replace(
                cfg, out=tmp / "warm-up", trials=1, frames=2, scenarios=cfg.scenarios[:1], workers=1
            )
        )
        for workers in (1, 2):
            rows.append(one_run(f"local-{workers}", "local", workers, None, cfg, tmp))
        for workers in (1, 2):
            startup[f"ray-{workers}"] = round(ray_session(workers, None), 2)
            try:
                rows.append(one_run(f"ray-{workers}", "ray", workers, None, cfg, tmp))
            finally:
                ray.shutdown()
        procs, address = start_two_nodes(tmp)
        try:
            startup["ray-2-nodes"] = round(ray_session(2, address), 2)
            wait_for_nodes(2)
            rows.append(one_run("ray-2-nodes", "ray", 2, address, cfg, tmp))
        finally:
            ray.shutdown()
            stop(procs, address)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    report(rows, startup, cfg, args.quick, load_start)


def report(
    rows: list[dict], startup: dict, cfg: GenerateConfig, quick: bool, load_start: float
) -> None:
    base_gen, base_ing = rows[0]["generate_trials_per_s"], rows[0]["ingest_trials_per_s"]
    print(
        f"{len(cfg.scenarios)} scenarios × {cfg.trials} trials × {cfg.frames} frames, camera "
        f"{cfg.camera.width}x{cfg.camera.height}, LiDAR {cfg.lidar.channels}x{cfg.lidar.azimuths}, "
        f"{os.cpu_count()} CPUs"
    )
    print(
        f"{'run':<12} {'gen trials/s':>12} {'speed-up':>8} {'ingest trials/s':>15} {'speed-up':>8} "
        f"{'overhead ms/task':>16} {'start-up s':>10}"
    )
    for r in rows:
        r["generate_speedup"] = round(r["generate_trials_per_s"] / base_gen, 2)
        r["ingest_speedup"] = round(r["ingest_trials_per_s"] / base_ing, 2)
        print(
            f"{r['run']:<12} {r['generate_trials_per_s']:12.3f} {r['generate_speedup']:8.2f} "
            f"{r['ingest_trials_per_s']:15.3f} {r['ingest_speedup']:8.2f} "
            f"{r['overhead_ms_per_task']:16.2f} "
            f"{startup.get(r['run'], 0.0):10.1f}"
        )
    same = len({(r["trials_digest"], r["shards_digest"]) for r in rows}) == 1
    print(f"same bytes on every run: {same}")
    cost_s = 1 / base_gen  # one worker's seconds per trial, overhead included
    result = {
        "bench": "scale",
        "quick": quick,
        "trials": rows[0]["trials"],
        "frames_per_trial": cfg.frames,
        "runs": rows,
        "ray_startup_s": startup,
        "same_bytes": same,
        "generate_s_per_trial_1_worker": round(cost_s, 3),
        "cpus": os.cpu_count(),
        "load_avg_1min_start": round(load_start, 2),
        "load_avg_1min_end": round(os.getloadavg()[0], 2),
    }
    harness.finish(result)
    if not same:
        sys.exit("the engines wrote different bytes")


if __name__ == "__main__":
    main()
