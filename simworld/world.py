"""The world process (``flowswarm world``): truth, GPS, the run's description and outputs.

- answers ``world/run`` with its run description, so that every agent can
  check that it runs the same run before step 0;
- waits until every agent has announced itself (liveliness), naming the
  missing ones and any index claimed twice when ``runtime.join_timeout`` passes;
- each step publishes agent ``k``'s noisy fix on ``world/fix/<k>`` and
  integrates the truth with each agent's newest command held constant;
- ``lockstep``: step ``t + 1`` starts when every agent owed a command for step
  ``t`` has sent it (the fault plan's dropped fixes and commands are not
  waited for; ``runtime.step_timeout`` bounds the rest: counted, logged);
  ``realtime``: steps tick at ``runtime.rate * runtime.speed`` per second;
- runs the centralized filter on the very fixes it sent and publishes its
  estimate with the truth; gathers the agents' states; writes
  ``summary.json`` and ``timeseries.npz`` with the engine's
  :class:`simworld.recorder.Recorder`, partially as it goes and marked
  ``"complete": false`` when the run is interrupted.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from pathlib import Path

import numpy as np

from agent import __version__, codec
from agent.codec import RUN_COMPLETE, ControlMessage, FixMessage, RunMessage, TruthMessage
from agent.faults import COMMAND, FIX, LinkSet
from agent.incidents import injected_incidents
from agent.information import CentralizedFilter
from agent.join import new_life
from agent.keys import Keys, default_prefix
from agent.peer import Peer
from agent.spec import RunSpec, dump
from agent.step import Fix, begin_step, initial_state
from agent.transport import (
    Endpoints,
    configured_mode,
    listening_on,
    open_session,
    publisher_options,
    undeclare_all,
)
from simworld.acknowledged import Acknowledged
from simworld.progress import ProgressLine
from simworld.rundir import prepare_run_dir, write_atomically
from simworld.truth import Truth, build_flow
from simworld.world_outputs import Outputs
from simworld.world_state import WorldState

log = logging.getLogger("flowswarm.world")

#: The file of its run directory where the world writes the endpoints it listens on.
ENDPOINTS_FILE = "world.endpoints"
#: realtime: an agent whose newest command is this many seconds old no longer takes part
#: in the membership the fixes announce (no incident: a stall is one after
#: ``runtime.step_timeout``); the others stop counting it at once rather than after that
QUIET_SECONDS = 1.0
#: Exit statuses: done / agents missing or run aborted / interrupted.
EXIT_DONE, EXIT_ABORTED, EXIT_INTERRUPTED = 0, 3, 130


class RunAbortedError(RuntimeError):
    """The run could not go on (agents missing, interrupted)."""


class WorldPeer:
    """The world's session: its subscribers, publishers, queryable and token."""

    def __init__(self, session, spec: RunSpec, keys: Keys, state: WorldState) -> None:
        self.session, self.keys, n = session, keys, spec.agents
        self.state = state
        peer = self.peer = Peer(keys, codec.Shapes.of(spec), "world", log)
        state.peer = peer
        peer.on("cmd", state.on_command)
        peer.on("state", state.on_state)
        reply = RunMessage(__version__, spec.shared_dict()).encode()
        state.life = new_life()
        self.declared = [
            session.declare_subscriber(keys.all_commands, peer.inbox.callback),
            session.declare_subscriber(keys.all_states, peer.inbox.callback),
            session.liveliness().declare_subscriber(keys.alive_role("agent"),
                                                    peer.inbox.liveliness_callback,
                                                    history=True),
            # another world on this run id would fly the same agents: both must stop
            session.liveliness().declare_subscriber(keys.alive_role("world"),
                                                    peer.inbox.liveliness_callback,
                                                    history=True),
            session.declare_queryable(keys.run, lambda query: query.reply(keys.run, reply)),
        ]
        options = publisher_options(spec.runtime.clock)
        self.fixes = [session.declare_publisher(keys.fix(k), **options) for k in range(n)]
        self.truth = session.declare_publisher(keys.truth)
        self.control = session.declare_publisher(keys.control, **publisher_options("lockstep"))
        self.declared.append(session.liveliness().declare_token(
            keys.alive("world", 0, state.life)))

    def stop(self, step: int, reason: str) -> None:
        self.peer.outbox.put(self.control, ControlMessage(step, "stop", reason).encode(),
                             "control")

    def close(self) -> None:
        """Undeclare everything this peer declared (its session closes after it)."""
        undeclare_all([*self.declared, *self.fixes, self.truth, self.control])


