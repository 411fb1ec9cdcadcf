"""The agent process: one vehicle as a Zenoh peer (``flowswarm agent --id K``).

Each step (SPEC section 8, the note's Table 1):

1. take the newest fix from ``world/fix/K``;
2. :func:`agent.step.begin_step`;
3. ``p`` rounds: publish ``(step, round, tau, eta, centre)`` on
   ``edge/K/<dst>`` for every out-neighbour, collect the same round from every
   in-neighbour (bounded wait; a missing value is replaced by the last one
   known and counted), add them in slot order, :func:`agent.step.consensus_round`;
4. :func:`agent.step.finish_step` and publish the command on ``agent/K/cmd``.

Zenoh callbacks only append raw samples to an :class:`agent.transport.Inbox`;
everything else — decoding, validation, counting — runs on this loop.

With the ``realtime`` clock an agent that cannot keep up degrades instead of
falling ever further behind: before a step it takes in everything waiting and
steps on the *newest* fix; the measurements of the fixes it skipped are folded
into that step (:func:`agent.step.interval_information`, counted as
``intervals_folded``), so no information is lost; and no round after the first
starts later than ``ROUND_SHARE`` of a tick after the fix arrived, so the command
is not late (the rounds left out are counted as ``rounds_cut``).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from agent import codec
from agent.errors import ConfigError
from agent.faults import LinkState
from agent.keys import Keys, default_prefix
from agent.plan import SwarmPlan, plan_swarm
from agent.runconfig import RunConfig, load
from agent.step import (
    AgentState,
    begin_step,
    consensus_round,
    finish_step,
    initial_state,
    interval_information,
    ratio_give_round,
    ratio_take_round,
)
from agent.transport import (
    Endpoints,
    Inbox,
    Outbox,
    Rejections,
    add_endpoint_options,
    endpoints_from_args,
    for_run,
    open_session,
    publisher_options,
)

log = logging.getLogger("flowswarm.agent")

#: How many steps ahead of this agent a neighbour's message may be.
EDGE_WINDOW = 10
#: Realtime: the share of the world's tick after the fix that a step's rounds may take
#: (the command is due by the next tick). Round r waits for its neighbours until the
#: end of its slot, r + 1 of p equal parts of that share; none starts after it.
ROUND_SHARE = 0.8
#: Fixes kept for the next step (a realtime agent folds in those it skipped).
MAX_PENDING_FIXES = 1000


@dataclass
class NeighbourValue:
    step: int
    round: int
    tau: np.ndarray
    eta: np.ndarray | None
    centre: complex
    weight: float = 0.0
    life: int = 0


@dataclass
class AgentNode:
    """The agent's loop state around the pure step functions."""

    config: RunConfig
    plan: SwarmPlan
    agent_id: int
    keys: Keys
    inbox: Inbox = field(default_factory=Inbox)
    outbox: Outbox = field(default_factory=Outbox)
    counters: Counter = field(default_factory=Counter)
    stop_reason: str | None = None
    fixes: dict = field(default_factory=dict)  # step -> fix not yet stepped on
    rounds: dict = field(default_factory=dict)
    last_known: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        params = self.plan.params
        self.in_neighbours = self.plan.graph.in_neighbours[self.agent_id]
        self.out_neighbours = self.plan.graph.out_neighbours[self.agent_id]
        self.allowed = frozenset(self.in_neighbours)
        self.shapes = codec.Shapes(
            channels=params.channels,
            basis=params.basis.size,
            agents=params.agents,
            filter_channels=params.layout.channels,
            consensus=params.consensus,
        )
        self.out_degree = np.array([float(len(self.out_neighbours))])
        self.in_degree = np.array([float(len(self.in_neighbours))])
        self.last_step = self.config.steps
        self.seen_alive: set[int] = set()
        self.life = int.from_bytes(os.urandom(4), "little")
        self.restarted: set[int] = set()  # ratio: neighbours whose running sums restart
        self.baselined: set[int] = set()
        # a new life of an agent that was in the run before (the world's first fix says
        # so): what its neighbours gave the previous life is gone with it
        self.new_life = False
        self.heard_step: dict[int, int] = {}
        # (step, in-neighbours whose fix of that step the world's faults dropped)
        self.no_fix: tuple[int, frozenset[int]] = (-1, frozenset())
        self.taken: dict[int, tuple[int, int]] = {}  # ratio: (step, round) of the sums taken
        self._live: set[int] = set()
        self._live_generation = -1
        self._reject = Rejections(self.counters, log, f"agent {self.agent_id}")
        faults = self.plan.faults
        self.edge_links = {
            dst: LinkState(faults.edge_faults(self.agent_id, dst), faults.seed,
                           (0, self.agent_id, dst))
            for dst in self.out_neighbours
        }
        self.command_link = LinkState(faults.commands, faults.seed, (1, self.agent_id))

    def injected(self) -> dict[str, int]:
        """Faults injected by this agent's sender so far, summed over its links."""
        total: Counter = Counter()
        for link in (*self.edge_links.values(), self.command_link):
            total.update(link.counts)
        return dict(total)

    # -- receiving ------------------------------------------------------------------
    def handle(self, key: str, payload: bytes, current_step: int) -> None:
        parsed = self.keys.parse(key)
        if parsed is None:
            self._reject("key", f"unexpected key {key}")
            return
        kind, ids = parsed
        sender: int | str = "world" if kind in ("fix", "control") else ids[0]
        try:
            message = codec.decode(
                payload, kind, sender, self.shapes,
                allowed_senders=self.allowed if kind == "edge" else None,
            )
        except codec.WireError as error:
            self._reject(error.reason, str(error))
            return
        if kind != "control":  # one stop reaches every agent; sent and received count steps
            self.counters["received"] += 1
        if message["step"] > self.last_step:
            self._reject("future", f"{kind} for step {message['step']} > last step "
                                   f"{self.last_step} of the run")
            return
        if kind == "fix":
            if ids[0] != self.agent_id:
                self._reject("not_for_me", f"fix for agent {ids[0]}")
            elif message["step"] <= current_step:
                self._reject("stale", f"fix for step {message['step']} at step {current_step}")
            else:
                if len(self.fixes) >= MAX_PENDING_FIXES:
                    self.fixes.pop(min(self.fixes))
                    self.counters["fixes_dropped"] += 1
                self.fixes[message["step"]] = message
        elif kind == "edge":
            if ids[1] != self.agent_id:
                self._reject("not_for_me", f"edge to {ids[1]}")
                return
            self._store_edge(message, current_step)
        elif kind == "control" and message["command"] == "stop":
            self.stop_reason = message["reason"] or "stop"

    def _store_edge(self, message: dict, current_step: int) -> None:
        src, step, rnd = message["from"], message["step"], message["round"]
        # the newest fix is where this agent is about to be (it may be catching up)
        reference = max(current_step, max(self.fixes, default=-1))
        if reference >= 0 and step > reference + EDGE_WINDOW:
            # a neighbour cannot be this far ahead of us; bounded memory, no poisoning
            self._reject("future", f"edge for step {step} at step {reference}")
            return
        if rnd >= self.plan.params.rounds:
            self._reject("field", f"round {rnd} >= {self.plan.params.rounds}")
            return
        value = NeighbourValue(step, rnd, message["tau"], message["eta"], message["centre"],
                               message.get("weight", 0.0), message["life"])
        self.heard_step[src] = max(self.heard_step.get(src, -1), step)
        known = self.last_known.get(src)
        if known is not None and known.life != value.life:
            # the neighbour restarted: its old values mean nothing now
            log.warning("agent %d: neighbour %d restarted", self.agent_id, src)
            self.counters["neighbour_restarted"] += 1
            self.restarted.add(src)
            known = None
            self.last_known.pop(src, None)
        if known is None or (step, rnd) > (known.step, known.round):
            self.last_known[src] = value
        if step < current_step:
            self.counters["late"] += 1
            return
        slot = self.rounds.setdefault((step, rnd), {})
        if src in slot:
            self.counters["duplicate"] += 1
        slot[src] = value

    def pump(self, until: float, done, current_step: int) -> bool:
        """Handle incoming samples until ``done()`` or the monotonic deadline ``until``."""
        while True:
            self.outbox.flush()
            if done():
                return True
            if self.stop_reason is not None:
                return False
            remaining = until - time.monotonic()
            if remaining <= 0:
                # out of time: what already waits may still complete the round
                self.catch_up(current_step)
                return done()
            item = self.inbox.get(min(self.outbox.wait_bound(until), 0.5))
            if item is not None:
                self.handle(item[0], item[1], current_step)

    def catch_up(self, current_step: int) -> None:
        """Handle every sample already waiting, without waiting for more."""
        self.outbox.flush()
        for key, payload in self.inbox.drain():
            self.handle(key, payload, current_step)

    def start(self, fix: dict) -> None:
        """Note this process's first fix: a restart (the world says so), or a late start."""
        self.new_life = fix["restarted"]
        if self.new_life:
            log.info("agent %d joins the run at step %d as a restarted process",
                     self.agent_id, fix["step"])
        elif fix["step"] > 0:
            log.info("agent %d joins the run at step %d (it missed the first fixes)",
                     self.agent_id, fix["step"])

    def take_fixes(self) -> tuple[dict, list[dict]]:
        """The newest pending fix, and the older ones this agent will not step on.

        Also notes the in-neighbours without a fix this step (the fix's ``no_fix``):
        they are not waited for now, and still count as in step for the next one.
        """
        newest = max(self.fixes)
        fix = self.fixes.pop(newest)
        skipped = [self.fixes[step] for step in sorted(self.fixes)]
        self.fixes.clear()
        fixless = fix["no_fix"].intersection(self.in_neighbours)
        self.no_fix = (newest, fixless)
        for src in fixless:
            if self.heard_step.get(src, -1) >= newest - 1:
                self.heard_step[src] = newest
        return fix, skipped

    def skipped_information(self, skipped: list[dict]) -> np.ndarray | None:
        """Information of the intervals of skipped fixes (:func:`interval_information`)."""
        usable = [fix for fix in skipped if fix["previous_position"] is not None]
        if not usable:
            return None
        self.counters["intervals_folded"] += len(usable)
        return interval_information(
            self.plan.params,
            np.array([fix["previous_position"] for fix in usable]),
            np.array([fix["position"] for fix in usable]),
            np.array([fix["previous_heading"] for fix in usable]),
            np.array([fix["heading"] for fix in usable]),
        )[None]

    # -- one round ------------------------------------------------------------------
    def note_liveliness(self) -> None:
        """Log neighbours that died or came back (liveliness tokens)."""
        for key, alive in self.inbox.liveliness_changes():
            neighbour = self.keys.alive_index(key)
            if neighbour is None:
                continue
            if neighbour in self.in_neighbours or neighbour in self.out_neighbours:
                if alive and neighbour not in self.seen_alive:
                    self.seen_alive.add(neighbour)
                    continue
                log.warning("agent %d: neighbour %d %s", self.agent_id, neighbour,
                            "is back" if alive else "is gone (liveliness token dropped)")
                self.counters["neighbour_joined" if alive else "neighbour_lost"] += 1

    def awaited(self, step: int) -> set[int]:
        """In-neighbours to wait for in this step: alive, and in step with us.

        One that was silent in the step before (it just joined, or rejoined after
        a crash) is not waited for until it has caught up: waiting would stall
        every step while it synchronises.
        """
        fixless = self.no_fix[1] if self.no_fix[0] == step else frozenset()
        return {
            src for src in self.live_neighbours
            if (step == 0 or self.heard_step.get(src, -1) >= step - 1) and src not in fixless
        }

    @property
    def live_neighbours(self) -> set[int]:
        """In-neighbours holding a liveliness token (re-parsed only when tokens change)."""
        generation = self.inbox.generation
        if generation != self._live_generation:
            self._live = self.keys.alive_indices(self.inbox.alive()) & set(self.in_neighbours)
            self._live_generation = generation
        return self._live

    def running_sums(
        self, step: int, rnd: int, state: AgentState
    ) -> tuple[AgentState, np.ndarray, np.ndarray]:
        """Ratio consensus: each in-neighbour's running sums of this round, else its newest.

        Running sums only grow, so any newer sum is right too (the mass of a
        lost message comes with it); a slot never heard from keeps what was
        already taken (no mass). Returns the state with the baselines ``rho``
        adjusted for restarts, and the sums to take.
        """
        received = state.received[0].copy()
        received_weight = state.received_weight[0].copy()
        this_round = self.rounds.get((step, rnd), {})
        for slot, src in enumerate(self.in_neighbours):
            if src in self.restarted:
                # its running sums start again from zero
                self.restarted.discard(src)
                self.taken.pop(src, None)
                received[slot], received_weight[slot] = 0.0, 0.0
            value = this_round.get(src) or self.last_known.get(src)
            if value is not None and src not in self.baselined:
                self.baselined.add(src)
                if self.new_life:
                    # what this neighbour gave our previous life is gone with it, so
                    # its sums so far are the baseline (an original member that only
                    # missed the first fixes takes them all: that mass is its own)
                    received[slot], received_weight[slot] = value.tau, value.weight
        sums, weights = received.copy(), received_weight.copy()
        for slot, src in enumerate(self.in_neighbours):
            value = this_round.get(src) or self.last_known.get(src)
            if value is None:
                continue
            if (value.step, value.round) < self.taken.get(src, (-1, -1)):
                # a newer sum of this neighbour was taken already (it ran ahead of us):
                # going back to an older one would take mass away
                self.counters["older_sum_ignored"] += 1
                continue
            self.taken[src] = (value.step, value.round)
            sums[slot], weights[slot] = value.tau, value.weight
        state = replace(state, received=received[None], received_weight=received_weight[None])
        return state, sums[None], weights[None]

    def neighbour_values(self, step: int, rnd: int, state: AgentState) -> list[NeighbourValue]:
        """In-neighbour values of this round, in slot order; stand-ins where missing."""
        slot = self.rounds.get((step, rnd), {})
        values = []
        for src in self.in_neighbours:
            value = slot.get(src)
            if value is None:
                self.counters["missing"] += 1
                value = self.last_known.get(src)
                if value is None:
                    # never heard: our own value contributes no disagreement
                    value = NeighbourValue(step, rnd, state.tau[0], state.eta[0] if
                                           state.eta.size else None, state.centre[0])
            values.append(value)
        return values


