"""The agent process: one vehicle as a Zenoh peer (``flowswarm agent --id K``).

The process joins the run (:mod:`agent.join`: its run description checked
against the world's, its index claimed, its routes up), then loops: wait for
the newest fix on ``world/fix/K``, run the step driver
(:func:`agent.step.run_step`) over a :class:`agent.zenoh_exchange.ZenohExchange`,
publish the command on ``agent/K/cmd`` and, every ``output.metrics_every``
steps, its state.

A realtime agent that cannot keep up degrades instead of falling further
behind: it steps on the newest fix waiting and folds the measurements of the
fixes it skipped into that step (``intervals_folded``); its rounds fit into a
share of the tick (``rounds_cut``). An agent whose world is gone for
``runtime.world_timeout`` says so and exits with status 4.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import cast

import numpy as np

from agent.arrays import AnyArray, FloatArray
from agent.codec import (
    MAX_EARLIER,
    MEASURED_BITS,
    RUN_COMPLETE,
    CommandMessage,
    ControlMessage,
    FixMessage,
    StateMessage,
)
from agent.errors import ConfigError
from agent.faults import COMMAND, LinkSet
from agent.flooding import FloodingConsensus
from agent.join import JoinedSession, join, rival_lives, started_before
from agent.keys import default_prefix
from agent.prediction import in_flight_turn_rates
from agent.signing import load_signer, load_verifier
from agent.snapshot import ask_neighbours
from agent.spec import RunSpec
from agent.step import (
    AgentState,
    Fix,
    initial_state,
    interval_information,
    run_realtime_step,
    run_step,
)
from agent.transport import Endpoints
from agent.zenoh_exchange import ZenohExchange

log = logging.getLogger("flowswarm.agent")

#: Steps an agent back from away asks its neighbours for a filter snapshot before it
#: goes on with its own (each ask waits at most ``agent.snapshot.ASK_TIMEOUT``).
SNAPSHOT_TRIES = 5
#: Steps a restarted flooding agent names its earlier life's items to the world.
RESTART_NAMING = 50

#: Fixes kept for the next step (a realtime agent folds in those it skipped).
MAX_PENDING_FIXES = 1000
#: Most steps a realtime agent predicts its vehicle ahead (agent.prediction; the engine
#: held the formation with commands up to 8 steps late).
MAX_LEAD = 8
#: Commands remembered with their send times, for the prediction.
SENT_KEPT = 32
#: Exit statuses: the world said stop / bad input / could not join / world lost / signal.
EXIT_DONE, EXIT_USAGE, EXIT_JOIN, EXIT_WORLD_LOST, EXIT_INTERRUPTED = 0, 2, 3, 4, 130


@dataclass
class FixIntake:
    """Fixes waiting to be stepped on, and the world's stop."""

    agent_id: int
    last_step: int
    counters: Counter[str]
    pending: dict[int, FixMessage] = field(default_factory=dict)
    current: int = -1
    stop_reason: str | None = None

    def on_fix(self, message: FixMessage, ids: tuple[int, ...],
               reject: Callable[[str, str], None]) -> None:
        if ids[0] != self.agent_id:
            reject("not_for_me", f"fix for agent {ids[0]}")
        elif message.step > self.last_step:
            reject("future", f"fix for step {message.step} > last step {self.last_step}")
        elif message.step <= self.current:
            reject("stale", f"fix for step {message.step} at step {self.current}")
        else:
            self.counters["received"] += 1
            if len(self.pending) >= MAX_PENDING_FIXES:
                self.pending.pop(min(self.pending))
                self.counters["fixes_dropped"] += 1
            self.pending[message.step] = message

    def on_control(self, message: ControlMessage, ids: tuple[int, ...]) -> None:
        self.stop_reason = message.reason or "stop"

    def left_behind(self) -> bool:
        """Lockstep: a fix two or more steps past the one being stepped on is waiting. The
        world sends step ``t + 1`` once it has every command it waits for of ``t``, and the
        neighbours wait for this agent's rounds, so it is that far ahead only if it went
        on without this agent (it was stopped, or cut off)."""
        return bool(self.pending) and max(self.pending) >= self.current + 2

    def take(self) -> tuple[FixMessage, list[FixMessage]]:
        """The newest pending fix, and the older ones this agent will not step on."""
        newest = max(self.pending)
        fix = self.pending.pop(newest)
        skipped = [self.pending[step] for step in sorted(self.pending)]
        self.pending.clear()
        if self.current >= 0 and fix.step > self.current + 1:
            self.counters["skipped_steps"] += fix.step - self.current - 1
        self.current = fix.step
        return fix, skipped


