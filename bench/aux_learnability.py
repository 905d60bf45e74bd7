"""Do the auxiliary heads make an RGB-only signal learnable that the brake bit alone does not?

    python bench/aux_learnability.py [--patch 3] [--amplitude 40] [--epochs 6]
        [--mode presence|side]

A synthetic Case A set (2 scenarios, 4 train / 4 test trials of 16 frames, ego + cav1, 64 × 48
cameras with the intrinsics and mounts of tests/support/model_fixtures.py): the hazard is a car 20
m ahead of cav1 at a random lateral offset in [-10, 10] m, drawn into cav1's camera as a
`--patch`-pixel
square `--amplitude` brighter than the noise (0–89) at its projected centre, and recorded in
meta.json as `hazard_actor` with its visible pixels, so `mmcd_data.dataset.view_targets` derives the
`cell` and `state` targets from it. `--mode presence`: brake (40 % of frames) = the hazard is
there (drawn only then); `--mode side`: the hazard is drawn in every frame and brake = it is on
the left (offset > 0). Trains the tiny model of the suite (small trunk, view poses, balanced brake
weight) three times — no heads, `cell`, `cell` + `state` — and prints the test split's ADR / IR of
each. Results in BENCHMARKS.md ("RGB side: what each part buys").
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path

import cv2
import harness  # a sibling in bench/
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from support import model_fixtures as fx  # noqa: E402  (the suite's tiny model and camera)

from mmcd_data import schema  # noqa: E402
from mmcd_data.io.text_seed import CRC32, seed_from_text  # noqa: E402
from mmcd_model.evaluation import evaluate  # noqa: E402
from mmcd_model.training import train  # noqa: E402

W, H = 64, 48
CAMERA = {"width": W, "height": H, "fx": 32.0, "fy": 32.0, "cx": 32.0, "cy": 24.0}
POSES = {"ego": fx.pose(0.0), "cav1": fx.pose(5.0, 3.0)}
SCENARIOS = ("overtaking", "left_turn")


def _jpeg(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return buf.tobytes()


def sample(trial: str, scenario: str, frame: int, args) -> dict[str, bytes]:
    rng = np.random.default_rng(seed_from_text(trial, frame, digest=CRC32))
    lateral = rng.uniform(-10, 10)
    brake = int(lateral > 0) if args.mode == "side" else int(rng.random() < 0.4)
    shown = 1 if args.mode == "side" else brake
    witness = np.asarray(POSES["cav1"])
    hazard = fx.hazard_ground_truth(POSES, shown, ("cav1",), lateral)  # seen by cav1 when shown
    centre = np.asarray(hazard[schema.META_HAZARD_ACTOR]["center"])
    out, agents = {}, {}
    for agent in POSES:
        img = rng.integers(0, 90, (H, W, 3), dtype=np.uint8)
        if agent == "cav1" and shown:
            c = np.linalg.inv(witness @ np.asarray(fx.CAMERA_MOUNT)) @ np.append(centre, 1.0)
            u = int(CAMERA["cx"] + CAMERA["fx"] * c[0] / c[2])
            v = int(CAMERA["cy"] + CAMERA["fy"] * c[1] / c[2])
            half = args.patch // 2
            img[
                max(v - half, 0) : v - half + args.patch, max(u - half, 0) : u - half + args.patch
            ] += args.amplitude
        out[schema.member(schema.MEMBER_RGB, agent)] = _jpeg(img)
        agents[agent] = {
            schema.META_POSE: POSES[agent],
            schema.META_LIDAR_MOUNT: fx.lidar_mount(),
            schema.META_SPEED: 5.0,
            schema.META_DISTANCE: 5.0,
            schema.META_CAMERA: CAMERA,
            schema.META_CAMERA_MOUNT: fx.CAMERA_MOUNT,
        }
    meta = {
        schema.META_SCENARIO: scenario,
        schema.META_TRIAL_ID: trial,
        schema.META_FRAME: frame,
        schema.META_T_NS: frame * 100_000_000,
        schema.META_BRAKE_RAW: float(brake),
        schema.META_AGENTS: agents,
        **hazard,
    }
    out[schema.MEMBER_META] = json.dumps(meta, sort_keys=True).encode()
    out[schema.MEMBER_BRAKE] = str(brake).encode()
    return {f"{schema.sample_key(trial, frame)}.{n}": d for n, d in sorted(out.items())}


def write_case(root: Path, args, trials: int = 4, frames: int = 16, per_shard: int = 16) -> Path:
    folder = root / "cases" / "A"
    for split in schema.SPLITS:
        members = [
            sample(schema.trial_id(sc, t if split == "train" else t + trials), sc, f, args)
            for sc in SCENARIOS
            for t in range(trials)
            for f in range(frames)
        ]
        for i in range(0, len(members), per_shard):
            fx.write_tar(
                folder / split / f"part-{i // per_shard:05d}.tar",
                {k: v for m in members[i : i + per_shard] for k, v in m.items()},
            )
    (folder / schema.RESOLVED_CONFIG).write_text(json.dumps({"case": "A", "solo": False}))
    return folder


def main() -> None:
    ap = harness.parser(__doc__)
    ap.add_argument("--patch", type=int, default=3, help="side of the hazard's square in pixels")
    ap.add_argument("--amplitude", type=int, default=40, help="how much brighter than the noise")
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--mode", choices=("presence", "side"), default="presence")
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="aux-learnability-"))
    try:
        case = write_case(root, args)
        preset = fx.tiny_preset(
            root / "tiny.toml",
            epochs=args.epochs,
            batch_size=8,
            brake_weight="balanced",
            model={"image_size": W, "image_height": H, "view_pose": True},
        )
        rows = []
        for name, aux in (
            ("brake bit only", {}),
            ("+ cell", {"cell": 1.0}),
            ("+ cell + state", {"cell": 1.0, "state": 1.0}),
        ):
            out = root / f"run-{len(aux)}"
            train.run(train.fit_config(str(case), str(out), str(preset), aux=aux))
            m = evaluate.run(
                evaluate.EvalConfig(
                    ckpt=str(out / "best.pt"),
                    data=str(case / "test"),
                    out=str(out / "metrics.json"),
                )
            )["overall"]
            rows.append({"heads": name, "adr": m["adr"], "ir": m["ir"]})
        print(f"\n{'heads':<16} {'ADR':>6} {'IR':>6}   ({vars(args)})")
        for r in rows:
            print(f"{r['heads']:<16} {r['adr']:6.3f} {r['ir']:6.3f}")
        harness.finish({"bench": "aux_learnability", **vars(args), "rows": rows})
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
