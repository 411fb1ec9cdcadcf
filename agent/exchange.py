"""One round of messages with the in-neighbours, as the step driver sees it.

:func:`agent.step.run_step` hands each round's outgoing values to an
:class:`Exchange` and gets back a :class:`Received`: for every in-neighbour
slot, the value to use. Two exchanges implement it: :class:`InMemoryExchange`
for the in-process engine (all agents at once, with the run's injected
faults) and :class:`agent.zenoh_exchange.ZenohExchange` for an agent process.

What to use when a message is missing is decided once, here, by
:class:`NeighbourMemory`: the newest value known from that neighbour for the
same kind of round (its message of an earlier round or step), and before
anything was heard from it, the method's stand-in (:meth:`ConsensusMethod.stand_in`).
Both exchanges feed the memory the same way, so the engine and the processes
use the same values for the same losses.

Arrays have a leading agent axis ``A`` and a slot axis: slot ``s`` of agent
``k`` is its ``s``-th in-neighbour in sorted order. The engine pads agents
with fewer in-neighbours with zero slots (``valid`` false), which add nothing
to a sum in slot order.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar, cast

import numpy as np
from numpy.typing import NDArray

from agent.arrays import AnyArray, BoolArray, ComplexArray, FloatArray, IntArray
from agent.faults import EDGE, FaultPlan, LinkSet
from agent.slot_order import sum_in_slot_order
from agent.wire import EdgeWire
from topologies.graph import Digraph

#: Memory key of the circle centres, which ride on every round's message.
CENTRE = -1

_Scalar = TypeVar("_Scalar", bound=np.generic)


def stamp_of(step: int, rnd: int) -> int:
    """One ordered number per message of a link: ``(step, round)`` -> ``step * 2^20 + round``."""
    return step * 1_048_576 + rnd


@dataclass(frozen=True)
class Outgoing:
    """What one round sends, and what stands in for a neighbour never heard from.

    ``values`` and ``stand_in`` map message fields to arrays ``(A, c)`` / ``(A,)``
    and ``(A, 1 or slots, c)`` / ``(A, 1 or slots)``; ``centre`` (A,) complex is
    sent with every round; ``key`` is the method's memory key of this round.
    """

    values: dict[str, AnyArray]
    stand_in: dict[str, AnyArray]
    centre: ComplexArray
    key: int


@dataclass(frozen=True)
class Received:
    """The in-neighbours' values of one round, as the method and steering use them.

    Attributes
    ----------
    values : dict
        Field -> ``(A, slots, c)`` or ``(A, slots)``: this round's value where it
        arrived, else the newest known, else the stand-in; zeros in padding slots.
        Read them before the next round (they may be the memory's own arrays).
        ``"centre"`` -> ``(A, slots)`` complex.
    arrived : bool array (A, slots)
        This round's message came.
    first : bool array (A, slots)
        The first value heard from that neighbour (in this agent's life, or since
        the neighbour restarted).
    restarted : bool array (A, slots)
        The neighbour started again since the last round (a new incarnation).
    in_degree, out_degree : float arrays (A,)
    missing : int
        Valid slots whose message of this round did not arrive.
    """

    values: dict[str, AnyArray]
    arrived: BoolArray
    first: BoolArray
    restarted: BoolArray
    in_degree: FloatArray
    out_degree: FloatArray
    missing: int = 0


class Exchange(Protocol):
    """One round of messages: send ``outgoing``, return what the in-neighbours sent.

    :meth:`round_allowed` says, before the round, whether it can still be held
    (a realtime agent out of its share of the tick cannot); the driver then
    stops the step's rounds there.
    """

    in_degree: FloatArray
    out_degree: FloatArray
    #: rounds after the last step's (a draining method's; 0 for the others)
    drain_rounds: int

    def round_allowed(self, step: int, rnd: int) -> bool: ...
    def exchange(self, step: int, rnd: int, outgoing: Outgoing) -> Received: ...
    def newest_centre_sum(self, own: ComplexArray) -> ComplexArray: ...


@dataclass
class NeighbourMemory:
    """The newest value known from every in-neighbour slot, per memory key.

    Parameters
    ----------
    valid : bool array (A, slots)
        Real slots (``False`` for the engine's padding).
    """

    valid: BoolArray
    _known: dict[tuple[int, str], AnyArray] = field(default_factory=dict)
    _stamp: dict[int, IntArray] = field(default_factory=dict)
    _heard: BoolArray = field(init=False)
    _reported: BoolArray = field(init=False)
    _restarted: BoolArray = field(init=False)

    def __post_init__(self) -> None:
        self._all_valid = bool(self.valid.all())
        self._heard = np.zeros(self.valid.shape, dtype=bool)
        self._reported = np.zeros(self.valid.shape, dtype=bool)
        self._restarted = np.zeros(self.valid.shape, dtype=bool)

    def offer(self, key: int, values: Mapping[str, AnyArray], mask: BoolArray,
              stamp: int | IntArray) -> None:
        """Keep ``values`` (``(A, slots, ...)``) where ``mask`` and newer than what is known."""
        known_stamp = self._stamp.get(key)
        if known_stamp is None:
            known_stamp = self._stamp[key] = np.full(self.valid.shape, -1, dtype=np.int64)
        newer = mask & self.valid & (np.asarray(stamp) > known_stamp)
        if not newer.any():
            return
        for name, value in values.items():
            stored = self._known.get((key, name))
            if stored is None:
                stored = self._known[(key, name)] = np.zeros_like(value)
            stored[newer] = value[newer]
        known_stamp[newer] = np.broadcast_to(stamp, known_stamp.shape)[newer]
        self._heard |= newer

    def offer_slot(self, key: int, agent: int, slot: int, values: Mapping[str, Any],
                   stamp: int) -> None:
        """:meth:`offer` of one message (``values`` of one slot): the agent process's path,
        the same policy without building batch-shaped masks."""
        known_stamp = self._stamp.get(key)
        if known_stamp is None:
            known_stamp = self._stamp[key] = np.full(self.valid.shape, -1, dtype=np.int64)
        if stamp <= known_stamp[agent, slot] or not self.valid[agent, slot]:
            return
        for name, value in values.items():
            stored = self._known.get((key, name))
            if stored is None:
                shape = self.valid.shape + np.shape(value)
                stored = self._known[(key, name)] = np.zeros(
                    shape, dtype=np.asarray(value).dtype)
            stored[agent, slot] = value
        known_stamp[agent, slot] = stamp
        self._heard[agent, slot] = True

    def newest_centres(self, own: ComplexArray) -> ComplexArray:
        """Every slot's newest known circle centre ``(A, slots)``; ``own`` (A,) where none
        was heard yet (it adds no disagreement), zeros in padding slots."""
        known, stamp = self._known.get((CENTRE, "centre")), self._stamp.get(CENTRE)
        filler = np.broadcast_to(own[:, None], self.valid.shape)
        # (a value is known only with its stamps: ``stamp`` is there where ``known`` is)
        chosen = filler if known is None else np.where(cast(IntArray, stamp) >= 0, known,
                                                       filler)
        return np.where(self.valid, chosen, 0)

    def forget(self, slots: BoolArray) -> None:
        """A neighbour restarted (bool ``(A, slots)``): its old values mean nothing now."""
        for stamp in self._stamp.values():
            stamp[slots] = -1
        self._heard &= ~slots
        self._reported &= ~slots
        self._restarted |= slots

    def received(self, outgoing: Outgoing, step: int, rnd: int, in_degree: FloatArray,
                 out_degree: FloatArray) -> Received:
        """The values of round ``(step, rnd)``: newest known, else the stand-in; the flags."""
        now = stamp_of(step, rnd)
        stamp = self._stamp.get(outgoing.key)
        values: dict[str, AnyArray] = {}
        for name, stand_in in {**outgoing.stand_in,
                               "centre": outgoing.centre[:, None]}.items():
            key = CENTRE if name == "centre" else outgoing.key
            known = self._known.get((key, name))
            key_stamp = self._stamp.get(key)
            # (a value is known only with its stamps: ``key_stamp`` is there where ``known`` is)
            if known is not None and self._all_valid and cast(IntArray, key_stamp).min() >= 0:
                values[name] = known  # heard from every slot: nothing to fill in
                continue
            present = np.zeros(self.valid.shape, bool) if key_stamp is None else key_stamp >= 0
            filler = np.broadcast_to(stand_in, self.valid.shape + stand_in.shape[2:])
            chosen = filler if known is None else np.where(
                _expand(present, filler), known, filler)
            values[name] = np.where(_expand(self.valid, chosen), chosen, 0)
        arrived = np.zeros(self.valid.shape, bool) if stamp is None else stamp == now
        first = self._heard & ~self._reported
        self._reported |= self._heard
        restarted, self._restarted = self._restarted, np.zeros(self.valid.shape, bool)
        return Received(values=values, arrived=arrived & self.valid, first=first,
                        restarted=restarted, in_degree=in_degree, out_degree=out_degree,
                        missing=int((self.valid & ~arrived).sum()))


def _expand(mask: BoolArray, like: AnyArray) -> BoolArray:
    return mask.reshape(mask.shape + (1,) * (like.ndim - mask.ndim))


class InMemoryExchange:
    """All agents' messages in memory over the graph, with the run's injected faults.

    Every directed edge's message of ``(step, round)`` is decided by the same
    :class:`agent.faults.LinkSet` the sending process uses (loss, duplication,
    reordering, partitions), so the engine loses exactly the messages the
    processes lose. Without faults every message arrives and the memory is
    skipped.

    Parameters
    ----------
    graph : Digraph
    plan : FaultPlan
    rounds : int
        Rounds per step (the fault streams count messages by it).
    dt : float
        World step, for partitions given in simulated seconds.
    """

    def __init__(self, graph: Digraph, plan: FaultPlan, rounds: int, dt: float,
                 wire: EdgeWire | None = None, drain_rounds: int = 0) -> None:
        n = graph.n
        self.wire, self.drain_rounds = wire, drain_rounds
        width = max([len(nbrs) for nbrs in graph.in_neighbours] + [0])
        self.index = np.full((n, width), n, dtype=np.intp)
        for k, nbrs in enumerate(graph.in_neighbours):
            self.index[k, : len(nbrs)] = nbrs
        self.valid = self.index < n
        self.in_degree = graph.in_degree.astype(float)
        self.out_degree = graph.out_degree.astype(float)
        # the edge of every (agent, slot), for the fault decisions
        self.slot_edges = [(int(self.index[k, s]), k) for k in range(n) for s in range(width)
                           if self.valid[k, s]]
        self.links = LinkSet(plan, EDGE, self.slot_edges, rounds=rounds, dt=dt)
        self.slot_sources = np.array([src for src, _ in self.slot_edges], dtype=np.intp)
        # the memory is kept whenever a message may ever be missing (a lost fix too)
        self.lossy = self.links.active or plan.fixes.active
        self.memory = NeighbourMemory(self.valid)
        self.sending = np.ones(n, dtype=bool)  # agents that take part in this step
        self.delivered = 0

    def round_allowed(self, step: int, rnd: int) -> bool:
        return True  # the engine holds every round

    def newest_centre_sum(self, own: ComplexArray) -> ComplexArray:
        centres = self.memory.newest_centres(own) if self.lossy else self.gather(own)
        return sum_in_slot_order(centres[..., None])[..., 0]

    def gather(self, values: NDArray[_Scalar]) -> NDArray[_Scalar]:
        """Each agent's in-neighbour values in slot order (zeros in padding slots)."""
        padded = np.concatenate([values, np.zeros_like(values[:1])], axis=0)
        return padded[self.index]

    def exchange(self, step: int, rnd: int, outgoing: Outgoing) -> Received:
        values = {name: self.gather(value) for name, value in outgoing.values.items()}
        centres = self.gather(outgoing.centre)
        if not self.lossy:
            self.delivered += len(self.slot_edges)
            if self.wire is not None:
                self.wire.count(step, rnd, outgoing.values, self.out_degree.astype(np.int64))
            return self._all_arrived(values, centres)
        decisions = self.links.decide(step, rnd)
        if self.wire is not None:
            # the copies each sender puts: what the fault plan sends of its out-edges
            copies = np.zeros(len(self.sending), dtype=np.int64)
            np.add.at(copies, self.slot_sources, decisions.sent)
            self.wire.count(step, rnd, outgoing.values, copies * self.sending)
        mask = np.zeros(self.valid.shape, dtype=bool)
        mask[self.valid] = decisions.on_time
        # an agent that sits this step out neither sends nor takes anything in
        mask &= self.gather(self.sending) & self.sending[:, None]
        self.delivered += int(mask.sum())
        stamp = stamp_of(step, rnd)
        self.memory.offer(outgoing.key, values, mask, stamp)
        self.memory.offer(CENTRE, {"centre": centres}, mask, stamp)
        return self.memory.received(outgoing, step, rnd, self.in_degree, self.out_degree)

    def _all_arrived(self, values: dict[str, AnyArray], centres: ComplexArray) -> Received:
        values["centre"] = centres
        none = np.zeros(self.valid.shape, dtype=bool)
        return Received(values=values, arrived=self.valid, first=none, restarted=none,
                        in_degree=self.in_degree, out_degree=self.out_degree)


class CentralExchange(InMemoryExchange):
    """The centralized architecture's exchange: centres over the graph as usual, and
    the method's vector up to a centre that returns the network mean (``"mean"``)."""

    def exchange(self, step: int, rnd: int, outgoing: Outgoing) -> Received:
        received = super().exchange(step, rnd, outgoing)
        vector = outgoing.values["x"]
        self.delivered += 2 * len(vector)  # every input up to the centre, the mean back
        mean = np.broadcast_to(vector.mean(axis=0), vector.shape)[:, None, :]
        received.values["mean"] = mean
        return received
