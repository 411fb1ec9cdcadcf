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
agent) and ``commands`` (agent to world).

Every decision is a pure function of the fault seed, the link, the step and
the round (a counter-based hash, :func:`uniforms`), so the sender and the
receiver of a message can both evaluate it: in a lockstep run the receiver
never waits for a message that was dropped on purpose, and the in-process
engine drops exactly the same messages as the processes. The fault seed is
``faults.seed`` when given, else derived from the run seed, so a seed sweep
also sweeps the loss patterns.

Meaning under each clock:

- ``realtime``: a lost message is not sent; ``delay`` + ``jitter`` hold it back
  in wall time; a reordered one is held back ``reorder_delay`` more; a duplicate
  is sent twice.
- ``lockstep``: loss and duplication as above; a reordered message is sent
  after the sender's next message on that link, so it arrives one round late
  and its round goes on without it. Wall-clock delays have no lockstep meaning
  and are refused there (:meth:`FaultPlan.timed_faults`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agent.arrays import BoolArray, FloatArray, IntArray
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
    """Every injected fault of a run (the run file's ``[faults]``), checked."""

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
    def loses_consensus_messages(self) -> bool:
        """Whether a consensus message can miss its round (lost, cut off, reordered, or
        never sent by an agent whose fix was lost; a duplicate or a delay alone loses
        nothing in lockstep)."""
        links = [self.edges, *self.per_edge.values()]
        return bool(self.partitions) or self.fixes.active or any(
            link.loss > 0 or link.bursty or link.reorder > 0 for link in links)

    @property
    def edges_active(self) -> bool:
        """Whether any consensus message may be lost, late or duplicated."""
        return bool(self.edges.active or self.per_edge or self.partitions)

    @property
    def active(self) -> bool:
        return bool(self.edges_active or self.fixes.active or self.commands.active
                    or self.crashes)

    def timed_faults(self) -> list[str]:
        """The wall-clock faults asked for (delay, jitter), which lockstep refuses."""
        links = [self.edges, *self.per_edge.values(), self.fixes, self.commands]
        return sorted({name for link in links for name in ("delay", "jitter")
                       if getattr(link, name) > 0})


_LINK_KEYS = {item.name for item in fields(LinkFaults)}
_SECTION_KEYS = _LINK_KEYS | {"seed", "fixes", "commands", "edges", "partitions", "crashes"}


def _link(values: Mapping[str, Any], where: str, base: LinkFaults | None = None) -> LinkFaults:
    unknown = set(values) - _LINK_KEYS
    if unknown:
        raise ConfigError(
            f"{where}: unknown keys {sorted(unknown)}; accepted: {sorted(_LINK_KEYS)}"
        )
    merged: dict[str, Any] = {} if base is None else {k: getattr(base, k) for k in _LINK_KEYS}
    merged.update(values)
    return LinkFaults(**{k: float(v) if isinstance(v, int) and not isinstance(v, bool) else v
                         for k, v in merged.items()})


#: What the world's fixes and the agents' commands can lose (they are sent once a step
#: and never held back or doubled).
_LOSS_KEYS = ("loss", "p_good_to_bad", "p_bad_to_good", "loss_good", "loss_bad")


def _loss_only(values: dict[str, Any], where: str) -> LinkFaults:
    if not isinstance(values, dict):
        raise ConfigError(f"{where} must be a table like {{ loss = 0.05 }}, got {values!r}")
    other = sorted(set(values) - set(_LOSS_KEYS))
    if other:
        raise ConfigError(f"{where}: only loss is injected on this link ({', '.join(_LOSS_KEYS)}); "
                          f"{other} are for the consensus edges")
    return _link(values, where)


def _edge_pair(value: Any, agents: int, where: str) -> tuple[int, int]:
    if (
        not isinstance(value, list | tuple) or len(value) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)
        or not all(0 <= v < agents for v in value)
    ):
        raise ConfigError(f"{where}: an edge is [src, dst] with agents in [0, {agents - 1}]")
    return int(value[0]), int(value[1])


def fault_seed(run_seed: int) -> int:
    """The fault seed of a run that names none: its own stream of the run seed."""
    return int(np.random.SeedSequence([run_seed, 0xFA_0175]).generate_state(1)[0])


