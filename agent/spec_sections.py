"""The sections of a run description as typed mappings: ``spec.consensus.k_p`` is a float.

Each section is a read-only mapping of its schema's keys (:data:`agent.spec.SECTIONS`),
read as attributes or items. The classes below declare each key's type for a type
checker; at run time a key is looked up in the section's data, so what a class
declares and what the schema holds must agree, and a test checks that they do.
``[flow]`` and ``[topology]`` take more keys by their kind, and ``[faults]`` and
``[auth]`` are tables checked by their own modules: those are plain sections.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

__all__ = [
    "ConsensusSection", "DomainSection", "EngineSection", "EstimatorSection",
    "FormationSection", "OutputSection", "RunSection", "RuntimeSection", "Section",
    "WorldSection", "ZenohSection",
]


@dataclass(frozen=True)
class Section(Mapping[str, Any]):
    """One section of a :class:`RunSpec`: ``spec.consensus.k_p`` or ``spec.consensus["k_p"]``."""

    name: str
    data: Mapping[str, Any]

    def __getattr__(self, key: str) -> Any:
        if key.startswith("__") or key in ("name", "data"):  # copy and pickle probe these
            raise AttributeError(key)
        try:
            return self.data[key]
        except KeyError:
            raise AttributeError(f"[{self.name}] has no key {key!r}") from None

    def __getitem__(self, key: str) -> Any:
        return self.data[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.data)

    def __len__(self) -> int:
        return len(self.data)


S = TypeVar("S", bound=Section)

# The annotations below are for type checkers only: a class attribute without a value
# is not set, so every read still goes to Section.__getattr__ and the section's data.


class RunSection(Section):
    scenario: str
    agents: int
    duration: float
    dt: float
    seed: int


class DomainSection(Section):
    width: float
    height: float


class ConsensusSection(Section):
    method: str
    k_p: float
    k_i: float
    xi: float
    rounds: int | None


class EstimatorSection(Section):
    measurement: str
    prior_sd: float
    clip: float
    half_life: float


class FormationSection(Section):
    omega0: float
    gain: float
    law: str


class WorldSection(Section):
    sigma: float | list[float]
    flow_sigma: float | None
    start: str
    start_spread: float


class OutputSection(Section):
    metrics_every: int
    grid: int


class EngineSection(Section):
    kernel: str


class RuntimeSection(Section):
    run_id: str
    clock: str
    rate: float
    speed: float
    join_timeout: float
    step_timeout: float
    round_timeout: float
    world_timeout: float
    truth_every: int


class ZenohSection(Section):
    listen: list[str]
    connect: list[str]


#: the typed class of every section that has one (the others are plain :class:`Section`)
TYPED: dict[str, type[Section]] = {
    "run": RunSection, "domain": DomainSection, "consensus": ConsensusSection,
    "estimator": EstimatorSection, "formation": FormationSection, "world": WorldSection,
    "output": OutputSection, "engine": EngineSection, "runtime": RuntimeSection,
    "zenoh": ZenohSection,
}