def folded_information(spec: RunSpec, state: AgentState,
                       skipped: list[FixMessage]) -> FloatArray | None:
    """The measurements of skipped fixes' intervals, to fold into this step (``(1, d)``)."""
    usable = [fix for fix in skipped if fix.previous_position is not None]
    # flooding shares items, not channels: a skipped interval is not folded in (its origin
    # made no item of it)
    if not usable or spec.estimator.measurement == "direct" or \
            spec.method.shares_measurements:
        return None
    return interval_information(
        spec, np.array([f.previous_position for f in usable]),
        np.array([f.position for f in usable]), np.array([f.previous_heading for f in usable]),
        np.array([f.heading for f in usable]), float(state.variance[0]),
    )[None]


def as_fix(message: FixMessage, agents: int, rebase: bool = False) -> Fix:
    """The step driver's view of one fix message of a run of ``agents``: its membership
    (the agents not gone), and whether the consensus re-bases at it."""
    def one(value: complex | float | None) -> AnyArray | None:
        return None if value is None else np.array([value])

    return Fix(np.array([message.position]), np.array([message.heading]),
               one(message.previous_position), one(message.previous_heading), one(message.flow),
               rebase=rebase, members=agents - len(message.gone))


class AgentLoop:
    """The agent's steps: fixes in, rounds, commands and states out."""

    def __init__(self, spec: RunSpec, agent_id: int, joined: JoinedSession) -> None:
        self.spec, self.agent_id, self.joined = spec, agent_id, joined
        peer = joined.peer
        self.intake = FixIntake(agent_id, spec.steps, peer.counters)
        peer.on("fix", lambda m, ids: self.intake.on_fix(m, ids, peer.reject))
        peer.on("control", self.intake.on_control)
        self.exchange = ZenohExchange(spec, agent_id, peer, joined.edge_publishers,
                                      joined.life)
        if spec.runtime.clock == "lockstep":
            self.exchange.left_behind = self.intake.left_behind
        self.commands = LinkSet(spec.faults, COMMAND, [(agent_id, -1)])
        self.state = initial_state(spec, np.array([agent_id]), len(self.exchange.in_neighbours))
        self.interrupted = threading.Event()
        self.sent: deque[tuple[float, float]] = deque(maxlen=SENT_KEPT)
        self.step_begun, self.steer_time = 0.0, 0.0
        # realtime: the command goes out as soon as the fix is in (run_realtime_step)
        self.realtime = spec.runtime.clock == "realtime"
        self.metrics_every = int(spec.output.metrics_every)
        #: flooding: steps whose item this agent made, until the world confirms a command
        #: that named them
        self.unconfirmed: set[int] = set()
        #: steps left to ask the neighbours for a filter snapshot (``adopt_snapshot``)
        self.snapshot_tries = 0
        #: flooding, restarted: the first step of this process (its earlier life's items
        #: come before), named to the world for RESTART_NAMING steps (``name_earlier_life``)
        self.earlier_life_until: int | None = None
        self.naming_left = 0

    def run(self) -> int:
        """Step until the world says stop; returns the exit status."""
        peer, intake = self.joined.peer, self.intake
        while intake.stop_reason is None and not self.interrupted.is_set():
            rivals = rival_lives(self.joined, self.agent_id)
            if any(started_before(rival, self.joined.life) for rival in rivals):
                log.error("agent %d is refused: another process already runs agent %d "
                          "(it started first and goes on; this one stops)", self.agent_id,
                          self.agent_id)
                return EXIT_USAGE
            if self.joined.world_lost():
                log.error("agent %d: the world is gone (no liveliness token for %.0f s); "
                          "exiting", self.agent_id, self.spec.runtime.world_timeout)
                self.publish_state(final=True)
                return EXIT_WORLD_LOST
            if not peer.pump(time.monotonic() + 0.5,
                             lambda: bool(intake.pending) or intake.stop_reason is not None):
                continue
            peer.drain()  # an agent that fell behind steps on the newest fix waiting
            if intake.pending and intake.stop_reason is None:
                self.step()
        if intake.stop_reason == RUN_COMPLETE and self.spec.method.drain_rounds and \
                intake.pending and max(intake.pending) >= self.spec.steps and \
                not self.interrupted.is_set():
            # the world's stop overtook this agent's last fix (it ran a few steps behind):
            # the last step still runs, so that what it measured is relayed and it drains
            # with the others (without it, one laggard's last items were never sent and
            # the run ended with an estimate gap of 0.02-0.04 at speed 10)
            self.step()
        if intake.stop_reason is not None:
            log.info("agent %d stopping: %s", self.agent_id, intake.stop_reason)
        self.publish_state(final=True)
        return EXIT_DONE if intake.stop_reason is not None else EXIT_INTERRUPTED

    def step(self) -> None:
        peer = self.joined.peer
        arrived = peer.inbox.last_arrival or time.monotonic()
        started = min(time.monotonic(), arrived)  # the next tick counts from the fix
        first = self.intake.current < 0
        fix, skipped = self.intake.take()
        self.confirmed(fix.commanded)
        rebase = self.rebase(fix)
        if first:
            self.note_first(fix)
        if first and fix.restarted:
            # only a restart: a stopped and continued PI agent that took a neighbour's
            # filter measured worse than one that kept its own (docs/method.md 7d)
            self.snapshot_tries = SNAPSHOT_TRIES
        if self.snapshot_tries:
            # just back, the neighbours' queryables may not be routed to it yet: next step
            self.snapshot_tries = 0 if self.adopt_snapshot(fix) else self.snapshot_tries - 1
        else:
            self.publish_skipped_states(fix.step)
        extra = folded_information(self.spec, self.state, skipped)
        if extra is not None:
            peer.counters["intervals_folded"] += len(skipped)
        self.exchange.begin(fix.step, fix.no_fix, started)
        realtime = self.realtime
        # ticks the world will be ahead of this fix when the command reaches it (it waited,
        # and computing the command takes time too): the command takes effect that late
        self.step_begun = time.monotonic()
        lead = min(int((self.step_begun + self.steer_time - started) / self.spec.tick),
                   MAX_LEAD) if realtime else 0
        if lead:
            peer.counters["steps_predicted"] += lead
        if self.earlier_life_until is not None:  # before the command goes out (realtime)
            self.name_earlier_life()
        step_fix = as_fix(fix, self.spec.agents, rebase)
        if realtime:
            result = run_realtime_step(
                self.spec, self.state, fix.step, step_fix, self.exchange,
                lambda u: self.send_command(fix.step, u), extra, lead=lead,
                held=in_flight_turn_rates(self.sent, started, self.spec.tick, lead)
                if lead else None)
        else:
            result = run_step(self.spec, self.state, fix.step, step_fix, self.exchange, extra)
        self.state = result.state
        method = self.spec.method
        if not method.cumulative and self.joined.snapshots is not None:
            self.joined.snapshots.hold(fix.step, self.state.information[0],
                                       self.state.vector[0], self.state.consensus.tau[0])
        # (the method that shares measurements is flooding)
        if not method.shares_measurements or cast(
                FloodingConsensus, method).newest_own_item(self.state.consensus)[0] == fix.step:
            self.unconfirmed.add(fix.step)  # its measurement of this step exists
        if result.missing and self.spec.method.needs_every_round:
            # a finite-time average with a value missing is not exact: counted, and said
            peer.counters["inexact_average_steps"] += 1
        if not realtime:
            self.send_command(fix.step, result.command)
        if fix.step % self.metrics_every == 0 or fix.step >= self.spec.steps:
            self.publish_state(final=False)

    def rebase(self, fix: FixMessage) -> bool:
        """A fix announcing a new membership epoch: the exchange counts gone neighbours as
        the method's stand-in, and the consensus state starts afresh where the method needs
        it (``rebase_all``: every agent, at the epoch everyone knows) or where this agent
        was away itself and its state is one of running totals (they no longer match the
        others'). Flooding holds measurements, not a consensus state, and needs none of
        it."""
        if fix.epoch == self.exchange.epoch and \
                fix.gone.intersection(self.exchange.in_neighbours) == self.exchange.gone:
            return False  # (the exchange keeps only its in-neighbours of the gone)
        self.exchange.rebase(fix.epoch, fix.gone)
        method, last = self.spec.method, int(self.state.step[0])
        if method.shares_measurements or last < 0:
            return False  # a process's first step starts afresh anyway
        if not (method.rebase_all or (fix.step > last + 1 and method.cumulative)):
            # a PI tracker that was away keeps its tau and eta: started afresh at its own
            # measurement, its disagreement with the others ran through every neighbour's
            # filter (measured: a realtime 20 s stall ended 2.1-4.1 times the centralized
            # error, 1.2 kept; docs/method.md 7d)
            return False
        log.info("agent %d: consensus re-based at step %d (gone: %s)", self.agent_id,
                 fix.step, sorted(fix.gone) or "none")
        self.joined.peer.counters["rebased"] += 1
        self.state = replace(self.state, consensus=self.spec.method.initial(
            1, len(self.exchange.in_neighbours), self.spec.channels,
            agents=np.array([self.agent_id])))
        return True

    def adopt_snapshot(self, fix: FixMessage) -> bool:
        """A restarted PI agent starts from the newest filter among its in-neighbours'
        (:mod:`agent.snapshot`): what the swarm measured before is in their ``I``, not in
        its prior. Cumulative methods rebuild ``I`` every step.
        Returns whether it is done (taken, or nothing to take)."""
        if self.spec.method.cumulative or self.joined.snapshots is None:
            return True
        peer = self.joined.peer
        # every in-neighbour: one the world still lists as gone may be back already
        snapshot = ask_neighbours(self.joined.session, peer.keys, peer.shapes,
                                  list(self.exchange.in_neighbours), peer.reject)
        if snapshot is None:
            if self.snapshot_tries <= 1:
                peer.counters["snapshot_missing"] += 1
                log.warning("agent %d: no neighbour's filter snapshot came in %d steps; it "
                            "goes on with its own", self.agent_id, SNAPSHOT_TRIES)
            return False
        self.state = replace(self.state, information=snapshot.information[None].copy(),
                             vector=snapshot.vector[None].copy())
        if snapshot.tau is not None and not bool(self.state.started[0]):
            # its tracker starts at the neighbour's tau, near the network mean: started at
            # its own first measurement, the swarm's tracked mean would carry that one
            # measurement's difference from the mean for the PI's lag, into every I
            # (measured, realtime crash: worst/centralized 1.74 twice)
            self.state = replace(self.state, started=np.ones(1, dtype=bool),
                                 consensus=replace(self.state.consensus,
                                                   tau=snapshot.tau[None].copy()))
        peer.counters["snapshot_adopted"] += 1
        log.info("agent %d: took agent %d's filter of step %d at step %d", self.agent_id,
                 snapshot.sender, snapshot.step, fix.step)
        return True

    def send_command(self, step: int, command: FloatArray) -> None:
        peer = self.joined.peer
        copies = self.commands.decide(step).copies(0, 0.0, self.spec.runtime.clock)
        # a running mean of how long a command takes from the step's start to leaving
        self.steer_time += 0.2 * (time.monotonic() - self.step_begun - self.steer_time)
        if copies:  # when the world will have it (a lost command it never has)
            self.sent.append((time.monotonic() + min(copies), float(command[0])))
        peer.counters["sent"] += peer.outbox.send(
            self.joined.command_publisher,
            CommandMessage(self.agent_id, step, float(command[0]),
                           *self.measured_steps(step)).encode(), copies, "cmd")

    def measured_steps(self, step: int) -> tuple[int | None, tuple[int, ...]]:
        """The steps this agent measured (flooding: made an item of) that the world has not
        confirmed (its fixes' ``commanded``), as a command of ``step`` names them: bits of
        the last :data:`MEASURED_BITS` steps and a list of older ones. Named until
        confirmed, so a command lost on a link that came back after an outage loses
        nothing, and the centralized filter counts only what was measured."""
        recent = [s for s in self.unconfirmed if 0 <= step - s < MEASURED_BITS]
        earlier = sorted(s for s in self.unconfirmed if step - s >= MEASURED_BITS)
        return sum(1 << (step - s) for s in recent), tuple(earlier[-MAX_EARLIER:])

    def confirmed(self, commanded: int | None) -> None:
        """The world has the commands up to step ``commanded``: what they named is counted
        (a command names every step measured before it)."""
        if commanded is not None and self.unconfirmed:
            self.unconfirmed = {s for s in self.unconfirmed if s >= commanded}

    def name_earlier_life(self) -> None:
        """A restarted flooding agent names its earlier life's last items to the world: the
        killed process made them and its neighbours hold them, but the commands that would
        have named them may never have gone out, so the centralized filter would lack them.
        The items are learnt from the neighbours' resends, so it names what it holds, every
        step for :data:`RESTART_NAMING` steps (the world counts each item once)."""
        table = self.state.consensus.table
        held = np.flatnonzero(table.exists[self.agent_id, : self.earlier_life_until])
        self.unconfirmed.update(int(s) for s in held[-MAX_EARLIER:])
        self.naming_left -= 1
        if self.naming_left <= 0:
            self.earlier_life_until = None

    def note_first(self, fix: FixMessage) -> None:
        """A restarted process (the world says so) or a late start, noted once."""
        if fix.restarted and self.spec.method.shares_measurements:
            self.earlier_life_until, self.naming_left = fix.step, RESTART_NAMING
        if fix.restarted:
            log.info("agent %d joins the run at step %d as a restarted process",
                     self.agent_id, fix.step)
            # (ratio: the neighbours' sums so far are a base), unless the whole swarm
            # re-bases at this very step (then everyone starts from nothing alike)
            if fix.epoch != fix.step:
                self.state = replace(self.state, consensus=self.spec.method.restarted(
                    self.state.consensus))
        elif fix.step > 0:
            log.info("agent %d joins the run at step %d (it missed the first fixes)",
                     self.agent_id, fix.step)

    def publish_skipped_states(self, step: int) -> None:
        """The estimate held through the recorded steps this agent did not run (its fix
        lost, or skipped to catch up), stamped with those steps: what the engine records
        for an agent that sat a step out."""
        last = int(self.state.step[0])
        for skipped in range(last + 1, step):
            if skipped % self.metrics_every == 0:
                self.publish_state(final=False, step=skipped)

    def publish_state(self, final: bool, step: int | None = None) -> None:
        peer, state = self.joined.peer, self.state
        peer.counters["sent"] += 1  # before the counters go out: the state counts itself
        peer.counters["dropped"] = peer.inbox.overflow
        peer.counters["estimate_held"] = int(state.held[0])
        injected: Counter[str] = Counter()
        for links in (self.exchange.send_links, self.commands):
            injected.update(links.counts)
        average = self.spec.method.average(state.consensus)[0, : self.spec.layout.channels]
        stamp = max(int(state.step[0]), 0) if step is None else step
        payload = StateMessage(
            self.agent_id, stamp, state.estimate[0], complex(state.centre[0]), average,
            {**peer.counters, **peer.outbox.bytes_sent, **injected}, final,
            *(self.measured_steps(stamp) if final else (None, ())),
        ).encode()
        publisher = self.joined.state_publisher
        if final and self.joined.final_state_publisher is not None:
            publisher = self.joined.final_state_publisher
        peer.outbox.put(publisher, payload, "state")