def plan_from_section(
    section: Mapping[str, Any], agents: int, edges: list[tuple[int, int]], run_seed: int = 0
) -> FaultPlan:
    """Build and check a :class:`FaultPlan` from the run file's ``[faults]`` section.

    ``edges`` are the graph's directed edges; partitions may name
    ``"all"`` or a list of ``[src, dst]`` pairs, or ``{"split": [agents...]}``
    to cut every edge between that set and the rest. ``faults.seed`` defaults
    to :func:`fault_seed` of ``run_seed``.
    """
    unknown = set(section) - _SECTION_KEYS
    if unknown:
        raise ConfigError(
            f"[faults]: unknown keys {sorted(unknown)}; accepted: {sorted(_SECTION_KEYS)}"
        )
    seed = section.get("seed", fault_seed(run_seed))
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
        fixes=_loss_only(section.get("fixes", {}), "faults.fixes"),
        commands=_loss_only(section.get("commands", {}), "faults.commands"),
        partitions=tuple(partitions),
        crashes=tuple(crashes),
    )


# -- deterministic decisions ------------------------------------------------------------

#: Streams of the fault hash, one per kind of link.
EDGE, COMMAND, FIX = 0, 1, 2
_MASK = np.uint64(0xFFFFFFFFFFFFFFFF)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1, _MIX2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
#: Draws per message: state switch, loss, jitter, reorder, duplicate.
DRAWS = 5


