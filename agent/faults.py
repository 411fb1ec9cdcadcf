"""Injected network faults, decided per message at a sender's transport boundary.

A fault plan (the run file's ``[faults]`` section) says, for every directed
link, what happens to each message put on it:

- independent loss with probability ``loss``;
- bursty loss (Gilbert and Elliott): a two-state Markov chain per link, moving
  good -> bad with ``p_good_to_bad`` and bad -> good with ``p_bad_to_good`` at
  every message, losing with ``loss_good`` or ``loss_bad``;
- a fixed ``delay`` plus uniform ``jitter`` (seconds of wall time);
- duplication with probability ``duplicate`` (the copy leaves ``jitter`` or
  1 ms later);
- reordering: with probability ``reorder`` a message is held back an extra
  ``reorder_delay`` seconds, so later ones overtake it;
- partitions: the listed edges carry nothing from ``start`` to ``end`` (sim time).

Links: ``edges`` (agent to agent, with per-edge overrides), ``fixes`` (world to
agent) and ``commands`` (agent to world). All randomness comes from one seed,
split per link, so a plan injects the same faults in every run.

A decision is a list of delays, one per copy to send: ``[]`` drops the message.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from agent.errors import ConfigError


@dataclass(frozen=True)
class LinkFaults:
    """What happens on one directed link (all probabilities in [0, 1], times in s)."""

    loss: float = 0.0
    p_good_to_bad: float = 0.0
    p_bad_to_good: float = 1.0
    loss_good: float = 0.0
    loss_bad: float = 0.0
    delay: float = 0.0
    jitter: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_delay: float = 0.02

    def __post_init__(self) -> None:
        for item in fields(self):
            value = getattr(self, item.name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(
                value
            ):
                raise ConfigError(f"faults: {item.name} must be a number, got {value!r}")
            if item.name in ("delay", "jitter", "reorder_delay"):
                if not 0 <= value <= 60:
                    raise ConfigError(f"faults: {item.name} must be in [0, 60] s, got {value}")
            elif not 0 <= value <= 1:
                raise ConfigError(f"faults: {item.name} must be a probability, got {value}")

    @property
    def bursty(self) -> bool:
        return self.p_good_to_bad > 0

    @property
    def active(self) -> bool:
        return self != _NO_FAULTS  # asked for every message sent: compare, do not build


_NO_FAULTS = LinkFaults()


@dataclass(frozen=True)
class Partition:
    """Edges cut from ``start`` to ``end`` seconds of simulated time."""

    start: float
    end: float
    edges: frozenset[tuple[int, int]]


@dataclass(frozen=True)
class Crash:
    """Agent ``agent`` killed at ``at`` and started again at ``restart`` (sim time).

    The launcher (``flowswarm demo``) carries these out when the world's truth
    stream reaches each time; a launcher short of CPU may act a little later,
    and it reports the simulated time it acted at.
    """

    agent: int
    at: float
    restart: float | None


@dataclass(frozen=True)
class FaultPlan:
    seed: int = 0
    edges: LinkFaults = field(default_factory=LinkFaults)
    per_edge: dict[tuple[int, int], LinkFaults] = field(default_factory=dict)
    fixes: LinkFaults = field(default_factory=LinkFaults)
    commands: LinkFaults = field(default_factory=LinkFaults)
    partitions: tuple[Partition, ...] = ()
    crashes: tuple[Crash, ...] = ()

    def edge_faults(self, source: int, destination: int) -> LinkFaults:
        return self.per_edge.get((source, destination), self.edges)

    def cut(self, source: int, destination: int, sim_time: float) -> bool:
        return any(
            p.start <= sim_time < p.end and (source, destination) in p.edges
            for p in self.partitions
        )

    @property
    def active(self) -> bool:
        return bool(
            self.edges.active or self.per_edge or self.fixes.active or self.commands.active
            or self.partitions or self.crashes
        )


_LINK_KEYS = {item.name for item in fields(LinkFaults)}
_SECTION_KEYS = _LINK_KEYS | {"seed", "fixes", "commands", "edges", "partitions", "crashes"}


def _link(values: dict, where: str, base: LinkFaults | None = None) -> LinkFaults:
    unknown = set(values) - _LINK_KEYS
    if unknown:
        raise ConfigError(
            f"{where}: unknown keys {sorted(unknown)}; accepted: {sorted(_LINK_KEYS)}"
        )
    merged = {} if base is None else {k: getattr(base, k) for k in _LINK_KEYS}
    merged.update(values)
    return LinkFaults(**{k: float(v) if isinstance(v, int) and not isinstance(v, bool) else v
                         for k, v in merged.items()})


def _edge_pair(value: Any, agents: int, where: str) -> tuple[int, int]:
    if (
        not isinstance(value, list | tuple) or len(value) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)
        or not all(0 <= v < agents for v in value)
    ):
        raise ConfigError(f"{where}: an edge is [src, dst] with agents in [0, {agents - 1}]")
    return int(value[0]), int(value[1])


def plan_from_section(section: dict, agents: int, edges: list[tuple[int, int]]) -> FaultPlan:
    """Build and check a :class:`FaultPlan` from the run file's ``[faults]`` section.

    ``edges`` are the graph's directed edges; partitions may name
    ``"all"`` or a list of ``[src, dst]`` pairs, or ``{"split": [agents...]}``
    to cut every edge between that set and the rest.
    """
    unknown = set(section) - _SECTION_KEYS
    if unknown:
        raise ConfigError(
            f"[faults]: unknown keys {sorted(unknown)}; accepted: {sorted(_SECTION_KEYS)}"
        )
    seed = section.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ConfigError(f"faults.seed must be an integer, got {seed!r}")
    default = _link({k: v for k, v in section.items() if k in _LINK_KEYS}, "[faults]")
    per_edge: dict[tuple[int, int], LinkFaults] = {}
    for item in section.get("edges", []):
        if not isinstance(item, dict) or "src" not in item or "dst" not in item:
            raise ConfigError("faults.edges items are tables with src, dst and link keys")
        pair = _edge_pair([item["src"], item["dst"]], agents, "faults.edges")
        if pair not in edges:
            raise ConfigError(f"faults.edges: {list(pair)} is not an edge of the topology")
        rest = {k: v for k, v in item.items() if k not in ("src", "dst")}
        per_edge[pair] = _link(rest, f"faults.edges {list(pair)}", default)
    partitions = []
    for item in section.get("partitions", []):
        if not isinstance(item, dict) or not {"start", "end"} <= set(item):
            raise ConfigError("faults.partitions items need start and end (sim seconds)")
        extra = set(item) - {"start", "end", "edges", "split"}
        if extra:
            raise ConfigError(f"faults.partitions: unknown keys {sorted(extra)}")
        start, end = float(item["start"]), float(item["end"])
        if not 0 <= start < end:
            raise ConfigError(f"faults.partitions: need 0 <= start < end, got {start}, {end}")
        if "split" in item:
            group = {int(a) for a in item["split"]}
            cut = frozenset(e for e in edges if (e[0] in group) != (e[1] in group))
        elif item.get("edges", "all") == "all":
            cut = frozenset(edges)
        else:
            cut = frozenset(_edge_pair(e, agents, "faults.partitions") for e in item["edges"])
        partitions.append(Partition(start, end, cut))
    crashes = []
    for item in section.get("crashes", []):
        if not isinstance(item, dict) or not {"agent", "at"} <= set(item):
            raise ConfigError("faults.crashes items need agent and at (sim seconds)")
        agent = item["agent"]
        if not isinstance(agent, int) or not 0 <= agent < agents:
            raise ConfigError(f"faults.crashes: agent must be in [0, {agents - 1}]")
        restart = item.get("restart")
        if restart is not None and not float(restart) > float(item["at"]):
            raise ConfigError("faults.crashes: restart must come after at")
        crashes.append(Crash(agent, float(item["at"]), None if restart is None else float(restart)))
    return FaultPlan(
        seed=seed,
        edges=default,
        per_edge=per_edge,
        fixes=_link(section.get("fixes", {}), "faults.fixes"),
        commands=_link(section.get("commands", {}), "faults.commands"),
        partitions=tuple(partitions),
        crashes=tuple(crashes),
    )


class LinkState:
    """The random state of one directed link; :meth:`decide` for each message."""

    def __init__(self, faults: LinkFaults, seed: int, link_id: tuple[int, ...]) -> None:
        self.faults = faults
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, *link_id]))
        self.bad = False
        self.counts = {"injected_loss": 0, "injected_duplicate": 0, "injected_delay": 0,
                       "injected_reorder": 0}

    def decide(self, cut: bool = False) -> list[float]:
        """Delays (s) of the copies to send; ``[]`` when the message is lost."""
        faults = self.faults
        if cut:
            self.counts["injected_loss"] += 1
            return []
        if not faults.active:
            return [0.0]
        draw = self.rng.random(5)
        if faults.bursty:
            switch = faults.p_bad_to_good if self.bad else faults.p_good_to_bad
            if draw[0] < switch:
                self.bad = not self.bad
            loss = faults.loss_bad if self.bad else faults.loss_good
        else:
            loss = faults.loss
        if draw[1] < loss:
            self.counts["injected_loss"] += 1
            return []
        delay = faults.delay + faults.jitter * draw[2]
        if delay > 0:
            self.counts["injected_delay"] += 1
        if draw[3] < faults.reorder:
            delay += faults.reorder_delay
            self.counts["injected_reorder"] += 1
        copies = [delay]
        if draw[4] < faults.duplicate:
            copies.append(delay + max(faults.jitter, 0.001))
            self.counts["injected_duplicate"] += 1
        return copies