def _sum(arrays: list[np.ndarray]) -> np.ndarray:
    """Add in slot order, as :func:`agent.consensus.sum_in_slot_order` does."""
    total = arrays[0].copy()
    for value in arrays[1:]:
        total += value
    return total


def run_agent(config: RunConfig, agent_id: int, endpoints: Endpoints) -> int:
    """Run agent ``agent_id`` until the world says stop; returns an exit status."""
    plan = plan_swarm(config)
    if not 0 <= agent_id < config.agents:
        raise ConfigError(f"--id must be in [0, {config.agents - 1}], got {agent_id}")
    runtime = config["runtime"]
    keys = Keys(default_prefix(runtime["run_id"]))
    node = AgentNode(config, plan, agent_id, keys)
    params = plan.params
    realtime = runtime["clock"] == "realtime"
    step_budget = config.tick  # the world's realtime tick
    round_wait = float(runtime["round_timeout"])
    every = config["output"]["metrics_every"]
    steps = config.steps

    interrupted = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: interrupted.set())

    def declare(session):
        # fixes are stamped on arrival: a realtime step's deadline counts from then
        subscribers = [session.declare_subscriber(keys.fix(agent_id),
                                                  node.inbox.stamping_callback),
                       session.declare_subscriber(keys.control, node.inbox.callback)]
        # one subscriber for all in-edges: one callback thread, not one per neighbour;
        # a sender that is not an in-neighbour is rejected (and counted) on receipt
        subscribers.append(
            session.declare_subscriber(keys.edges_to(agent_id), node.inbox.callback)
        )
        # neighbours that die are not waited for; their last values stand in
        subscribers.append(session.liveliness().declare_subscriber(
            keys.alive_role("agent"), node.inbox.liveliness_callback, history=True
        ))
        options = publisher_options(runtime["clock"])
        edges = {
            dst: session.declare_publisher(keys.edge(agent_id, dst), **options)
            for dst in node.out_neighbours
        }
        command = session.declare_publisher(keys.command(agent_id), **options)
        # the world's metrics need every state: never drop one
        state = session.declare_publisher(keys.state(agent_id), **publisher_options("lockstep"))
        return subscribers, edges, command, state

    # do not announce ourselves before every route exists, or the first messages of a
    # lockstep run would be lost. A link that gossip failed to open (seen with
    # authentication, when two peers dial each other at once) is not retried by Zenoh,
    # so after a while the session is opened again
    join_deadline = time.monotonic() + float(runtime["join_timeout"])
    retry_after = min(5.0, float(runtime["join_timeout"]) / 2)
    while True:
        session = open_session(endpoints)
        subscribers, edge_publishers, command_publisher, state_publisher = declare(session)
        attempt_deadline = min(join_deadline, time.monotonic() + retry_after)
        unmatched = [p for p in (*edge_publishers.values(), command_publisher)
                     if not _wait_matching(p, attempt_deadline, interrupted)]
        if not unmatched:
            break
        session.close()
        if time.monotonic() >= join_deadline or interrupted.is_set():
            log.error("agent %d: no subscriber for %s after %.0f s", agent_id,
                      ", ".join(str(p.key_expr) for p in unmatched), runtime["join_timeout"])
            return 3
        log.warning("agent %d: no route yet to %s; opening the session again", agent_id,
                    ", ".join(str(p.key_expr) for p in unmatched))
        node.inbox.reset()  # a token that went away meanwhile must not stay alive
    with session:
        token = session.liveliness().declare_token(keys.alive("agent", agent_id))
        log.info("agent %d ready: in %s, out %s", agent_id, node.in_neighbours,
                 node.out_neighbours)

        state = initial_state(params, 1, slots=len(node.in_neighbours))
        ratio = params.consensus == "ratio"
        current_step = -1
        while node.stop_reason is None and not interrupted.is_set():
            if not node.pump(time.monotonic() + 0.5, lambda: bool(node.fixes), current_step):
                continue
            # whatever queued up meanwhile (a realtime agent that fell behind): take it
            # all in, so the step below is the newest one and not the oldest waiting
            node.catch_up(current_step)
            # the world's next tick comes a tick after the fix came, not after we got to it
            now = time.monotonic()
            started = min(now, node.inbox.last_arrival or now)
            fix, skipped = node.take_fixes()
            step = fix["step"]
            if current_step < 0:
                node.start(fix)
            elif step > current_step + 1:
                node.counters["skipped_steps"] += step - current_step - 1
            current_step = step
            node.rounds = {k: v for k, v in node.rounds.items() if k[0] >= step}
            if fix["previous_position"] is not None and state.step[0] != step - 1:
                # we missed the fix before this one: measure over [step - 1, step] all the
                # same, with the world's copy of that fix
                state = replace(
                    state, step=np.array([step - 1]),
                    position=np.array([fix["previous_position"]]),
                    heading=np.array([fix["previous_heading"]]),
                )
            state = begin_step(
                params, state, step, np.array([fix["position"]]), np.array([fix["heading"]]),
                extra=node.skipped_information(skipped),
            )
            centres = None
            # realtime: the command is due before the world's next tick, so the rounds
            # get a share of the step and those that do not fit are left out (counted)
            rounds_share = ROUND_SHARE * step_budget if realtime else float("inf")
            for rnd in range(params.rounds):
                if rnd > 0 and time.monotonic() >= started + rounds_share:
                    node.counters["rounds_cut"] += params.rounds - rnd
                    break
                # a slow round leaves the later ones less waiting, not the command late
                slot_end = started + (rnd + 1) / params.rounds * rounds_share
                if ratio:
                    state = ratio_give_round(params, state, node.out_degree)
                    payload = codec.encode(
                        "edge", agent_id, step, round=rnd, tau=state.sent[0],
                        weight=float(state.sent_weight[0]), centre=complex(state.centre[0]),
                        life=node.life,
                    )
                else:
                    payload = codec.encode(
                        "edge", agent_id, step, round=rnd, tau=state.tau[0], eta=state.eta[0],
                        centre=complex(state.centre[0]), life=node.life,
                    )
                sim_time = step * config.dt
                for dst, publisher in edge_publishers.items():
                    cut = plan.faults.cut(agent_id, dst, sim_time)
                    delays = node.edge_links[dst].decide(cut)
                    node.counters["sent"] += node.outbox.send(publisher, payload, delays)
                node.note_liveliness()
                node.pump(
                    min(time.monotonic() + round_wait, max(slot_end, time.monotonic())),
                    lambda s=step, r=rnd: node.awaited(s)
                    <= node.rounds.get((s, r), {}).keys(),
                    current_step,
                )
                values = node.neighbour_values(step, rnd, state)
                if rnd == 0:
                    centres = [v.centre for v in values]
                if ratio:
                    state, incoming, incoming_weight = node.running_sums(step, rnd, state)
                    state = ratio_take_round(
                        params, state, incoming, incoming_weight, node.out_degree
                    )
                else:
                    state = consensus_round(
                        params, state,
                        _sum([v.tau for v in values])[None], _sum([v.eta for v in values])[None],
                        node.in_degree,
                    )
            centre_sum = np.array([_sum([np.array(c) for c in centres])])
            state, command = finish_step(params, state, centre_sum, node.in_degree)
            node.counters["sent"] += node.outbox.send(
                command_publisher, codec.encode("cmd", agent_id, step, u=float(command[0])),
                node.command_link.decide(),
            )
            if step % every == 0 or step >= steps:
                _publish_state(state_publisher, node, state, step, final=False)
        if node.stop_reason is not None:
            log.info("agent %d stopping: %s", agent_id, node.stop_reason)
        node.counters["dropped"] += node.inbox.overflow
        _publish_state(state_publisher, node, state, max(current_step, 0), final=True)
        time.sleep(0.2)  # let the final state leave before the session closes
        token.undeclare()
        for subscriber in subscribers:
            subscriber.undeclare()
    return 0 if node.stop_reason is not None else 130