def _mix(z: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """The splitmix64 finalizer (Steele, Lea and Flood 2014), on uint64 arrays."""
    z = z + _GOLDEN
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


def uniforms(seed: int, stream: int, source: IntArray, destination: IntArray,
             step: int, rnd: int) -> FloatArray:
    """``DRAWS`` uniforms in [0, 1) for each link's message ``(step, rnd)``: shape (links, DRAWS).

    ``u = hash(seed, stream, src, dst, step, round, j) / 2^64`` with a chain of
    splitmix64 mixes: a pure function of its arguments, evaluated alike by a
    sender, a receiver and the engine.
    """
    with np.errstate(over="ignore"):
        h = _mix(np.full(np.shape(source), np.uint64(seed & 0xFFFFFFFFFFFFFFFF)))
        for part in (stream, source, destination, step, rnd):
            h = _mix(h ^ np.asarray(part, dtype=np.int64).astype(np.uint64))
        draws = _mix(h[..., None] ^ np.arange(DRAWS, dtype=np.uint64))
    return (draws >> np.uint64(11)).astype(np.float64) * (1.0 / 2**53)


@dataclass
class Decisions:
    """What happens to one message on each of a set of links.

    ``sent``: copies that leave (0 lost, 1, or 2 duplicated); ``delay``: seconds
    of wall time before the first copy (realtime); ``reordered``: held back
    behind the next message; ``on_time``: arrives within its round in lockstep
    (sent and not reordered).
    """

    sent: IntArray
    delay: FloatArray
    reordered: BoolArray

    @property
    def on_time(self) -> BoolArray:
        return (self.sent > 0) & ~self.reordered

    def copies(self, index: int, reorder_delay: float, clock: str) -> list[float]:
        """Delays (s) of the copies of link ``index`` for an :class:`agent.transport.Outbox`."""
        count = int(self.sent[index])
        if count == 0:
            return []
        delay = float(self.delay[index])
        if self.reordered[index] and clock == "realtime":
            delay += reorder_delay
        return [delay] + [delay + 0.001] * (count - 1)


class LinkSet:
    """The faults of a set of directed links, decided per message ``(step, round)``.

    Parameters
    ----------
    plan : FaultPlan
    stream : int
        :data:`EDGE`, :data:`COMMAND` or :data:`FIX`.
    links : sequence of (src, dst)
        For commands ``(agent, -1)``, for fixes ``(-1, agent)``.
    rounds : int
        Messages per step on each link (consensus rounds; 1 for fixes and commands);
        the bursty chain advances once per message, also over messages a sender
        skipped, so every evaluator agrees.
    dt : float
        Step length, for partitions given in simulated seconds.
    """

    def __init__(self, plan: FaultPlan, stream: int, links: list[tuple[int, int]],
                 rounds: int = 1, dt: float = 1.0) -> None:
        self.plan, self.stream, self.rounds, self.dt = plan, stream, max(1, rounds), dt
        self.source = np.array([s for s, _ in links], dtype=np.int64)
        self.destination = np.array([d for _, d in links], dtype=np.int64)
        faults = [self._faults_of(link) for link in links]
        self.faults = faults
        self.active = any(f.active for f in faults) or (
            stream == EDGE and bool(plan.partitions))
        self.loss = np.array([f.loss for f in faults])
        self.bursty = np.array([f.bursty for f in faults], dtype=bool)
        self.p_switch = np.array([[f.p_good_to_bad, f.p_bad_to_good] for f in faults])
        self.loss_state = np.array([[f.loss_good, f.loss_bad] for f in faults])
        self.delay = np.array([f.delay for f in faults])
        self.jitter = np.array([f.jitter for f in faults])
        self.reorder = np.array([f.reorder for f in faults])
        self.duplicate = np.array([f.duplicate for f in faults])
        self.bad = np.zeros(len(links), dtype=bool)
        self.position = np.full(len(links), -1, dtype=np.int64)  # last message decided
        self.counts = {"injected_loss": 0, "injected_duplicate": 0, "injected_delay": 0,
                       "injected_reorder": 0}
        count = len(links)
        # the decisions of a link set without faults: every message sent once, at once
        self._clear = Decisions(np.ones(count, np.int64), np.zeros(count),
                                np.zeros(count, bool))

    def _faults_of(self, link: tuple[int, int]) -> LinkFaults:
        if self.stream == EDGE:
            return self.plan.edge_faults(*link)
        return self.plan.commands if self.stream == COMMAND else self.plan.fixes

    def __len__(self) -> int:
        return len(self.source)

    def decide(self, step: int, rnd: int = 0, which: IntArray | None = None,
               count: bool = True) -> Decisions:
        """The decisions for message ``(step, rnd)`` on the links ``which`` (default all).

        ``count`` adds them to :attr:`counts` (the sender counts; a receiver
        evaluating the same decisions does not).
        """
        if not self.active:
            if which is None:
                return self._clear
            n = len(np.asarray(which))
            return Decisions(np.ones(n, np.int64), np.zeros(n), np.zeros(n, bool))
        index = np.arange(len(self)) if which is None else np.asarray(which, dtype=np.intp)
        n = len(index)
        draws = uniforms(self.plan.seed, self.stream, self.source[index],
                         self.destination[index], step, rnd)
        loss = self.loss[index].copy()
        if self.bursty[index].any():
            loss = np.where(self.bursty[index], self._bursty_loss(index, step, rnd), loss)
        lost = draws[:, 1] < loss
        if self.stream == EDGE and self.plan.partitions:
            lost |= self._cut(index, step * self.dt)
        duplicated = ~lost & (draws[:, 4] < self.duplicate[index])
        reordered = ~lost & (draws[:, 3] < self.reorder[index])
        delay = np.where(lost, 0.0, self.delay[index] + self.jitter[index] * draws[:, 2])
        decisions = Decisions(np.where(lost, 0, 1 + duplicated.astype(np.int64)), delay,
                              reordered)
        if count:
            self.counts["injected_loss"] += int(lost.sum())
            self.counts["injected_duplicate"] += int(duplicated.sum())
            self.counts["injected_delay"] += int((delay > 0).sum())
            self.counts["injected_reorder"] += int(reordered.sum())
        return decisions

    def _cut(self, index: IntArray, sim_time: float) -> BoolArray:
        return np.array([self.plan.cut(int(self.source[i]), int(self.destination[i]), sim_time)
                         for i in index], dtype=bool)

    def _bursty_loss(self, index: IntArray, step: int, rnd: int) -> FloatArray:
        """Gilbert-Elliott: advance each link's chain to message ``(step, rnd)``, then its loss.

        The chain moves once per message number ``step * rounds + rnd``; a link
        whose last decided message is older catches up over the ones between,
        with the same draws every evaluator uses.
        """
        target = step * self.rounds + rnd
        for i in index:
            if not self.bursty[i]:
                continue
            for number in range(int(self.position[i]) + 1, target + 1):
                s, r = divmod(number, self.rounds)
                draw = uniforms(self.plan.seed, self.stream, self.source[i:i + 1],
                                self.destination[i:i + 1], s, r)[0, 0]
                if draw < self.p_switch[i, int(self.bad[i])]:
                    self.bad[i] = not self.bad[i]
            self.position[i] = max(self.position[i], target)
        return self.loss_state[index, self.bad[index].astype(np.intp)]
