"""An agent process's :class:`agent.exchange.Exchange`: one round of edge messages over Zenoh.

Each round the agent encodes one :class:`agent.codec.EdgeMessage`, puts it on
``edge/<k>/<dst>`` for every out-neighbour (with the injected faults of that
link, :mod:`agent.faults`), and waits until every in-neighbour it is owed a
message by has sent the same round, or until the round's deadline. What
arrived goes through the core's :class:`agent.exchange.NeighbourMemory`, the
one place that decides what stands in for a missing message.

Whom to wait for: in-neighbours that hold a liveliness token, that were in
step in the step before (one that just joined or rejoined is not waited for
until it has caught up), whose fix of this step was not dropped (the fix's
``no_fix``), and, in lockstep, whose message of this round the fault plan
did not drop (the receiver evaluates the same decision as the sender) and that
answered the last round it was waited for (one that missed a round timeout is
waited for again once it is heard from: a stalled neighbour costs one timeout).

Deadlines: ``runtime.round_timeout`` per round in lockstep. In realtime the
rounds share :data:`ROUND_SHARE` of the world's tick after the fix arrived:
round ``r`` waits until the end of its slot, ``r + 1`` of ``p`` equal parts,
and no round after the first starts after the share (``rounds_cut``).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections import Counter
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from agent.arrays import ComplexArray
from agent.codec import FLOOD, EdgeMessage
from agent.exchange import CENTRE, NeighbourMemory, Outgoing, Received, stamp_of
from agent.faults import EDGE, LinkSet
from agent.flooding import Packet, merge_packets
from agent.peer import Peer
from agent.signing import ItemVerifier
from agent.slot_order import sum_in_slot_order
from agent.spec import RunSpec

if TYPE_CHECKING:  # pragma: no cover - typing only
    import zenoh

log = logging.getLogger("flowswarm.agent")

#: Realtime: the share of the world's tick after the fix that a step's rounds may take
#: (the command is due by the next tick).
ROUND_SHARE = 0.8
#: Realtime: how long a draining method (flooding) goes on exchanging after the last step.
DRAIN_SECONDS = 2.0
#: Realtime: drain rounds per diameter of the graph (bounded by DRAIN_SECONDS).
DRAIN_FACTOR = 20
#: How many steps ahead of this agent a neighbour's message may be.
EDGE_WINDOW = 10
#: realtime: steps without a message after which an in-neighbour counts as absent
QUIET_STEPS = 3


class ZenohExchange:
    """The rounds of agent ``agent_id`` over Zenoh publishers of its out-edges.

    Parameters
    ----------
    spec : RunSpec
    agent_id : int
    peer : Peer
        Registers itself as the peer's ``edge`` handler.
    publishers : dict
        Out-neighbour -> Zenoh publisher of ``edge/<agent_id>/<dst>``.
    life : int
        This process's incarnation, sent with every message.
    """

    def __init__(self, spec: RunSpec, agent_id: int, peer: Peer,
                 publishers: dict[int, zenoh.Publisher], life: int) -> None:
        graph = spec.graph
        self.spec, self.agent_id, self.peer, self.life = spec, agent_id, peer, life
        self.in_neighbours = graph.in_neighbours[agent_id]
        self.out_neighbours = graph.out_neighbours[agent_id]
        self.publishers = [publishers[dst] for dst in self.out_neighbours]
        self.slot = {src: s for s, src in enumerate(self.in_neighbours)}
        self.in_degree = np.array([float(len(self.in_neighbours))])
        self.out_degree = np.array([float(len(self.out_neighbours))])
        self.memory = NeighbourMemory(np.ones((1, len(self.in_neighbours)), dtype=bool))
        self.memory_key = spec.method.memory_key
        #: roles on: checks each relayed flooding item's signature (:mod:`agent.signing`)
        self.verifier: ItemVerifier | None = None
        self.rounds = spec.rounds
        self.lockstep = spec.runtime.clock == "lockstep"
        # realtime flooding: every packet that came between two rounds is taken in
        self.merges = spec.method.shares_measurements and not self.lockstep
        self.packets: dict[int, list[Packet]] = {}
        # after the last step a draining method goes on: D rounds in lockstep (as the
        # engine), in realtime as many as fit in DRAIN_SECONDS (the agents are not in step)
        self.drain_rounds = spec.method.drain_rounds * (1 if self.lockstep else DRAIN_FACTOR)
        self.last_round = spec.rounds + self.drain_rounds
        self.send_links = LinkSet(spec.faults, EDGE, [(agent_id, d) for d in self.out_neighbours],
                                  rounds=self.rounds, dt=spec.dt)
        self.receive_links = LinkSet(spec.faults, EDGE,
                                     [(s, agent_id) for s in self.in_neighbours],
                                     rounds=self.rounds, dt=spec.dt)
        self.reorder_delay = [f.reorder_delay for f in self.send_links.faults]
        self.held: dict[int, tuple[zenoh.Publisher, bytes, list[float]]] = {}
        self.buffer: dict[tuple[int, int], dict[int, EdgeMessage]] = {}
        self.lives: dict[int, int] = {}
        self.heard_step: dict[int, int] = {}
        self.counters: Counter[str] = peer.counters
        self.step = self.previous = -1
        self.fixless: frozenset[int] = frozenset()
        #: in-neighbours that missed a round's deadline and have not been heard from since
        self.silent: set[int] = set()
        #: the membership's epoch (the consensus re-based there) and gone in-neighbours
        self.gone: frozenset[int]
        self.epoch, self.gone = 0, frozenset()
        self.started = 0.0
        self.share = ROUND_SHARE * spec.tick if not self.lockstep else float("inf")
        self.round_timeout = float(spec.runtime.round_timeout)
        #: lockstep: whether the world has gone on without this agent's command (the caller
        #: sets it): no neighbour is waited for then, the step ends at once
        self.left_behind: Callable[[], bool] = lambda: False
        self._lives: dict[int, set[int]] = {}
        self._live_generation = -1
        peer.on("edge", self.on_edge, allowed=frozenset(self.in_neighbours))

    # -- the step around the rounds ----------------------------------------------------
    def begin(self, step: int, fixless: frozenset[int], started: float) -> None:
        """A new step: its fixless in-neighbours (not waited for), and when its fix came."""
        # "in step" is judged against the last step this agent ran: if it sat steps out
        # itself (its fixes were lost) it never heard which neighbours sat them out too
        self.previous, self.step, self.started = self.step, step, started
        if self.lockstep and self.previous >= 0 and step > self.previous + EDGE_WINDOW:
            # back from far behind: the neighbours' messages of the steps between were
            # refused as too far ahead, so what was heard says nothing about who is in step
            self.heard_step.clear()
        self.fixless = fixless.intersection(self.in_neighbours)
        for src in self.fixless:  # a neighbour without a fix still counts as in step
            if self._in_step(src):
                self.heard_step[src] = step
        # lockstep: messages of a step this agent sat out (its fix was lost) are not taken
        # in, as in the engine; realtime keeps the last step's, which may still help
        oldest = step if self.lockstep else step - 1
        if self.merges:  # every flooding packet carries items of its own: none is dropped
            oldest = -1
        for key in [key for key in self.buffer if key[0] < oldest]:
            self.counters["unused_skipped_step"] += len(self.buffer.pop(key))

    def _draining(self, step: int) -> bool:
        return not self.lockstep and step >= self.spec.steps and self.last_round > self.rounds

    def rebase(self, epoch: int, gone: frozenset[int]) -> None:
        """A new membership from step ``epoch`` on: the consensus starts afresh there, so
        what the neighbours sent before it (and the memory of it) no longer counts, and a
        gone in-neighbour is counted as the method's stand-in (it adds nothing)."""
        self.epoch, self.gone = epoch, gone.intersection(self.in_neighbours)
        # what is given to a gone out-neighbour is lost: the shares go to those that are there
        self.out_degree = np.array([float(len(set(self.out_neighbours) - gone))])
        self.memory.forget(np.ones((1, len(self.in_neighbours)), dtype=bool))
        for key in [key for key in self.buffer if key[0] < epoch]:
            self.counters["unused_before_rebase"] += len(self.buffer.pop(key))

    def round_allowed(self, step: int, rnd: int) -> bool:
        """Round 0 always runs (it brings the centres); no later one starts past the share
        (after the last step, a draining method's rounds run for :data:`DRAIN_SECONDS`)."""
        if self._draining(step):
            return time.monotonic() < self.started + DRAIN_SECONDS
        if rnd > 0 and self.left_behind():
            self.counters["rounds_cut"] += self.rounds - rnd
            return False
        if rnd > 0 and time.monotonic() >= self.started + self.share:
            self.counters["rounds_cut"] += self.rounds - rnd
            return False
        return True

    def exchange(self, step: int, rnd: int, outgoing: Outgoing) -> Received:
        now = time.monotonic()
        self._send(step, rnd, outgoing)
        if self._draining(step):
            # the run is over: the rounds share the drain's seconds, and each waits out its
            # slot, whoever is awaited. What is in flight (delayed, or relayed by a
            # neighbour) comes in meanwhile; a drain that ended when no neighbour was
            # awaited (all a tick behind, under a delay of a tick) raced through its rounds
            # in 0.4 s and left the farthest origins' last 8 steps unheard (estimate gap 0.2)
            self.peer.pump(self.started + (rnd + 1) / self.last_round * DRAIN_SECONDS,
                           lambda: False)
            return self._received(step, rnd, outgoing)
        slot_end = self.started + (rnd + 1) / self.rounds * self.share
        deadline = min(now + self.round_timeout, max(slot_end, now))
        awaited = self.awaited(step, rnd)
        if not self.peer.pump(deadline,
                              lambda: awaited <= self.buffer.get((step, rnd), {}).keys()
                              or self.left_behind()) and self.lockstep:
            # who did not answer within the round timeout is not waited for again until it
            # is heard from: a stopped or cut-off neighbour costs one timeout, not one a
            # round (realtime rounds end with their slot of the tick anyway)
            self.silent |= awaited - self.buffer.get((step, rnd), {}).keys()
        return self._received(step, rnd, outgoing)

    def newest_centre_sum(self, own: ComplexArray) -> ComplexArray:
        """The sum of the in-neighbours' newest known centres (for steering first)."""
        self._take_in_what_came()
        centres = self.memory.newest_centres(own)
        return sum_in_slot_order(centres[..., None])[..., 0]

    def _take_in_what_came(self) -> None:
        """Offer the buffered messages of earlier steps to the memory (realtime: late ones
        still tell where a neighbour's centre is); this step's wait for their rounds."""
        if self.lockstep:
            return
        for key in sorted(k for k in self.buffer if k[0] < self.step):
            self._offer(self.buffer.pop(key))

    def _offer(self, bucket: dict[int, EdgeMessage]) -> None:
        """Offer a round's messages (values and centre) to the memory, by sender slot; a
        realtime flooding agent keeps every packet for its next round instead."""
        for src, message in bucket.items():
            slot, stamp = self.slot[src], stamp_of(message.step, message.round)
            if self.merges:
                self.packets.setdefault(slot, []).append(message.values[FLOOD])
            else:
                self.memory.offer_slot(self.memory_key(message.round), 0, slot,
                                       message.values, stamp)
            self.memory.offer_slot(CENTRE, 0, slot, {"centre": message.centre}, stamp)

    def _offer_packets(self, step: int, rnd: int) -> None:
        """Every packet that came since the last round, one per neighbour, as this round's."""
        for slot, packets in self.packets.items():
            self.memory.offer_slot(0, 0, slot, {FLOOD: merge_packets(packets)},
                                   stamp_of(step, rnd))
        self.packets.clear()

    # -- sending -------------------------------------------------------------------------
    def _send(self, step: int, rnd: int, outgoing: Outgoing) -> None:
        # a number per agent is sent as a number; vectors and objects (a flooding packet)
        # as they are
        values = {name: (float(value[0]) if value.ndim == 1 and value.dtype != object
                         else value[0]) for name, value in outgoing.values.items()}
        payload = EdgeMessage(self.agent_id, step, rnd, self.life, complex(outgoing.centre[0]),
                              values).encode()
        decisions = self.send_links.decide(step, rnd)
        clock = "lockstep" if self.lockstep else "realtime"
        for index, publisher in enumerate(self.publishers):
            copies = decisions.copies(index, self.reorder_delay[index], clock)
            held = self.held.pop(index, None)
            if self.lockstep and decisions.reordered[index]:
                # one round late: it leaves after this link's next message
                self.held[index] = (publisher, payload, copies)
            else:
                self._put(publisher, payload, copies)
            if held is not None:
                self._put(*held)

    def _put(self, publisher: zenoh.Publisher, payload: bytes, copies: list[float]) -> None:
        sent = self.peer.outbox.send(publisher, payload, copies, "edge")
        self.counters["sent"] += sent
        self.counters["edge_messages_sent"] += sent

    # -- receiving -----------------------------------------------------------------------
    def on_edge(self, message: EdgeMessage, ids: tuple[int, ...]) -> None:
        """File one in-neighbour's message (already validated by the codec)."""
        if ids[1] != self.agent_id:
            self.peer.reject("not_for_me", f"edge to {ids[1]}")
            return
        self.counters["received"] += 1
        src, step, rnd = message.sender, message.step, message.round
        if step > self.spec.steps or (self.step >= 0 and step > self.step + EDGE_WINDOW):
            # a neighbour cannot be this far ahead; bounded memory, no poisoning
            self.peer.reject("future", f"edge for step {step} at step {self.step}")
            return
        if rnd >= self.last_round:
            self.peer.reject("field", f"round {rnd} >= {self.rounds}")
            return
        if step < self.epoch:
            self.counters["unused_before_rebase"] += 1  # sent before the consensus re-based
            return
        if message.life not in self.token_lives().get(src, ()):
            # the sender's liveliness token names its life: a message of another life is
            # a dead process's, or a forgery (authentication keeps forgers out entirely)
            self.peer.reject("life", f"edge from agent {src} of a life without a token")
            return
        if self.verifier is not None and FLOOD in message.values:
            message = self._verified(message)
        known = self.lives.setdefault(src, message.life)
        if known != message.life:
            self._restarted(src, message.life)
        self.heard_step[src] = max(self.heard_step.get(src, -1), step)
        self.silent.discard(src)
        bucket = self.buffer.setdefault((step, rnd), {})
        if src in bucket:
            self.counters["duplicate"] += 1
        bucket[src] = message

    def _verified(self, message: EdgeMessage) -> EdgeMessage:
        """The message without the flooding items whose signature is not their origin's
        (roles on: any agent may relay an item, so only the signature says who made it)."""
        packet = message.values[FLOOD]
        valid = self.verifier.valid(packet.items) if self.verifier is not None else None
        if valid is None or valid.all():
            return message
        self.peer.reject("signature", f"{int((~valid).sum())} flooding items from agent "
                         f"{message.sender} not signed by their origin")
        values = {**message.values, FLOOD: dataclasses.replace(packet, items=packet.items[valid])}
        return dataclasses.replace(message, values=values)

    def _restarted(self, src: int, life: int) -> None:
        log.warning("agent %d: neighbour %d restarted", self.agent_id, src)
        self.counters["neighbour_restarted"] += 1
        self.lives[src] = life
        slots = np.zeros((1, len(self.in_neighbours)), dtype=bool)
        slots[0, self.slot[src]] = True
        self.memory.forget(slots)
        for bucket in self.buffer.values():
            bucket.pop(src, None)
        self.packets.pop(self.slot[src], None)

    def token_lives(self) -> dict[int, set[int]]:
        """In-neighbour -> the lives holding its liveliness token (re-parsed only when
        tokens change)."""
        inbox = self.peer.inbox
        if inbox.generation != self._live_generation:
            lives = self.peer.keys.alive_lives(inbox.alive())
            self._lives = {k: v for k, v in lives.items() if k in self.slot}
            self._live_generation = inbox.generation
        return self._lives

    def live_neighbours(self) -> set[int]:
        """In-neighbours holding a liveliness token."""
        return set(self.token_lives())

    def _in_step(self, src: int) -> bool:
        """Whether ``src`` kept up until the last step this agent ran (else it just joined
        or rejoined, and is not waited for until it has caught up)."""
        return self.previous < 0 or self.heard_step.get(src, -1) >= self.previous

    def awaited(self, step: int, rnd: int) -> set[int]:
        """The in-neighbours round ``(step, rnd)`` waits for: alive, in step, with a fix,
        not silent, and (lockstep) not dropped on purpose by the fault plan."""
        awaited = {src for src in self.live_neighbours()
                   if (step == 0 or self._in_step(src)) and src not in self.fixless
                   and src not in self.silent}
        if self.lockstep and self.receive_links.active:
            on_time = self.receive_links.decide(step, rnd, count=False).on_time
            for src in self.in_neighbours:
                if not on_time[self.slot[src]]:
                    # dropped on purpose: not awaited, yet the sender is in step (a
                    # neighbour silent through a partition is not one that fell behind)
                    self.heard_step[src] = max(self.heard_step.get(src, -1), step)
                    awaited.discard(src)
        return awaited

    def _received(self, step: int, rnd: int, outgoing: Outgoing) -> Received:
        now = stamp_of(step, rnd)
        for key in sorted(k for k in self.buffer if stamp_of(*k) <= now):
            bucket = self.buffer.pop(key)
            if self.lockstep and key != (step, rnd):
                # it came after its round went on without it: as in the engine, unused
                self.counters["late"] += len(bucket)
                continue
            self._offer(bucket)
        if self.merges:
            self._offer_packets(step, rnd)
        received = self.memory.received(outgoing, step, rnd, self.in_degree, self.out_degree)
        self.counters["missing"] += received.missing
        absent = self.gone | self.silent
        if not self.lockstep:
            # realtime: a neighbour not heard for a few steps has stopped (the world names
            # it gone only later); it adds what a gone one adds, not its last values
            absent = absent | {src for src in self.in_neighbours
                               if self.heard_step.get(src, step) < step - QUIET_STEPS}
        if absent and not self.spec.method.shares_measurements:
            # a gone or silent neighbour's last values are stale: it adds what the method's
            # stand-in adds (nothing), not a frozen state
            for name, stand_in in outgoing.stand_in.items():
                values = received.values[name] = received.values[name].copy()
                for src in absent:
                    slot = self.slot[src]
                    values[0, slot] = stand_in[0, min(slot, stand_in.shape[1] - 1)]
        return received