def wait_for_agents(peer: WorldPeer, spec: RunSpec, interrupted: threading.Event) -> None:
    """Until every agent holds a token; else :class:`RunAbortedError` naming who is missing."""
    timeout = float(spec.runtime.join_timeout)
    deadline = time.monotonic() + timeout
    keys, wanted = peer.keys, set(range(spec.agents))
    ready: dict[int, set[int]] = {}
    while time.monotonic() < deadline:
        if interrupted.is_set():
            raise RunAbortedError("interrupted")
        peer.state.note_join_changes()
        check_rivals(peer.state, 0)
        ready = keys.alive_lives(_tokens(peer.session, keys.alive_role("agent")))
        if set(ready) >= wanted:
            return
        time.sleep(0.1)
    claimed = keys.claim_lives(_tokens(peer.session, keys.all_claims))
    absent = sorted(wanted - set(claimed) - set(ready))
    waiting = sorted((wanted & set(claimed)) - set(ready))
    parts = []
    if absent:
        parts.append(f"agents {absent} did not announce themselves within {timeout:.0f} s "
                     f"({len(ready)} of {spec.agents} are up); an agent whose run description "
                     "differs from this world's refuses itself: see its log")
    if waiting:
        parts.append(f"agents {waiting} joined but are not ready: they wait for routes to "
                     "their neighbours")
    raise RunAbortedError("; ".join(parts))


def check_rivals(state: WorldState, step: int) -> None:
    """Another world on this run id: refused, and the run aborted (it would fly the same
    agents, or none)."""
    rivals = state.rival_worlds()
    if rivals:
        detail = (f"another world (life {min(rivals):08x}) serves this run id; give each run "
                  "its own runtime.run_id")
        state.incidents.add("refused", step, detail)
        raise RunAbortedError(detail)


