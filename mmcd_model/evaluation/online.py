"""A trained model as a closed-loop policy (docs/model.md §13): `load_model_policy(ckpt)` gives a
`mmcd_data.sim.policies.Policy` that brakes when the checkpoint's model says so.

What the model is given of a live frame is the batch eval would give it for a recording of that
frame, made by the code that makes the recorded ones, step for step:

1. the frame as a trial of one frame (`Observation.live_trial`: every present agent's view at
   the frame's recorded time, with the trial's camera intrinsics, mounts, rate and range);
2. its sample as ingest makes it (`mmcd_data.ingest.canonical.frame_sample`, ingest's own call):
read
   back as the canonical MCAP holds it, synchronised with ingest's default settings (`SYNC`:
   communication range, LiDAR budget), encoded with `meta.json`'s ego-frame poses and mounts;
3. the mask of the checkpoint's case on its test split, as `mmcd-data split` writes the case
   folder (`cases.mask_sample`);
4. the members the model reads, by the loader's own tar filter (`SampleSpec.keeps_member`), and
   the loader's decoder with its input stage (`loader.decode_sample`: JPEG decode and resize, the
   LiDAR ROI, voxel grid and point sampling seeded by the sample key), batched by `collate`.

The model then runs in eval mode under `torch.no_grad`, and brakes where σ(logit) ≥ 0.5, eval's
threshold (`metrics.predictions`). A frame's sample reads no other frame
(mmcd_data/ingest/canonical.py
says where a recorded one could), so a live frame's batch equals the loader's for the same frame
of the recorded trial, label aside: a live frame has none (`drive.UNDECIDED`), and its
`meta.json` has no action, hazard or actors, which no model reads
(tests/model/evaluation/test_online.py).

`LidarFailure` removes LiDARs as `mmcd-model stress` does (`perturb.lidar_failure`, which clears
their presence masks at the ego's receiver), for the ego's, the collaborators' or every agent's,
from a given time on or with a per-frame probability drawn from (seed, sample key). A `fallback`
checkpoint takes over from the first frame the ego's LiDAR is missing, for the rest of the
episode (stress's switching rule, made permanent).

STG (`STGPolicy`) reads what its detector works from in a recording: every agent's depth image
(an episode rendered with depth: `mmcd-model drive --depth`) and the frame's ground-truth boxes,
which the loop gives as a recording lists them (`Observation.actors`); without the ego's depth
its first frame is refused in one line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch

from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_data.ingest.canonical import frame_sample
from mmcd_data.recording.sync import SyncConfig
from mmcd_data.sim.drive import Observation
from mmcd_data.sim.policies import Policy
from mmcd_data.split import cases
from mmcd_model.data import loader
from mmcd_model.data.batch import model_view, to_device
from mmcd_model.evaluation import perturb
from mmcd_model.evaluation.evaluate import EvalConfig
from mmcd_model.evaluation.metrics import predictions
from mmcd_model.families import stg
from mmcd_model.nets import checkpoint as ck
from mmcd_model.nets.batch_keys import LIDAR_MASK
from mmcd_model.nets.config import ModelConfig, modalities_of
from mmcd_model.training import distributed

SYNC = SyncConfig()  # ingest's defaults (`IngestConfig.sync()` of a default ingest)
LIVE = "closed loop"  # where a live sample comes from, in error messages
THRESHOLD = EvalConfig.threshold  # eval's: brake where σ(logit) ≥ 0.5
FAILED_AGENTS = ("ego", "collaborators", "all")


@dataclass(frozen=True)
class LidarFailure:
    """Which LiDARs are missing: those of `agents` ("ego", "collaborators" or "all"), at every
    frame from the first at or after `from_s` (None: from the start), each with probability
    `probability` per frame (None: always), drawn from (`seed`, the frame's sample key)."""

    agents: str
    from_s: float | None = None
    probability: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if self.agents not in FAILED_AGENTS:
            raise UserError(
                f"LiDAR failure of {self.agents!r}: expected one of {', '.join(FAILED_AGENTS)}"
            )
        if self.from_s is not None and not (math.isfinite(self.from_s) and self.from_s >= 0):
            raise UserError(f"LiDAR failure from {self.from_s} s: must be a time ≥ 0")
        if self.probability is not None and not 0.0 <= self.probability <= 1.0:
            raise UserError(f"LiDAR failure probability {self.probability}: must be in [0, 1]")

    def describe(self) -> str:
        parts = [self.agents]
        if self.from_s is not None:
            parts.append(f"from {self.from_s:g} s")
        if self.probability is not None:
            parts.append(f"p {self.probability:g} seed {self.seed}")
        return "lidar-failure(" + " ".join(parts) + ")"

    def active(self, frame: int, rate_hz: float) -> bool:
        """Whether frame `frame` is at or after `from_s` (rounded as an episode's time limit)."""
        return self.from_s is None or frame >= math.ceil(round(self.from_s * rate_hz, 6))

    def apply(self, batch: dict) -> dict:
        """`batch` (one frame) with the chosen LiDARs missing: `perturb.lidar_failure`'s draws,
        kept for the slots of `agents` only (slot 0 is the ego)."""
        if LIDAR_MASK not in batch:
            return batch  # a model without LiDAR has none to lose
        p = 1.0 if self.probability is None else self.probability
        _, failed = perturb.lidar_failure(p, {}, batch, self.seed)
        mask = batch[LIDAR_MASK]
        chosen = torch.ones(mask.shape[1], dtype=torch.bool)
        if self.agents == "ego":
            chosen[1:] = False
        elif self.agents == "collaborators":
            chosen[0] = False
        return {**batch, LIDAR_MASK: torch.where(chosen.to(mask.device), failed[LIDAR_MASK], mask)}


@dataclass(frozen=True)
class OnlineModel:
    """An MMCD or AML checkpoint as the loop runs it: the model in eval mode on its device, its
    case (whose test mask a live sample gets) and the sample its loader decodes."""

    path: Path
    model: torch.nn.Module
    mcfg: ModelConfig
    case: schema.Case
    spec: loader.SampleSpec
    device: torch.device

    def batch(self, sample: dict) -> dict:
        return case_batch(sample, self.case, self.spec)

    def logit(self, batch: dict, failure: LidarFailure | None = None) -> torch.Tensor:
        """The brake logit (1,) of one frame's batch; with `failure`, of the batch with those
        LiDARs removed at the receiver, as stress does: every vehicle encodes its own sensors, and
        the ego decides on the messages that are left."""
        with torch.no_grad():
            view = to_device(model_view(batch, self.mcfg), self.device)
            if failure is None:
                return self.model(view).float().cpu()
            messages = self.model.encode(view)
            return self.model.decide(messages, failure.apply(view)).float().cpu()


def case_batch(sample: dict, case: schema.Case, spec: loader.SampleSpec) -> dict:
    """A dataset sample (`canonical.frame_sample`) → the batch of one the loader gives for it from
    `case`'s test shards: the case mask, the loader's member filter, its decoder, `collate`."""
    masked = cases.mask_sample(sample, case, schema.SPLITS[1])
    key = masked["__key__"]
    raw = {
        name: data
        for name, data in masked.items()
        if name.startswith("__") or spec.keeps_member(f"{key}.{name}")
    }
    return loader.collate([loader.decode_sample({**raw, "__url__": LIVE}, spec)])


def live_sample(obs: Observation, sync: SyncConfig = SYNC) -> dict:
    """The dataset sample a recording of the frame `obs` shows would be (label aside).

    The last one made is kept for the same observation object: the model policies of a lockstep
    run (`mmcd_data.sim.episode.run_episodes`) decide on one observation of each shared frame,
    and its sample is theirs alike. A sample's members are bytes, and `case_batch` copies what it
    keeps, so no policy changes another's."""
    if obs.agents is None or obs.trial is None:
        raise UserError(f"frame {obs.frame}: a model policy needs the sensors' views")
    seen, made_with, sample = _LAST_SAMPLE.get("entry", (None, None, None))
    if seen is not obs or made_with != sync:
        sample = frame_sample(obs.live_trial(), LIVE, sync)
        _LAST_SAMPLE["entry"] = (obs, sync, sample)  # holds obs, so its id is never reused
    return sample


_LAST_SAMPLE: dict[str, tuple] = {}


def load_online_model(ckpt: Path, device: str = "cpu") -> OnlineModel:
    """An MMCD or AML checkpoint, rebuilt as eval rebuilds it; its case from its config."""
    ckpt = Path(ckpt)
    model, saved = ck.load_checkpoint(ckpt)
    mcfg = ck.model_config_of(saved, ckpt)
    case = checkpoint_case(saved, ckpt)
    wanted = case.modalities(schema.SPLITS[1])
    if modalities_of(mcfg) != wanted or mcfg.collaborative == case.solo:
        raise UserError(
            f"{ckpt}: the model reads {'+'.join(sorted(modalities_of(mcfg)))}"
            f"{'' if mcfg.collaborative else ' (solo)'}, but case {case.folder}'s test split "
            f"holds {'+'.join(sorted(wanted))}"
        )
    where = distributed.pick_device(device)
    model.to(where).eval()
    return OnlineModel(ckpt, model, mcfg, case, loader.spec_for(mcfg), where)


def checkpoint_case(saved: dict, path: Path) -> schema.Case:
    name = saved["config"].get("case") if isinstance(saved["config"], dict) else None
    if not isinstance(name, str):
        raise UserError(f"{path}: the checkpoint names no case (its config has no 'case')")
    try:
        return schema.case(name)
    except UserError as e:
        raise UserError(f"{path}: {e}") from None


class ModelPolicy:
    """`primary` decides every frame, on the live frame's batch (with `failure`'s LiDARs removed);
    with a `fallback`, from the first frame the primary's ego LiDAR is missing on, the fallback
    does, on its own batch of the same frame (the failure applied there too) until `reset`.
    Decisions depend only on the frames (the failure's draws on (seed, sample key)), so the same
    episode gives the same decisions."""

    needs_sensors = True

    def __init__(
        self,
        primary: OnlineModel,
        failure: LidarFailure | None = None,
        fallback: OnlineModel | None = None,
    ):
        self.primary, self.failure, self.fallback = primary, failure, fallback
        self.name = f"model:{primary.path}"
        if failure is not None:
            self.name += f"+{failure.describe()}"
        if fallback is not None:
            self.name += f"+fallback:{fallback.path}"
        self.reset()

    def reset(self) -> None:
        self.switched_at: int | None = None  # the frame the fallback took over
        self.logits: list[float] = []  # per decided frame, the deciding model's logit

    def decide(self, obs: Observation) -> bool:
        sample = live_sample(obs)
        failure = self.failure
        if failure is not None and not failure.active(obs.frame, obs.trial.info.rate_hz):
            failure = None
        member = self.primary if self.switched_at is None else self.fallback
        batch = member.batch(sample)
        if member is self.primary and self.fallback is not None and failure is not None:
            if not bool(failure.apply(batch)[LIDAR_MASK][0, 0]):  # the ego's LiDAR is gone
                self.switched_at, member = obs.frame, self.fallback
                batch = member.batch(sample)
        logit = member.logit(batch, failure)
        self.logits.append(float(logit[0]))
        return bool(predictions(logit, THRESHOLD)[0])


class STGPolicy:
    """An STG checkpoint in the loop: per frame, every agent's detections from its depth image
    and the frame's ground-truth boxes (`Observation.actors`, what a recording lists), its graph
    over the window of its own past detections, the collaborators' graphs serialized and read
    back, merged in the ego frame, and the brake where σ(logit) ≥ 0.5. The sample is the live
    one (`live_sample`) masked by the checkpoint's case (A, or A-solo) as its test split is, and
    the graph is made by the calls `load_graph_set` makes for a recorded frame
    (`stg.view_detections`, `stg.sample_graph`). An episode without the ego's depth is refused
    on its first frame, in one line."""

    needs_sensors = True

    def __init__(self, path: Path):
        saved = ck.read_checkpoint(path)
        self.path, self.name = path, f"stg:{path}"
        self.cfg = stg.saved_config(saved["model_config"], path)
        self.case = checkpoint_case(saved, path)
        stg.check_case(self.case)
        self.model = stg.build_stg(self.cfg)
        ck.load_weights(self.model, saved["model"], path)
        self.model.eval()
        self.reset()

    def reset(self) -> None:
        self.detections: dict[tuple[str, int], dict] = {}
        self.metas: dict[tuple[str, int], dict] = {}
        self.items: list = []  # per decided frame, the graph the model read
        self.logits: list[float] = []

    def decide(self, obs: Observation) -> bool:
        ego = (obs.agents or {}).get(schema.EGO)
        if ego is None or ego.depth_mm is None:
            raise UserError(
                f"{self.path}: STG cannot drive in the loop without the ego's depth "
                f"({schema.member(schema.MEMBER_DEPTH, schema.EGO)}): drive with "
                "`mmcd-model drive --depth`"
            )
        sample = cases.mask_sample(live_sample(obs), self.case, schema.SPLITS[1])
        meta, depth, where = stg.sample_view(sample, f"{LIVE}:{sample['__key__']}")
        at = (meta[schema.META_TRIAL_ID], int(meta[schema.META_FRAME]))
        actors = list(obs.actors or ())
        self.detections[at] = stg.view_detections(meta, depth, actors, where, self.cfg)
        self.metas[at] = meta
        for old in [k for k in self.detections if k[1] < at[1] - self.cfg.graph.window]:
            del self.detections[old], self.metas[old]  # behind the window: never read again
        rate = stg.frame_rate(meta, self.metas.get((at[0], at[1] - 1)))
        item = stg.sample_graph(self.detections, *at, meta, rate, self.cfg)
        with torch.no_grad():
            logit = self.model(stg.collate([item])).float()
        self.items.append(item)
        self.logits.append(float(logit[0]))
        return bool(predictions(logit, THRESHOLD)[0])


def load_model_policy(
    ckpt: Path,
    *,
    device: str = "cpu",
    lidar_failure: LidarFailure | None = None,
    fallback: Path | None = None,
) -> Policy:
    """The policy of a checkpoint of any family `eval` reads (MMCD of every case, AML, STG:
    `STGPolicy`), with `lidar_failure`'s LiDARs removed and, with a
    `fallback` checkpoint, that model from the first frame the ego's LiDAR is missing on."""
    ckpt = Path(ckpt)
    if ck.family_of(ck.read_checkpoint(ckpt)) == stg.FAMILY:
        if fallback is not None:
            raise UserError(f"{ckpt}: an STG model has no LiDAR to fail over from")
        return STGPolicy(ckpt)  # no LiDAR: a LiDAR failure leaves it as it is
    primary = load_online_model(ckpt, device)
    if fallback is None:
        return ModelPolicy(primary, lidar_failure)
    if lidar_failure is None:
        raise UserError(
            f"{fallback}: a fallback takes over when the ego's LiDAR fails; give a LiDAR failure"
        )
    if not primary.mcfg.use_lidar:
        raise UserError(
            f"{ckpt}: a fallback needs a LiDAR model first (it takes over when the ego's LiDAR "
            "fails); this one uses RGB only"
        )
    if lidar_failure.agents == "collaborators":
        raise UserError(
            f"{fallback}: a fallback takes over when the ego's LiDAR fails, which a failure of "
            "the collaborators' LiDARs never makes it do"
        )
    if ck.family_of(ck.read_checkpoint(Path(fallback))) == stg.FAMILY:
        raise UserError(
            f"{fallback}: STG cannot be the fallback: the fallback decides on an MMCD or AML "
            "model's batch of the frame; give an RGB model (the KD student)"
        )
    return ModelPolicy(primary, lidar_failure, load_online_model(Path(fallback), device))
