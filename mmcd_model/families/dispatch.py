"""Model families: which model a run builds, how it is trained and evaluated, and what its PS
means, in one place (docs/model.md "Model families"). `FitConfig.family` (a preset's
`[train] family`, `mmcd-model fit --family`, a grid's `RunSpec.family`) names one:

family `mmcd`
    model: `model.build_model`: MMCD in the case's modalities
    training: `train.run` (BCE, or KD on case D)
    PS: a collaborator's message, measured by `eval`
family `aml`
    model: the student is Case A-solo's model (`build_model`), its teacher `aml.build_teacher`
    training: `aml.run`: rounds of reset, teacher, head copy, student
    PS: nothing is sent (one vehicle): the RGB feature it would share
family `stg`
    model: `stg.build_stg` (mmcd_model/families/stg.py), imported when asked for
    training: `stg_run.fit_stg` over `stg.fit_stg`, its own recipe
    PS: the serialized object graph a collaborator sends

An AML student is an MMCD model, so `evaluate.run` reads its checkpoint unchanged; STG brings its
own evaluation (`stg_run.evaluate_stg`, the same metrics.json keys). `mmcd-model eval` finds a
checkpoint's family in the FitConfig every fit saves with it (`checkpoint_family`). A family
whose module is absent from the checkout raises `FamilyUnavailable` (a `UserError`), which
`reproduce` reports as a "not run" row with the reason.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from mmcd_data.errors import UserError
from mmcd_model.evaluation import evaluate
from mmcd_model.families import aml
from mmcd_model.nets import checkpoint as ck
from mmcd_model.training import train


class FamilyUnavailable(UserError):
    """A family whose implementation is not in this checkout (or cannot be imported)."""


@dataclass(frozen=True)
class Family:
    name: str
    model: str  # what is built, in words (results.json, docs)
    ps: str  # what its PS column means
    fit: Callable[[train.FitConfig], dict]
    evaluate: Callable[[evaluate.EvalConfig], dict]


MMCD = Family(
    "mmcd",
    "MMCD (model.build_model) in the case's modalities",
    "the bytes of one collaborator's message, measured on a test frame; "
    "in a solo case the ego's own, which it would send",
    train.run,
    evaluate.run,
)
AML = Family(
    "aml",
    "AML student: Case A-solo's RGB model, trained in rounds with an RGB + LiDAR teacher",
    "nothing is sent (one vehicle): the bytes of the RGB feature it would send, as the paper's "
    "non-collaborative rows",
    aml.run,
    evaluate.run,
)
STG_PS = (
    "the mean bytes of the serialized object graph one collaborator sends, "
    "measured on the test split"
)


def family(name: str) -> Family:
    """The family of that name; the STG module is imported only here, when asked for."""
    if name == "mmcd":
        return MMCD
    if name == "aml":
        return AML
    if name == "stg":
        return _stg()
    raise UserError(f"no model family {name!r} (known: {', '.join(train.FAMILIES)})")


def _stg() -> Family:
    # Imported here only: STG's graph building pulls in modules the other families never need.
    try:
        from mmcd_model.families import stg_run
    except ImportError as e:
        raise FamilyUnavailable(
            f"the STG baseline (mmcd_model/families/stg.py) cannot be imported here ({e})"
        ) from None

    def fit_stg(cfg: train.FitConfig) -> dict:
        if reason := stg_run.missing_depth(
            cfg.data
        ):  # a set without depth: a "not run" row, not a failure
            raise FamilyUnavailable(reason)
        return stg_run.fit_stg(cfg)

    return Family(
        "stg",
        "STG: per-vehicle spatio-temporal object graphs and a heterogeneous graph network",
        STG_PS,
        fit_stg,
        stg_run.evaluate_stg,
    )


def fit(cfg: train.FitConfig) -> dict:
    """Train the run's family (`mmcd-model fit`, `reproduce`)."""
    return family(cfg.family).fit(cfg)


def evaluate_run(name: str, cfg: evaluate.EvalConfig) -> dict:
    """Evaluate a checkpoint of family `name` on a test split → metrics.json."""
    return family(name).evaluate(cfg)


def checkpoint_family(path: Path) -> str:
    """The family that trained a checkpoint: the `family` of the FitConfig its fit saved in
    config["fit"] (every family's fit does); a checkpoint from before families is an MMCD one."""
    name = ck.family_of(ck.read_checkpoint(path))
    if name not in train.FAMILIES:
        raise UserError(
            f"{path}: checkpoint of an unknown model family {name!r} "
            f"(known: {', '.join(train.FAMILIES)})"
        )
    return name


def evaluate_checkpoint(cfg: evaluate.EvalConfig) -> dict:
    """`mmcd-model eval`: a checkpoint of any family on a test split, by the family that trained
    it."""
    return evaluate_run(checkpoint_family(Path(cfg.ckpt)), cfg)