def wait_for_viewer(peer: WorldPeer, timeout: float, interrupted: threading.Event) -> bool:
    """Until a viewer peer (``flowswarm viz``) holds its token, at most ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not interrupted.is_set():
        if _tokens(peer.session, peer.keys.alive_role("viz")):
            return True
        time.sleep(0.1)
    log.warning("no viewer after %.0f s; running without it", timeout)
    return False


def _tokens(session, pattern: str) -> list[str]:
    return [str(r.ok.key_expr) for r in session.liveliness().get(pattern, timeout=2.0)
            if r.ok is not None]


def _fix_messages(step: int, t: float, fix: Fix, state: WorldState, no_fix: list[int]):
    for k in range(len(fix.position)):
        yield k, FixMessage(
            step, t, complex(fix.position[k]), float(fix.heading[k]),
            None if fix.previous_position is None else complex(fix.previous_position[k]),
            None if fix.previous_heading is None else float(fix.previous_heading[k]),
            bool(state.left[k]), frozenset(no_fix),
            None if fix.flow is None else complex(fix.flow[k]),
            int(state.command_step[k]),
            state.gone, state.epoch,
        ).encode()


class WorldLoop:
    """The world's steps: fixes out, commands in, the truth forward."""

    def __init__(self, spec: RunSpec, peer: WorldPeer, state: WorldState, outputs: Outputs,
                 progress: bool) -> None:
        self.spec, self.peer, self.state, self.outputs = spec, peer, state, outputs
        n = spec.agents
        self.truth = Truth(spec, outputs.flow)
        self.fix_links = LinkSet(spec.faults, FIX, [(-1, k) for k in range(n)])
        self.command_links = LinkSet(spec.faults, COMMAND, [(k, -1) for k in range(n)])
        # forms every agent's filter input from the fixes, as the agents do
        self.observer = initial_state(spec, np.arange(n), slots=0)
        self.centralized = CentralizedFilter.start(spec.layout, spec.prior_information)
        self.acknowledged = Acknowledged(n, spec.method)
        self.line = ProgressLine(f"world {spec.scenario}") if progress else None
        self.next_tick = time.monotonic()

    def step(self, step: int) -> None:
        spec, state, peer = self.spec, self.state, self.peer
        state.current_step = step
        state.note_liveliness()
        check_rivals(state, step)
        self.await_someone(step)
        state.note_membership(step)
        fix = self.truth.fixes()
        sent = self.fix_links.decide(step).sent
        # a fix the faults dropped cannot be answered: nobody waits for that agent this
        # step (the world here, its neighbours by no_fix)
        no_fix = [k for k in range(spec.agents) if not sent[k]]
        for k, payload in _fix_messages(step, self.truth.time, fix, state, no_fix):
            peer.peer.counters["sent"] += peer.peer.outbox.send(peer.fixes[k], payload,
                                                                [0.0] * int(sent[k]), "fix")
        with_fix = state.live_agents() & (sent > 0)
        self.observer = begin_step(spec, self.observer, step, fix)
        targets = self.observer.total if spec.method.cumulative else self.observer.tau0
        self.acknowledged.hold(step, self.observer.tau0)
        owed = with_fix & state.responsive & (self.command_links.decide(step, count=False).sent
                                              > 0)
        self.wait(step, owed)
        # the centralized filter counts what the agents said they measured (their commands
        # name it): none of an agent that is down, stalled or whose fix was dropped
        acknowledged, state.acknowledged = state.acknowledged, {}
        if step > 0:  # the forgetting filter's discount, once a step (docs/method.md 6b)
            self.centralized = self.centralized.discounted(spec.discount,
                                                           spec.prior_information)
        self.centralized = self.acknowledged.count(
            self.centralized, acknowledged,
            self.observer.consensus.table if spec.method.shares_measurements else None,
            step, spec.discount)
        self.outputs.snapshot(step, self.truth, self.centralized, targets, state.commands)
        self.outputs.commands_of(step, state.commands)
        if step % int(spec.runtime.truth_every) == 0 or step == spec.steps:
            self.publish_truth(step, targets)
        if step < spec.steps:
            self.truth.advance(state.commands.copy())

    def count_final(self, step: int) -> None:
        """What the agents' final states name as measured (a realtime agent's last
        measurements come after its last command) joins the last step's centralized
        filter."""
        acknowledged, self.state.acknowledged = self.state.acknowledged, {}
        self.centralized = self.acknowledged.count(
            self.centralized, acknowledged,
            self.observer.consensus.table if self.spec.method.shares_measurements else None,
            step, self.spec.discount)
        self.outputs.replace_centralized(step, self.centralized)

    def await_someone(self, step: int) -> None:
        """With no agent left, wait ``runtime.world_timeout`` for one to come back, then
        abort: a world never flies on alone."""
        state, peer = self.state, self.peer.peer
        if state.live_agents().any():
            return
        timeout = float(self.spec.runtime.world_timeout)
        log.warning("step %d: no agent holds a token; waiting %.0f s for one", step, timeout)
        if not peer.pump(time.monotonic() + timeout, lambda: bool(state.live_agents().any())):
            raise RunAbortedError(f"every agent is gone (none came back within "
                                  f"runtime.world_timeout = {timeout:g} s)")
        state.note_liveliness()

    def wait(self, step: int, owed: np.ndarray) -> None:
        spec, state, peer = self.spec, self.state, self.peer.peer
        if spec.runtime.clock == "realtime":
            self.next_tick += spec.tick
            now = time.monotonic()
            if self.next_tick < now - 2 * spec.tick:
                # far behind (the machine was busy): tick on from now rather than catch up
                # in a burst of steps nobody could answer in time
                peer.counters["world_late_ticks"] += 1
                self.next_tick = now
            peer.pump(self.next_tick, lambda: False)
            peer.counters["late"] += int(np.sum(state.command_step < step))
            state.note_command_age(step)
            # a live agent silent for a step timeout's worth of ticks has stalled (its
            # token's changes noted first: one that just came back has not)
            state.note_liveliness()
            silent = int(np.ceil(float(spec.runtime.step_timeout) / spec.tick))
            stalled = np.flatnonzero((state.command_step >= 0)
                                     & (step - state.command_step > silent)
                                     & (step - state.back_since > silent)
                                     & state.live_agents())
            state.note_stalled(stalled, f"no command for {silent} steps, its token still up")
            quiet = int(np.ceil(QUIET_SECONDS / spec.tick))
            state.quiet = ((state.command_step >= 0) & (step - state.command_step > quiet)
                           & (step - state.back_since > quiet))
            return
        timeout = float(spec.runtime.step_timeout)
        if not peer.pump(time.monotonic() + timeout, lambda: bool(np.all(
                (state.command_step >= step) | ~owed | ~state.live_agents()))):
            missing = np.flatnonzero((state.command_step < step) & owed).tolist()
            peer.counters["late"] += len(missing)
            state.note_stalled(missing, f"no command within runtime.step_timeout = "
                                        f"{timeout:g} s, its token still up")
            log.warning("step %d: no command from agents %s within %.1f s; holding their last",
                        step, missing, timeout)

    def publish_truth(self, step: int, targets: np.ndarray) -> None:
        truth = self.truth
        self.peer.peer.outbox.put(self.peer.truth, TruthMessage(
            step, truth.time, truth.position, truth.heading, truth.centres(),
            self.centralized.estimate, targets[:, : self.spec.layout.channels].sum(axis=0),
        ).encode(), "truth")
        if self.line is not None:
            centres = truth.centres()
            self.line(step, self.spec.steps,
                      {"spread": float(np.max(np.abs(centres - centres.mean())))})