def run_agent(spec: RunSpec, agent_id: int, endpoints: Endpoints) -> int:
    """Run agent ``agent_id`` until the world says stop; returns an exit status."""
    if not 0 <= agent_id < spec.agents:
        raise ConfigError(f"--id must be in [0, {spec.agents - 1}], got {agent_id}")
    if not spec.method.in_processes:
        raise ConfigError("consensus.method = centralized is a baseline of the in-process "
                          "engine (flowswarm sim); agent processes run pi, ratio, finite_time or "
                          "flooding")
    interrupted = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: interrupted.set())
    verifier = None
    if spec.roles:  # for_run checked that the configuration is this agent's role file
        if endpoints.config_file is None:
            raise ConfigError("roles on: this agent has no role file (--zenoh-config)")
        folder, prefix = endpoints.config_file.parent, default_prefix(spec.runtime.run_id)
        spec = spec.signed_by(load_signer(folder, agent_id, prefix))
        verifier = load_verifier(folder, spec.agents, prefix)
    joined = join(spec, agent_id, endpoints, interrupted)
    if joined is None:
        return EXIT_INTERRUPTED if interrupted.is_set() else EXIT_JOIN
    with joined:
        loop = AgentLoop(spec, agent_id, joined)
        loop.exchange.verifier = verifier
        loop.interrupted = interrupted
        log.info("agent %d ready: in %s, out %s", agent_id, loop.exchange.in_neighbours,
                 loop.exchange.out_neighbours)
        return loop.run()
