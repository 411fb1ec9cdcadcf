"""Measurement flooding: every agent holds every measurement, and sums it exactly.

What a step adds to the network's information is one measurement per agent:
where the basis is evaluated, the flow measurement ``ftilde`` and the gap
between its two fixes, about 40 bytes. Every agent knows the basis and the
run's noise, so anyone holding a measurement item forms its information
exactly (``docs/method.md``, section 7c)::

    w = gap^2 / R_origin          (R = 2 sigma_origin^2 / dt^2; 1 / flow_sigma^2 if direct)
    C = w psi psi^T,   y = w psi ftilde,   I = I_0 + sum_items C,   i = sum_items y.

An item carries no variance of its own: its weight is derived from the run,
so no item can claim more than one measurement's weight.

The items an agent holds form a grow-only set keyed by ``(origin, step)``.
Every round an agent sends its out-neighbours the items it has newly learnt
(where some out-neighbour is farther from the item's origin than itself, or
cannot tell it what it holds) and the items a neighbour's account says it
lacks; every message carries the sender's account: per origin the step up to
which it holds everything (its *watermark*, followed along each item's link to
its origin's previous item), and the items it holds beyond. A lost message
costs latency, never information; a duplicate or late copy changes nothing.

Exact sums in any order: each item's channels are rounded to a grid of
``quantum`` (a power of two, about 2^-61 of the largest channel any valid
item can have, far below a float's own resolution) and added as 64-bit
integers split in two limbs, so the total is the exact sum of the items held,
whatever the order they arrived in. Two agents holding the same items hold
the same bits; after ``D`` rounds (the graph's diameter) every agent of a
fault-free run holds every item of the step, and its estimate is the
centralized filter's.

The state has a leading agent axis ``A`` like every consensus state (all
``N`` agents in the engine, one in a process). What is known about an item
(its fields) is a fact, the same wherever it is held, so it lives in one
write-once :class:`ItemTable` per process (per engine); which items an agent
holds is its own state.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np

from agent import information
from agent.arrays import (
    BoolArray,
    ComplexArray,
    FloatArray,
    IntArray,
    ObjectArray,
    RecordArray,
)
from agent.basis import CosineBasis
from agent.evolve import evolve
from agent.measurement import measurement_variance
from topologies.graph import Digraph

if TYPE_CHECKING:  # annotations only: the exchange module imports this one (by the codec)
    from agent.exchange import Received
    from agent.signing import ItemSigner

#: ``gap`` of an item that holds no measurement (an agent's first step, a restart, a
#: measurement over too long a gap): it still says that its origin ran that step.
EMPTY = 0
#: ``gap`` of a direct flow-sensor reading (``estimator.measurement = "direct"``).
DIRECT = 255
#: Longest gap (steps between the two fixes) an item may span; longer ones are empty
#: (a measurement across a long outage assumes a turn rate held that long).
MAX_GAP = 8
#: Most items one message carries (a neighbour that lacks more gets them over the next
#: rounds): about 41 kB at 41 bytes an item.
MAX_ITEMS_PER_MESSAGE = 1000
#: An item as it travels (little-endian, packed: 41 bytes, 57 with the centre).
ITEM_FIELDS = [("origin", "<u2"), ("step", "<u4"), ("back", "<u2"), ("gap", "u1"),
               ("point", "<c16"), ("ftilde", "<c16")]
ITEM = np.dtype(ITEM_FIELDS)
ITEM_WITH_CENTRE = np.dtype(ITEM_FIELDS + [("centre", "<c16")])
#: With roles on, an item ends with its origin's Ed25519 signature (:mod:`agent.signing`).
SIGNATURE_BYTES = 64
SIGNATURE_FIELD = ("signature", "u1", (SIGNATURE_BYTES,))
#: Largest |point| and |centre| an item may carry (the basis is periodic; anything this
#: far out is garbage).
MAX_POSITION = 1e6
_LIMB = 32
_LOW_MASK = (1 << _LIMB) - 1


def item_dtype(with_centre: bool, signed: bool = False) -> np.dtype[np.void]:
    """The wire layout of an item (the centre rides along with the consensus formation law;
    with roles on, the origin's signature ends it: 105 bytes, 121 with the centre)."""
    unsigned = ITEM_WITH_CENTRE if with_centre else ITEM
    if not signed:
        return unsigned
    return np.dtype([*ITEM_FIELDS, *([("centre", "<c16")] if with_centre else []),
                     SIGNATURE_FIELD])


@dataclass(frozen=True)
class Packet:
    """One flooding message: items (structured array of :func:`item_dtype`) and the
    sender's account -- its watermark per origin ``(N,)`` and the items it holds beyond
    (``(origin, step)`` pairs). ``watermark`` is ``None`` in a stand-in (nothing heard)."""

    items: RecordArray
    watermark: IntArray | None
    beyond: frozenset[tuple[int, int]] = frozenset()
    #: the sender's round when it composed the account: ``step * rounds + round``
    stamp: int = 0


def merge_packets(packets: list[Packet]) -> Packet:
    """Several packets of one neighbour as one: all their items, and the newest account
    (a realtime agent takes every packet that came since its last round, not the newest
    alone: each carries items of its own)."""
    if len(packets) == 1:
        return packets[0]
    newest = max((p for p in packets if p.watermark is not None), key=lambda p: p.stamp,
                 default=packets[-1])
    items = np.concatenate([p.items for p in packets if len(p.items)] or [packets[0].items])
    return Packet(items, newest.watermark, newest.beyond, newest.stamp)


class ItemTable:
    """What is known of every item ``(origin, step)``: write-once facts, shared by every
    agent of a process (or of the engine).

    ``successor[o, p + 1]`` is the step of origin ``o``'s item that follows its item of
    step ``p`` (``p = -1``: its first item), so a holder can follow an origin's items
    in order and know when it holds all of them up to a step.
    """

    def __init__(self, origins: int, steps: int, with_centre: bool,
                 signed: bool = False) -> None:
        shape = (origins, steps + 1)
        self.exists = np.zeros(shape, dtype=bool)
        self.records = np.zeros(shape, dtype=item_dtype(with_centre, signed))
        self.successor = np.full((origins, steps + 2), -1, dtype=np.int64)
        self.steps = steps

    def admit(self, items: RecordArray) -> tuple[BoolArray, int]:
        """Write the new items; which of ``items`` are now known facts, and how many
        contradicted what is known (another value for a known item, or a second item
        claiming the same predecessor): those are dropped. ``items`` name each
        ``(origin, step)`` at most once."""
        origin, step = items["origin"].astype(np.intp), items["step"].astype(np.intp)
        known = self.exists[origin, step]
        agree = np.ones(len(items), dtype=bool)
        if known.any():
            void = np.dtype((np.void, items.dtype.itemsize))
            agree[known] = (self.records[origin[known], step[known]].view(void)
                            == np.ascontiguousarray(items[known]).view(void))
        conflicts = int((known & ~agree).sum())
        accepted = known & agree
        for index in np.flatnonzero(~known):
            o, t = origin[index], step[index]
            back = int(items["back"][index])
            slot = (t - back if back else -1) + 1
            following = self.successor[o, slot]
            if following >= 0 and following != t:
                conflicts += 1
                continue
            self.exists[o, t] = True
            self.records[o, t] = items[index]
            self.successor[o, slot] = t
            accepted[index] = True
        return accepted, conflicts


@dataclass(frozen=True)
class FloodingState:
    """What ``A`` agents hold (leading axis ``A``).

    Attributes
    ----------
    agents : int array (A,)
        Which agent each row is.
    step : int array (A,)
        The step of the agent's newest own item (-1: none).
    watermark : int array (A, N)
        Per origin, the step up to which the agent holds every item (-1: none).
    beyond : object array (A,) of frozenset
        Items held beyond the watermark, ``(origin, step)``.
    outbox : object array (A,) of frozenset
        Items to forward at the next send.
    last_sent : object array (A,) of dict
        The items sent in the last ``resend_after`` rounds, with the round they went in (a
        neighbour's account may predate them: they are not sent again yet).
    heard, heard_beyond, heard_known, heard_stamp : (A, slots, N) int, (A, slots) object,
        (A, slots) bool, (A, slots) int
        The in-neighbours' newest accounts, and the rounds they were composed in.
    high, low : int64 arrays (A, d)
        The exact sum of the held items' channels, in two limbs of units of ``quantum``.
    centre, centre_step : (A, N) complex, (A, N) int
        The newest circle centre held of every origin (consensus formation law).
    rejected : int array (A,)
        Items dropped: out of range, or contradicting what is known.
    table : ItemTable
        The facts (shared; write-once).
    """

    agents: IntArray
    step: IntArray
    watermark: IntArray
    beyond: ObjectArray
    outbox: ObjectArray
    last_sent: ObjectArray
    heard: IntArray
    heard_beyond: ObjectArray
    heard_known: BoolArray
    heard_stamp: IntArray
    high: IntArray
    low: IntArray
    centre: ComplexArray
    centre_step: IntArray
    rejected: IntArray
    table: ItemTable = field(compare=False)


def _sets(count: int, shape: tuple[int, ...] | None = None) -> ObjectArray:
    array = np.empty(shape or (count,), dtype=object)
    for index in np.ndindex(array.shape):
        array[index] = frozenset()
    return array


def _dicts(count: int) -> ObjectArray:
    array = np.empty(count, dtype=object)
    for index in range(count):
        array[index] = {}
    return array


def _distances(graph: Digraph) -> IntArray:
    """Hops from every agent (row) to every other (column) along the directed edges."""
    n, outs = graph.n, graph.out_neighbours
    distance = np.full((n, n), n + 1, dtype=np.int64)
    for origin in range(n):
        distance[origin, origin] = 0
        frontier, hops = [origin], 0
        while frontier:
            hops += 1
            reached = []
            for node in frontier:
                for dst in outs[node]:
                    if distance[origin, dst] > hops:
                        distance[origin, dst] = hops
                        reached.append(dst)
            frontier = reached
    return distance


def diameter(graph: Digraph) -> int:
    """The longest shortest path from any agent to any other (rounds for a full flood)."""
    return max(1, int(_distances(graph).max())) if graph.n > 1 else 1



@dataclass(frozen=True)
class FloodingConsensus:
    """Measurement flooding (``consensus.method = "flooding"``): the exact centralized
    sums at every agent once the items have spread, ``D`` rounds in a fault-free
    lockstep step.

    Parameters
    ----------
    graph : Digraph
    rounds : int
        Rounds per step (default the diameter ``D``; 1 pipelines: one hop per step).
    basis : the estimation basis (``spec.basis``)
    weight_difference, weight_direct : float arrays (N,)
        ``1 / R_o`` of a position-difference measurement over one step, and of a direct
        flow reading, per origin.
    max_ftilde : float
        Largest |ftilde| an item may carry (bounds every item's channels).
    steps : int
        Last step of the run.
    resend_after : int
        Rounds before an item is sent again to a neighbour whose account lacks it.
    with_centre : bool
        Items carry the origin's circle centre (the consensus formation law).
    direct : bool
        The run's measurements are direct flow readings.
    """

    graph: Digraph
    rounds: int
    basis: CosineBasis
    weight_difference: FloatArray = field(compare=False)
    weight_direct: FloatArray = field(compare=False)
    max_ftilde: float
    steps: int
    with_centre: bool
    direct: bool
    #: rounds before an item an account still lacks is sent again (1 in lockstep: the
    #: next account reflects the last send; more where messages take longer than a round)
    resend_after: int = 1
    #: realtime: steps beyond one a hop that an item may take before a neighbour's account
    #: is taken to lack it (0 in lockstep, where it takes a round a hop)
    patience: int = 0
    name: str = "flooding"
    cumulative: bool = True
    needs_every_round: bool = False
    shares_measurements: bool = True
    linear: bool = False
    rebase_all: bool = False
    fallback: str | None = None
    in_processes: bool = True
    central: bool = False
    #: roles on (a process): signs the agent's own items (:class:`agent.signing.ItemSigner`)
    signer: ItemSigner | None = field(default=None, compare=False)

    def restarted(self, state: FloodingState) -> FloodingState:
        return state  # a restarted agent rebuilds what it held from its neighbours' replay

    @cached_property
    def drain_rounds(self) -> int:
        """After the last step, ``D`` more rounds: what is in flight reaches everyone."""
        return diameter(self.graph)

    @property
    def fields(self) -> dict[str, bool]:
        return {"flood": False}

    @cached_property
    def quantum(self) -> float:
        """The grid of every item's channels: ``2^(ceil(log2 cmax) - 61)``, with ``cmax``
        the largest channel a valid item can have, so an item is below 2^61 units and the
        limbs of up to 2^21 items add without overflow."""
        weight = max(float(np.max(self.weight_difference)) * MAX_GAP ** 2,
                     float(np.max(self.weight_direct)))
        largest = weight * max(1.0, self.max_ftilde)
        return float(2.0 ** (int(np.ceil(np.log2(largest))) - 61))

    @cached_property
    def distance(self) -> IntArray:
        return _distances(self.graph)

    @cached_property
    def _forwards(self) -> BoolArray:
        """``[a, o]``: agent ``a`` forwards a new item of origin ``o`` (an out-neighbour is
        farther from ``o``, or cannot tell ``a`` what it holds: no edge back)."""
        graph, distance = self.graph, self.distance
        n = graph.n
        forwards = np.zeros((n, n), dtype=bool)
        for a in range(n):
            ins = set(graph.in_neighbours[a])
            for b in graph.out_neighbours[a]:
                forwards[a] |= (distance[:, b] > distance[:, a]) | (b not in ins)
        return forwards

    @cached_property
    def _account_neighbours(self) -> tuple[tuple[int, ...], ...]:
        """Per agent, the out-neighbours of :attr:`_account_slots`, in the same order."""
        graph = self.graph
        return tuple(tuple(b for b in graph.out_neighbours[a] if b in graph.in_neighbours[a])
                     for a in range(graph.n))

    @cached_property
    def _account_slots(self) -> tuple[tuple[int, ...], ...]:
        """Per agent, the in-neighbour slots of its out-neighbours that tell it what they
        hold (an edge both ways)."""
        graph = self.graph
        slots = []
        for a in range(graph.n):
            ins = graph.in_neighbours[a]
            slots.append(tuple(ins.index(b) for b in graph.out_neighbours[a] if b in ins))
        return tuple(slots)

    # -- the method interface -----------------------------------------------------------
    def initial(self, count: int, slots: int, channels: int,
                agents: IntArray | None = None) -> FloodingState:
        agents = np.arange(count) if agents is None else agents
        n = self.graph.n
        size = information.ChannelLayout(self.basis.size).channels
        return FloodingState(
            agents=np.asarray(agents, dtype=np.intp),
            step=np.full(count, -1, dtype=np.int64),
            watermark=np.full((count, n), -1, dtype=np.int64),
            beyond=_sets(count), outbox=_sets(count), last_sent=_dicts(count),
            heard=np.full((count, slots, n), -1, dtype=np.int64),
            heard_beyond=_sets(count, (count, slots)),
            heard_known=np.zeros((count, slots), dtype=bool),
            heard_stamp=np.zeros((count, slots), dtype=np.int64),
            high=np.zeros((count, size), dtype=np.int64),
            low=np.zeros((count, size), dtype=np.int64),
            centre=np.zeros((count, n), dtype=complex),
            centre_step=np.full((count, n), -1, dtype=np.int64),
            rejected=np.zeros(count, dtype=np.int64),
            table=ItemTable(n, self.steps, self.with_centre, self.signer is not None),
        )

    def begin(self, state: FloodingState, target: FloatArray,
              fresh: BoolArray) -> FloodingState:
        return state  # the step's input is its items (:meth:`measure`)

    def item_channels(self, items: RecordArray) -> FloatArray:
        """The filter channels ``[triu(C), Re y, Im y]`` of items (count, d):
        ``w psi psi^T`` and ``w psi ftilde`` with the weight the run gives the origin."""
        gap = items["gap"].astype(np.int64)
        origin = items["origin"].astype(np.intp)
        weight = np.where(gap == DIRECT, self.weight_direct[origin],
                          self.weight_difference[origin] * np.minimum(gap, MAX_GAP) ** 2.0)
        weight = np.where(gap == EMPTY, 0.0, weight)
        # contiguous copies: every holder evaluates an item on the same memory layout
        psi = self.basis.evaluate(np.ascontiguousarray(items["point"]))
        return information.weighted_channels(psi, np.ascontiguousarray(items["ftilde"]), weight)

    def make_items(self, state: FloodingState, step: int, gap: IntArray, point: ComplexArray,
                   ftilde: ComplexArray, centre: ComplexArray) -> tuple[RecordArray, BoolArray]:
        """The items of the state's agents for ``step`` (one each), and which are made.

        ``gap`` is 0 where an agent measured nothing. Each item links to its origin's
        previous item: the agent's own newest one, or for a process that starts (or
        starts again) mid-run, the newest of its own the neighbours' accounts name. Such
        a process makes no item until it has heard an account, so that its first one
        links to where its earlier life stopped.
        """
        gap = np.where((gap > MAX_GAP) & (gap != DIRECT), EMPTY, gap)
        usable = np.isfinite(ftilde) & (np.abs(ftilde) <= self.max_ftilde) & np.isfinite(point)
        gap = np.where(usable, gap, EMPTY)
        previous = state.step.copy()
        made = np.ones(len(previous), dtype=bool)
        for a in np.flatnonzero(previous < 0):
            if step == 0:
                continue  # everyone's first item
            if not state.heard_known[a].any():
                made[a] = False  # nothing heard yet: where its chain stopped is not known
                continue
            previous[a] = self._last_known_own(state, a)
        items = np.zeros(state.agents.shape[0],
                         dtype=item_dtype(self.with_centre, self.signer is not None))
        items["origin"] = state.agents
        items["step"] = step
        back = np.where(previous >= 0, step - previous, 0)
        items["back"] = np.where(back <= 65535, back, 0)
        items["gap"] = gap
        items["point"] = np.where(gap == EMPTY, 0, point)
        items["ftilde"] = np.where(gap == EMPTY, 0, ftilde)
        if self.with_centre:
            items["centre"] = centre
        if self.signer is not None:
            items = self.signer.sign(items)
        return items, made

    @staticmethod
    def _last_known_own(state: FloodingState, a: int | np.integer[Any]) -> int:
        """The newest item of agent ``a``'s own origin its neighbours' accounts name."""
        own = int(state.agents[a])
        known = state.heard_known[a]
        newest = int(state.heard[a, known, own].max()) if known.any() else -1
        for slot in np.flatnonzero(known):
            steps = [step for origin, step in state.heard_beyond[a, slot] if origin == own]
            newest = max([newest, *steps])
        return newest

    def newest_own_item(self, state: FloodingState) -> IntArray:
        """The step of each agent's newest own item (-1: none)."""
        return state.step

    def measure(self, state: FloodingState, items: RecordArray,
                present: BoolArray | None = None) -> FloodingState:
        """Each agent takes its own item of this step (row ``a``: ``items[a]``); an agent
        not ``present`` (it sits the step out) makes none."""
        taking = np.ones(len(items), bool) if present is None else np.asarray(present, bool)
        state = evolve(state, step=np.where(taking, items["step"].astype(np.int64),
                                            state.step))
        return self.hold(state, [items[a:a + 1] if taking[a] else None
                                  for a in range(len(items))])

    def send(self, state: FloodingState, rnd: int,
             out_degree: FloatArray) -> tuple[FloodingState, dict[str, ObjectArray]]:
        packets = np.empty(len(state.agents), dtype=object)
        last_sent = state.last_sent.copy()
        outbox = state.outbox.copy()
        table = state.table
        for a in range(len(state.agents)):
            chosen = sorted(set(outbox[a]) | self._owed(state, a),
                            key=lambda key: (key[1], key[0]))[:MAX_ITEMS_PER_MESSAGE]
            keys = frozenset(chosen)
            if chosen:
                origins, steps = zip(*chosen, strict=True)
                items = table.records[list(origins), list(steps)]
            else:
                items = table.records[:0, 0]
            now = max(int(state.step[a]), 0) * self.rounds + rnd
            packets[a] = Packet(items, state.watermark[a].copy(), state.beyond[a], now)
            recent = {key: sent for key, sent in last_sent[a].items()
                      if sent > now - self.resend_after}
            recent.update(dict.fromkeys(keys, now))
            outbox[a], last_sent[a] = outbox[a] - keys, recent
        return evolve(state, outbox=outbox, last_sent=last_sent), {"flood": packets}

    def stand_in(self, state: FloodingState, rnd: int) -> dict[str, ObjectArray]:
        empty = np.empty((len(state.agents), 1), dtype=object)
        empty[:, 0] = [Packet(state.table.records[:0, 0], None)] * len(state.agents)
        return {"flood": empty}

    def take(self, state: FloodingState, rnd: int, received: Received) -> FloodingState:
        packets = received.values["flood"]
        heard, heard_beyond = state.heard.copy(), state.heard_beyond.copy()
        heard_known, heard_stamp = state.heard_known.copy(), state.heard_stamp.copy()
        batches: list[list[RecordArray]] = [[] for _ in range(len(state.agents))]
        for a in range(packets.shape[0]):
            for slot in range(packets.shape[1]):
                packet = packets[a, slot]
                if not isinstance(packet, Packet):
                    continue  # a padding slot
                if packet.watermark is not None:
                    heard[a, slot] = packet.watermark
                    heard_beyond[a, slot] = packet.beyond
                    heard_known[a, slot] = True
                    heard_stamp[a, slot] = packet.stamp
                if len(packet.items):
                    batches[a].append(packet.items)
        state = evolve(state, heard=heard, heard_beyond=heard_beyond, heard_known=heard_known,
                       heard_stamp=heard_stamp)
        return self.hold(state, [np.concatenate(b) if b else None for b in batches])

    def average(self, state: FloodingState) -> FloatArray:
        """The network mean of the filter channels (the exact sum of the items held over
        ``N``), and with the consensus law the mean of the newest centres held."""
        n = float(self.graph.n)
        total = (state.high.astype(float) * float(1 << _LIMB) + state.low.astype(float))
        mean: FloatArray = total * (self.quantum / n)
        if not self.with_centre:
            return mean
        known = state.centre_step >= 0
        count = np.maximum(known.sum(axis=1), 1)
        centre = np.where(known, state.centre, 0).sum(axis=1) / count
        return np.concatenate([mean, centre.real[:, None], centre.imag[:, None]], axis=1)

    def memory_key(self, rnd: int) -> int:
        return 0

    def messages_per_step(self, graph: Digraph) -> int:
        return len(graph.edges) * self.rounds

    def holds_all(self, state: FloodingState) -> bool:
        """Every agent of the state holds every item any of them holds."""
        table = state.table
        for a in range(len(state.agents)):
            for origin in range(self.graph.n):
                last = np.flatnonzero(table.exists[origin])
                if len(last) and state.watermark[a, origin] < last[-1]:
                    return False
        return True

    # -- inside --------------------------------------------------------------------------
    def _owed(self, state: FloodingState, a: int) -> set[tuple[int, int]]:
        """Items agent ``a`` holds that an out-neighbour's newest account lacks, though a
        fault-free flood would have brought them before that account was composed:
        item ``(o, s)`` reaches ``b`` in round ``s p + dist(o, b) - 1`` (``p`` rounds a
        step), and an account of round ``G`` holds what came up to round ``G - 1``. Not
        those of ``a``'s last send, which that account may predate."""
        owed: set[tuple[int, int]] = set()
        agent = int(state.agents[a])
        mine_beyond = state.beyond[a]
        out = self._account_neighbours[agent]
        for slot, neighbour in zip(self._account_slots[agent], out, strict=True):
            if not state.heard_known[a, slot]:
                continue
            theirs, their_beyond = state.heard[a, slot], state.heard_beyond[a, slot]
            # the newest step of each origin the account should hold by now
            stamp, hops = int(state.heard_stamp[a, slot]), self.distance[:, neighbour]
            if self.patience:  # realtime: rounds are cut, an item may take a step a hop
                due = stamp // self.rounds - hops - self.patience
            else:
                due = (stamp - hops) // self.rounds
            upto = np.minimum(state.watermark[a], due)
            for origin in np.flatnonzero(upto > theirs):
                for step in range(int(theirs[origin]) + 1, int(upto[origin]) + 1):
                    if state.table.exists[origin, step]:
                        owed.add((int(origin), step))
            owed.update(key for key in mine_beyond
                        if theirs[key[0]] < key[1] <= due[key[0]])
            owed -= their_beyond
            if len(owed) > MAX_ITEMS_PER_MESSAGE:
                break
        unsent: set[tuple[int, int]] = owed - state.last_sent[a].keys()
        return unsent

    def _valid(self, items: RecordArray) -> BoolArray:
        """Items within the run: origin, step, link, gap and magnitudes in range."""
        gap = items["gap"]
        allowed_gap = (gap == DIRECT) if self.direct else ((gap >= 1) & (gap <= MAX_GAP))
        ok: BoolArray = ((items["origin"] < self.graph.n) & (items["step"] <= self.steps)
                         & (items["back"].astype(np.int64) <= items["step"].astype(np.int64))
                         & ((gap == EMPTY) | allowed_gap)
                         & (np.abs(items["ftilde"]) <= self.max_ftilde)
                         & (np.abs(items["point"]) <= MAX_POSITION))
        if self.with_centre:
            ok &= np.abs(items["centre"]) <= MAX_POSITION
        return ok

    def hold(self, state: FloodingState, batches: list[RecordArray | None]) -> FloodingState:
        """Agent ``a`` takes in the items of ``batches[a]``: the new ones are added to its
        sums, its account and its outbox."""
        table = state.table
        watermark, beyond, outbox = state.watermark.copy(), state.beyond.copy(), \
            state.outbox.copy()
        rejected, centre, centre_step = state.rejected.copy(), state.centre, state.centre_step
        additions: list[tuple[int, RecordArray]] = []
        for a, items in enumerate(batches):
            if items is None or not len(items):
                continue
            valid = self._valid(items)
            rejected[a] += int((~valid).sum())
            items = items[valid]
            # one copy of each item (several neighbours relay the same one)
            _, first = np.unique(items["origin"].astype(np.int64) * (self.steps + 1)
                                 + items["step"].astype(np.int64), return_index=True)
            items = items[np.sort(first)]
            known, conflicts = table.admit(items)
            rejected[a] += conflicts
            items = items[known]
            origins, steps = items["origin"].astype(np.intp), items["step"].astype(np.int64)
            unheld = steps > watermark[a, origins]
            held_beyond = set(beyond[a])
            new_rows, new_keys = [], []
            for index in np.flatnonzero(unheld):
                key = (int(origins[index]), int(steps[index]))
                if key in held_beyond:
                    continue
                held_beyond.add(key)
                new_keys.append(key)
                new_rows.append(index)
            if not new_rows:
                continue
            fresh = items[new_rows]
            additions.append((a, fresh))
            agent = int(state.agents[a])
            outbox[a] = outbox[a] | frozenset(
                key for key in new_keys if self._forwards[agent, key[0]])
            for origin in {key[0] for key in new_keys}:
                mark = int(watermark[a, origin])
                while True:
                    following = int(table.successor[origin, mark + 1])
                    if following < 0 or (origin, following) not in held_beyond:
                        break
                    held_beyond.discard((origin, following))
                    mark = following
                watermark[a, origin] = mark
            beyond[a] = frozenset(held_beyond)
            if self.with_centre:
                if centre is state.centre:
                    centre, centre_step = centre.copy(), centre_step.copy()
                for item in fresh:
                    origin, step = int(item["origin"]), int(item["step"])
                    if step > centre_step[a, origin]:
                        centre[a, origin], centre_step[a, origin] = item["centre"], step
        high, low = state.high, state.low
        if additions:
            high, low = high.copy(), low.copy()
            units = self._units(np.concatenate([items for _, items in additions]))
            row = 0
            for a, items in additions:
                part = units[row:row + len(items)]
                high[a] += (part >> _LIMB).sum(axis=0)
                low[a] += (part & _LOW_MASK).sum(axis=0)
                row += len(items)
        return evolve(state, watermark=watermark, beyond=beyond, outbox=outbox, high=high,
                      low=low, rejected=rejected, centre=centre, centre_step=centre_step)

    def _units(self, items: RecordArray) -> IntArray:
        """Items' channels in whole units of :attr:`quantum` (int64, below 2^61)."""
        return np.rint(self.item_channels(items) / self.quantum).astype(np.int64)


def build_flooding(graph: Digraph, rounds: int | None, basis: CosineBasis, sigma: FloatArray,
                   flow_sigma: FloatArray, dt: float, steps: int, with_centre: bool,
                   direct: bool, resend_steps: int = 0) -> FloodingConsensus:
    """The flooding method of a run: rounds default to the graph's diameter.

    ``max_ftilde``: the vehicle's own speed (1) plus the flow's (< 1), plus 20 standard
    deviations of the measurement noise; a valid measurement is never beyond it.
    ``resend_steps``: steps before an item is sent again (0: the next round, lockstep).
    """
    variance = np.array([measurement_variance(float(s), dt) for s in sigma])
    noise = float(np.sqrt(2.0 * max(np.max(variance), np.max(flow_sigma) ** 2)))
    rounds = diameter(graph) if rounds is None else int(rounds)
    return FloodingConsensus(
        graph=graph, rounds=rounds, basis=basis,
        weight_difference=1.0 / variance, weight_direct=1.0 / np.asarray(flow_sigma) ** 2,
        max_ftilde=2.0 + 20.0 * noise, steps=steps, with_centre=with_centre, direct=direct,
        resend_after=max(1, resend_steps * rounds), patience=resend_steps,
    )