def _where(session, endpoints: Endpoints) -> str:
    """Where the world can be reached: its listeners, or the router it is a client of."""
    mode = configured_mode(endpoints)
    if mode == "client":
        return f"is a Zenoh client (of {', '.join(endpoints.connect) or 'the configured router'})"
    return f"listening on {', '.join(listening_on(session, mode)) or '(no listener)'}"


def run_world(spec: RunSpec, endpoints: Endpoints, out: Path, progress: bool = True,
              wait_viewer: float = 0.0) -> int:
    """Run the world until the last step, then write the outputs; returns an exit status."""
    flow = build_flow(spec)  # refuse a flow the vehicles cannot fly in before anything
    note = prepare_run_dir(out, spec.runtime.run_id)
    if note:
        log.info("%s", note)
    write_atomically(out / "run.toml", dump(spec))
    interrupted = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: interrupted.set())
    if spec.method.fallback:
        log.warning("%s", spec.method.fallback)
    if spec.faults.crashes:
        log.warning("faults.crashes are carried out by the launcher (flowswarm demo); a world "
                    "started by itself does not kill or restart agents")
    keys = Keys(default_prefix(spec.runtime.run_id))
    state = WorldState(spec)
    injected_incidents(spec, state.incidents)
    outputs = Outputs(spec, flow, out)
    status, reason, elapsed, step = EXIT_DONE, RUN_COMPLETE, 0.0, -1
    with open_session(endpoints) as session:
        peer = WorldPeer(session, spec, keys, state)
        log.info("world of run %s %s", spec.runtime.run_id, _where(session, endpoints))
        # where it really listens (a port 0 was picked by the system), for a launcher
        write_atomically(out / ENDPOINTS_FILE, json.dumps(listening_on(session)) + "\n")
        try:
            wait_for_agents(peer, spec, interrupted)
            if wait_viewer > 0:
                wait_for_viewer(peer, wait_viewer, interrupted)
            log.info("all %d agents are up; running %d steps (%s)", spec.agents, spec.steps,
                     spec.runtime.clock)
            state.start()
            loop = WorldLoop(spec, peer, state, outputs, progress)
            outputs.last_write = time.monotonic()  # partial writes count from step 0
            started = time.perf_counter()
            for step in range(spec.steps + 1):
                if interrupted.is_set():
                    raise RunAbortedError("interrupted")
                loop.step(step)
                outputs.write_partial_if_due(state)
            elapsed = time.perf_counter() - started
        except RunAbortedError as error:
            status = EXIT_INTERRUPTED if str(error) == "interrupted" else EXIT_ABORTED
            reason = str(error)
            log.error("run aborted: %s", error)
            state.incidents.add("aborted", max(step, 0), reason)
        peer.stop(max(step, 0), reason)
        if step >= 0:  # agents were running: gather their final states
            peer.peer.pump(time.monotonic() + (10.0 if status == EXIT_DONE else 2.0),
                           lambda: len(state.final_states) == spec.agents)
            if status == EXIT_DONE:
                loop.count_final(step)
        peer.close()
    if step >= 0:
        written = outputs.write(state, elapsed, complete=status == EXIT_DONE, reason=reason)
        log.info("wrote %s%s", out, "" if status == EXIT_DONE else
                 f" (incomplete: steps 0-{written} of {spec.steps})")
    else:  # aborted before step 0: a summary that says why, and nothing else
        outputs.write_refusal(state, reason)
        log.info("wrote %s (the run never started: %s)", out / "summary.json", reason)
    return status

