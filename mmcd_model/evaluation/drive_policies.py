"""`mmcd-model drive`'s policies, as a worker process builds them: a reference policy by name, or
a checkpoint's (`mmcd_model.evaluation.online.load_model_policy`, imported only when one is
built, so a run of reference policies loads no torch), each behind `policies.Latency` when the
run has a latency. A `PolicySpec` is picklable and hashable: a worker builds each once and keeps
it for the trials it runs (`drive.drive_trial`)."""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass
from pathlib import Path

from mmcd_data.io.digest import file_digest
from mmcd_data.sim.policies import Latency, Policy, reference_policy


@dataclass(frozen=True)
class PolicySpec:
    """One policy of a run, as a worker process builds it (`build`): picklable and hashable."""

    label: str  # its rows in the tables; unique within a run
    folder: str  # its recordings' folder under OUT/trials (the label, made a safe name)
    reference: str | None = None  # a name of REFERENCE_POLICIES
    ckpt: str | None = None
    latency_frames: int = 0
    device: str = "cpu"
    lidar_failure: tuple | None = None  # (agents, from_s, probability, seed)
    fallback: str | None = None

    def build(self) -> Policy:
        if self.reference is not None:
            policy = reference_policy(self.reference)
        else:
            from mmcd_model.evaluation.online import LidarFailure, load_model_policy

            failure = None
            if self.lidar_failure is not None:
                agents, from_s, probability, seed = self.lidar_failure
                failure = LidarFailure(
                    agents=agents, from_s=from_s, probability=probability, seed=seed
                )
            policy = load_model_policy(
                Path(self.ckpt),
                device=self.device,
                lidar_failure=failure,
                fallback=None if self.fallback is None else Path(self.fallback),
            )
        return Latency(policy, self.latency_frames) if self.latency_frames else policy

    def describe(self) -> dict:
        d = asdict(self)
        if d["lidar_failure"] is not None:
            agents, from_s, probability, seed = d["lidar_failure"]
            d["lidar_failure"] = {
                "agents": agents,
                "from_s": from_s,
                "probability": probability,
                "seed": seed,
            }
        if self.ckpt is None:
            del d["device"]  # a reference policy runs no network
        # a path names a file, not its weights: the digests say which weights drove
        for name in ("ckpt", "fallback"):
            if d[name] is not None:
                d[f"{name}_sha256"] = file_digest(d[name])[0]
        return d


def policy_specs(
    references: tuple[str, ...],
    ckpts: tuple[str, ...],
    *,
    latency_frames: int = 0,
    device: str = "cpu",
    lidar_failure: tuple | None = None,
    fallback: str | None = None,
) -> list[PolicySpec]:
    """The run's policies, reference policies first, each in the order given. A label is the
    name, or the checkpoint's path shortened to the last parts that tell it from the others
    (`runs/cpu/C/best.pt` beside `runs/cpu/D/best.pt` → `C/best.pt`; `drive.json` keeps the
    path as given) and its LiDAR failure and fallback (`failure_label`), `+latencyK` with a
    latency (as `Latency` names it)."""
    suffix = f"+latency{latency_frames}" if latency_frames else ""
    short = short_labels(ckpts)
    model_suffix = failure_label(lidar_failure, fallback) + suffix
    out, folders = [], set()
    for name in references + ckpts:
        label = short[name] + model_suffix if name in short else name + suffix
        folder = re.sub(r"[^A-Za-z0-9._+-]+", "_", label).strip("._") or "policy"
        while folder in folders:  # two checkpoints whose paths differ only in odd characters
            folder += "_"
        folders.add(folder)
        if name in references:
            out.append(PolicySpec(label, folder, reference=name, latency_frames=latency_frames))
        else:
            out.append(
                PolicySpec(
                    label,
                    folder,
                    ckpt=name,
                    latency_frames=latency_frames,
                    device=device,
                    lidar_failure=lidar_failure,
                    fallback=fallback,
                )
            )
    return out


def short_labels(paths: tuple[str, ...]) -> dict[str, str]:
    """Per path, its last parts, as few as tell it from the other paths, and at least the folder
    above the file (`best.pt` alone says nothing). A reference policy's name has no `/`, so no
    label of two parts or more is one."""
    parts = {p: Path(p).parts for p in paths}
    out = {}
    for p, mine in parts.items():
        out[p] = p
        for k in range(min(2, len(mine)), len(mine) + 1):
            if not any(q != p and other[-k:] == mine[-k:] for q, other in parts.items()):
                out[p] = "/".join(mine[-k:])
                break
    return out


def failure_label(lidar_failure: tuple | None, fallback: str | None) -> str:
    """What a model policy's rows add to its name for a LiDAR failure and a fallback, so runs of
    one checkpoint with and without them can share a table: `+lidar-off(all from 1 s)`,
    `+lidar-off(ego p 0.1)`, `+fallback(D/best.pt)`."""
    if lidar_failure is None:
        return ""
    agents, from_s, probability, _ = lidar_failure
    when = f" from {from_s:g} s" if from_s is not None else ""
    when += f" p {probability:g}" if probability is not None else ""
    out = f"+lidar-off({agents}{when})"
    if fallback is not None:
        out += f"+fallback({short_labels((fallback,))[fallback]})"
    return out