def _wait_matching(publisher, deadline: float, interrupted: threading.Event) -> bool:
    """Wait until ``publisher`` has a matching subscriber; ``False`` at the deadline."""
    while not publisher.matching_status.matching:
        if time.monotonic() > deadline or interrupted.is_set():
            return False
        time.sleep(0.01)
    return True


def _publish_state(publisher, node: AgentNode, state: AgentState, step: int, final: bool) -> None:
    layout = node.plan.params.layout
    node.counters["sent"] += 1  # before the counters go out: the final state counts itself
    publisher.put(
        codec.encode(
            "state", node.agent_id, step, estimate=state.estimate[0],
            centre=complex(state.centre[0]), tau=state.tau[0, : layout.channels],
            counters={**node.counters, **node.injected()}, final=final,
        )
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flowswarm agent", description="one vehicle of the swarm, as a Zenoh peer"
    )
    parser.add_argument("--id", type=int, required=True, dest="agent_id", help="agent index K")
    add_run_arguments(parser)
    add_endpoint_options(parser)
    return parser


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="fig2", help="preset or TOML run file")
    parser.add_argument("--agents", type=int)
    parser.add_argument("--duration", type=float)
    parser.add_argument("--seed", type=int)
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.KEY=VALUE")
    parser.add_argument("--log", type=Path, help="log file (default: standard error)")


def setup_logging(path: Path | None) -> None:
    handler = logging.FileHandler(path) if path else logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    root = logging.getLogger("flowswarm")
    root.handlers[:] = [handler]
    root.setLevel(logging.INFO)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.log)
    try:
        config = load(args.scenario, args.overrides, agents=args.agents,
                      duration=args.duration, seed=args.seed)
        endpoints = for_run(endpoints_from_args(args), config)
        return run_agent(config, args.agent_id, endpoints)
    except (ValueError, ArithmeticError, OSError) as error:
        if args.log:
            log.error("%s", error)
        print(f"flowswarm agent: error: {error}", file=sys.stderr)
        return 2
