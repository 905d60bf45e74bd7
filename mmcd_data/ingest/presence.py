"""Which modality each agent of a recording lacks, and `ingest --require`.

A recording may lack a modality for an agent (a COOPERNAUT episode without `<ego>_RGB`, an MCAP
trial without `/ego/lidar`): the trial is kept, and the absence is said — one quarantine entry per
(agent, modality) with `severity: note` and the dataset card's count — so a Case A/B run is not the
first to find out. With `--require`, an absence that the user named refuses the trial.

Requirement tokens: `rgb` or `lidar` (the ego), `AGENT.MODALITY` (`cav1.lidar`), or
`all.MODALITY` (every agent the recording has).
"""

from __future__ import annotations

from mmcd_data import schema
from mmcd_data.errors import DataError, UserError
from mmcd_data.trial import Recording

ALL_AGENTS = "all"


def parse_require(text: str | tuple[str, ...] | None) -> tuple[str, ...]:
    """'rgb,lidar' → ('ego.lidar', 'ego.rgb'): normalised, sorted, checked (UserError)."""
    tokens = text.split(",") if isinstance(text, str) else list(text or ())
    out = set()
    for token in (t.strip() for t in tokens if t.strip()):
        agent, _, modality = token.rpartition(".")
        agent = agent or schema.EGO
        if modality not in schema.MODALITIES or not (agent == ALL_AGENTS or schema.is_agent(agent)):
            raise UserError(
                f"--require {token!r}: expected rgb, lidar, AGENT.rgb|lidar or all.rgb|lidar"
            )
        out.add(f"{agent}.{modality}")
    return tuple(sorted(out))


def absent_modalities(rec: Recording) -> list[tuple[str, str]]:
    """(agent, modality) for every agent of the recording without any message of that modality."""
    streams = {schema.MODALITY_RGB: rec.images, schema.MODALITY_LIDAR: rec.lidar}
    return [
        (agent, m) for agent in rec.agents for m in schema.MODALITIES if not streams[m].get(agent)
    ]


def check_required(rec: Recording, require: tuple[str, ...]) -> None:
    """DataError naming the first required (agent, modality) the recording lacks."""
    absent = absent_modalities(rec)
    for token in require:
        agent, _, modality = token.rpartition(".")
        missing = [a for a, m in absent if m == modality and (agent in (a, ALL_AGENTS))]
        if agent not in (ALL_AGENTS, *rec.agents):
            missing = [agent]
        if missing:
            raise DataError(
                rec.path, f"{missing[0]} has no {modality} messages, and --require names {token}"
            )


def absence_problem(agent: str, modality: str) -> str:
    return (
        f"{agent} {modality} absent: no {modality} messages for {agent} in this recording "
        "(trial kept)"
    )
