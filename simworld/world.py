"""The world process (``flowswarm world``): truth, GPS and the run's outputs.

- waits until every agent has announced itself (liveliness), naming the
  missing ones when the join timeout passes;
- each step publishes agent ``k``'s noisy fix on ``world/fix/<k>`` and
  integrates the truth with each agent's newest command held constant (the
  last one kept when none came);
- ``lockstep``: step ``t + 1`` starts when every agent's command for step
  ``t`` has arrived (or ``runtime.step_timeout`` passed: counted, logged);
  ``realtime``: steps tick at ``runtime.rate * runtime.speed`` per second of
  wall time and whatever is late is late;
- runs the centralized filter on the very fixes it sent, gathers the agents'
  states, and writes ``summary.json`` and ``timeseries.npz`` exactly as the
  in-process engine does (same :class:`simworld.engine.Recorder`).
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from agent import codec
from agent.errors import ConfigError
from agent.faults import LinkState
from agent.keys import Keys, default_prefix
from agent.plan import plan_swarm
from agent.runconfig import RunConfig, dump
from agent.step import begin_step, initial_state
from agent.transport import (
    Endpoints,
    Inbox,
    Outbox,
    Rejections,
    open_session,
    publisher_options,
)
from simworld.engine import CentralizedFilter, Recorder, build_summary, focus_agent
from simworld.outputs import write_summary, write_timeseries
from simworld.progress import ProgressLine
from simworld.scenario import Scenario, build_scenario
from simworld.truth import Truth

log = logging.getLogger("flowswarm.world")


class RunAbortedError(RuntimeError):
    """The run could not go on (agents missing, interrupted)."""


@dataclass
class Snapshot:
    """What the world knows of one recorded step."""

    t: float
    positions: np.ndarray
    headings: np.ndarray
    tau0: np.ndarray
    centralized: np.ndarray
    commands: np.ndarray
    states: dict = field(default_factory=dict)


class WorldNode:
    def __init__(self, scenario: Scenario, keys: Keys) -> None:
        self.scenario = scenario
        self.keys = keys
        self.inbox = Inbox()
        self.outbox = Outbox()
        self.counters: Counter = Counter()
        self.agent_counters: dict[int, dict] = {}
        self.final_states: set[int] = set()
        params = scenario.params
        self.shapes = codec.Shapes(
            channels=params.channels, basis=params.basis.size, agents=params.agents,
            filter_channels=params.layout.channels, consensus=params.consensus,
        )
        self.commands = np.zeros(params.agents)
        self.command_step = np.full(params.agents, -1)
        self.snapshots: dict[int, Snapshot] = {}
        self.current_step = 0
        self.running = False
        # agents whose token went away mid-run: a process that gets their fixes now is
        # a new life of that agent (its fixes say so), not an original member
        self.left = np.zeros(params.agents, dtype=bool)
        # in the run and answering: cleared when the token goes away, set by a command
        # (so one that lost a fix, or rejoined, is waited for again once it answers)
        self.responsive = np.ones(params.agents, dtype=bool)
        self.latest_states: dict[int, dict] = {}
        self._reject = Rejections(self.counters, log, "world")

    def handle(self, key: str, payload: bytes) -> None:
        parsed = self.keys.parse(key)
        if parsed is None or parsed[0] not in ("cmd", "state"):
            self._reject("key", f"unexpected key {key}")
            return
        kind, (agent,) = parsed
        if not 0 <= agent < self.scenario.params.agents:
            self._reject("sender", f"no agent {agent}")
            return
        try:
            message = codec.decode(payload, kind, agent, self.shapes)
        except codec.WireError as error:
            self._reject(error.reason, str(error))
            return
        self.counters["received"] += 1
        step = message["step"]
        if step > self.current_step:
            self._reject("future", f"{kind} of agent {agent} for step {step} at step "
                                   f"{self.current_step}")
            return
        if kind == "cmd":
            if step <= self.command_step[agent]:
                self._reject("stale", f"command of agent {agent} for old step {step}")
                return
            self.commands[agent] = message["u"]
            self.command_step[agent] = step
            self.responsive[agent] = True
        else:
            self.agent_counters[agent] = message["counters"]
            self.latest_states[agent] = message
            if message["final"]:
                self.final_states.add(agent)
            elif step in self.snapshots:
                self.snapshots[step].states[agent] = message

    def live_agents(self) -> np.ndarray:
        """Which agents hold a liveliness token now (bool per agent)."""
        live = np.zeros(self.scenario.params.agents, dtype=bool)
        indices = [i for i in self.keys.alive_indices(self.inbox.alive()) if i < len(live)]
        live[indices] = True
        return live

    def note_liveliness(self) -> None:
        for key, alive in self.inbox.liveliness_changes():
            agent = self.keys.alive_index(key)
            if agent is not None and self.running:
                log.warning("agent %d %s", agent,
                            "joined again" if alive else "is gone (liveliness token dropped)")
                self.counters["agent_rejoined" if alive else "agent_lost"] += 1
                if not alive and agent < len(self.left):
                    self.left[agent] = True
                    self.responsive[agent] = False

    def pump(self, until: float, done) -> bool:
        while True:
            self.outbox.flush()
            if done():
                return True
            if time.monotonic() >= until:
                # behind schedule: still take in what is waiting, or a world that
                # runs late would never hear a command
                for item in self.inbox.drain():
                    self.handle(*item)
                return done()
            item = self.inbox.get(min(self.outbox.wait_bound(until), 0.5))
            if item is not None:
                self.handle(*item)


def _alive_agents(session, keys: Keys) -> set[int]:
    found = []
    for reply in session.liveliness().get(keys.alive_role("agent"), timeout=2.0):
        try:
            found.append(str(reply.ok.key_expr))
        except Exception:  # an error reply has no key
            continue
    return keys.alive_indices(found)


def run_world(
    config: RunConfig,
    endpoints: Endpoints,
    out: Path,
    progress: bool = True,
) -> int:
    """Run the world until the last step, then write the outputs; returns an exit status."""
    scenario = build_scenario(config)
    runtime = config["runtime"]
    keys = Keys(default_prefix(runtime["run_id"]))
    params = scenario.params
    n = params.agents
    steps = config.steps
    every = config["output"]["metrics_every"]
    truth_every = runtime["truth_every"]
    lockstep = runtime["clock"] == "lockstep"
    tick = config.tick  # realtime: rate steps per second of wall time at speed 1
    out.mkdir(parents=True, exist_ok=True)
    (out / "run.toml").write_text(dump(config))

    interrupted = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: interrupted.set())

    node = WorldNode(scenario, keys)
    faults = plan_swarm(config).faults
    fix_links = [LinkState(faults.fixes, faults.seed, (2, k)) for k in range(n)]
    truth = Truth(scenario)
    observer = initial_state(params, n)  # forms tau0 from the fixes, as the agents do
    centralized = CentralizedFilter(params.layout, params.eps)
    line = ProgressLine(f"world {config['run']['scenario']}") if progress else None
    with open_session(endpoints) as session:
        subscribers = [
            session.declare_subscriber(keys.all_commands, node.inbox.callback),
            session.declare_subscriber(keys.all_states, node.inbox.callback),
            session.liveliness().declare_subscriber(
                keys.alive_role("agent"), node.inbox.liveliness_callback, history=True
            ),
        ]
        options = publisher_options(runtime["clock"])
        fix_publishers = [session.declare_publisher(keys.fix(k), **options) for k in range(n)]
        truth_publisher = session.declare_publisher(keys.truth)
        control_publisher = session.declare_publisher(
            keys.control, **publisher_options("lockstep")
        )
        token = session.liveliness().declare_token(keys.alive("world", 0))
        try:
            _wait_for_agents(session, keys, n, float(runtime["join_timeout"]), interrupted)
            log.info("all %d agents are up; running %d steps (%s)", n, steps, runtime["clock"])
            node.note_liveliness()  # the joins so far are not news
            node.running = True
            started = time.perf_counter()
            next_tick = time.monotonic()
            previous: tuple[np.ndarray, np.ndarray] | None = None
            for step in range(steps + 1):
                if interrupted.is_set():
                    raise RunAbortedError("interrupted")
                node.current_step = step
                node.note_liveliness()
                position, heading = truth.fixes()
                copies = [fix_links[k].decide() for k in range(n)]
                # a fix the injected faults dropped cannot be answered: nobody waits
                # for that agent this step (the world here, its neighbours by no_fix)
                no_fix = [k for k in range(n) if not copies[k]]
                for k in range(n):
                    node.counters["sent"] += node.outbox.send(fix_publishers[k], codec.encode(
                        "fix", "world", step, t=truth.time, position=complex(position[k]),
                        heading=float(heading[k]),
                        previous_position=None if previous is None else complex(previous[0][k]),
                        previous_heading=None if previous is None else float(previous[1][k]),
                        restarted=bool(node.left[k]), no_fix=no_fix,
                    ), copies[k])
                with_fix = node.live_agents()
                with_fix[no_fix] = False
                # wait only for agents alive, answering, and sent a fix: one that
                # (re)joins is waited for once it has answered a step
                expected = with_fix & node.responsive
                previous = (position, heading)
                observer = begin_step(params, observer, step, position, heading)
                # the centralized filter takes the measurements the swarm can take: none
                # from an agent that is down or whose fix was dropped, since its
                # next fix measures from this one on (multiplying by 1.0 changes nothing)
                centralized.update(observer.tau0 * with_fix[:, None])
                snapshot = None
                if step % every == 0 or step == steps:
                    # made before waiting, so that states arriving meanwhile find it
                    snapshot = node.snapshots[step] = Snapshot(
                        truth.time, truth.position.copy(), truth.heading.copy(),
                        observer.consensus_target.copy(), centralized.estimate.copy(),
                        node.commands,
                    )
                if lockstep:
                    # a dead agent (no liveliness token) is not waited for: its last
                    # command is held until it comes back
                    if not node.pump(time.monotonic() + float(runtime["step_timeout"]),
                                     lambda s=step, e=expected: bool(np.all(
                                         (node.command_step >= s) | ~e
                                         | ~node.live_agents()))):
                        missing = np.flatnonzero(node.command_step < step).tolist()
                        node.counters["late"] += len(missing)
                        log.warning("step %d: no command from agents %s within %.1f s; "
                                    "holding their last", step, missing, runtime["step_timeout"])
                else:
                    next_tick += tick
                    node.pump(next_tick, lambda: False)
                    late = int(np.sum(node.command_step < step))
                    node.counters["late"] += late
                if snapshot is not None:
                    snapshot.commands = node.commands.copy()
                if step % truth_every == 0 or step == steps:
                    _publish_truth(truth_publisher, truth, scenario, step)
                    if line is not None:
                        line(step, steps, _live_figures(truth, scenario))
                if step < steps:
                    truth.advance(node.commands.copy())
            elapsed = time.perf_counter() - started
            control_publisher.put(codec.encode("control", "world", steps, command="stop",
                                               reason="run complete"))
            node.pump(time.monotonic() + 10.0, lambda: len(node.final_states) == n)
            missing_final = sorted(set(range(n)) - node.final_states)
            if missing_final:
                log.warning("no final state from agents %s", missing_final)
        except RunAbortedError as error:
            control_publisher.put(codec.encode("control", "world", 0, command="stop",
                                               reason=str(error)))
            log.error("run aborted: %s", error)
            return 130 if str(error) == "interrupted" else 3
        finally:
            token.undeclare()
            for subscriber in subscribers:
                subscriber.undeclare()
    result = _outputs(scenario, node, elapsed, steps, fix_links)
    write_summary(out, result[0])
    write_timeseries(out, result[1])
    log.info("wrote %s", out)
    return 0


def _wait_for_agents(session, keys: Keys, n: int, timeout: float, interrupted) -> None:
    deadline = time.monotonic() + timeout
    alive: set[int] = set()
    while time.monotonic() < deadline:
        if interrupted.is_set():
            raise RunAbortedError("interrupted")
        alive = _alive_agents(session, keys)
        if alive >= set(range(n)):
            return
        time.sleep(0.1)
    missing = sorted(set(range(n)) - alive)
    raise RunAbortedError(f"agents {missing} did not announce themselves within {timeout:.0f} s")


def _publish_truth(publisher, truth: Truth, scenario: Scenario, step: int) -> None:
    from agent.steering import circle_centre, course

    _, course_unit = course(truth.heading, scenario.flow.velocity(truth.position))
    centres = circle_centre(truth.position, course_unit, scenario.params.omega0)
    publisher.put(codec.encode(
        "truth", "world", step, t=truth.time, positions=truth.position,
        headings=truth.heading, centres=centres,
    ))


def _live_figures(truth: Truth, scenario: Scenario) -> dict[str, float]:
    from simworld.metrics import formation_metrics

    spread, radius = formation_metrics(
        truth.position, truth.heading, scenario.flow, scenario.params.omega0
    )
    return {"spread": spread, "radius_err": radius}


def _outputs(scenario: Scenario, node: WorldNode, elapsed: float, steps: int, fix_links):
    """Metrics and series from the recorded snapshots, with the engine's recorder."""
    params = scenario.params
    recorder = Recorder(scenario)
    map_steps = {min(steps, int(round(10.0 / params.dt))), steps}
    last = SimpleNamespace(estimate=np.zeros((params.agents, params.basis.size), complex),
                           tau=np.zeros((params.agents, params.layout.channels)))
    incomplete = 0
    final_step = max(node.snapshots) if node.snapshots else -1
    for step in sorted(node.snapshots):
        snap = node.snapshots[step]
        estimate, tau = last.estimate.copy(), last.tau.copy()
        for k in range(params.agents):
            message = snap.states.get(k)
            if message is None and step == final_step:
                # an agent that skipped the last step: its final state is its newest
                message = node.latest_states.get(k)
            if message is None:
                incomplete += 1
                continue
            estimate[k] = message["estimate"]
            if message["tau"] is not None:
                tau[k] = message["tau"]
        last = SimpleNamespace(estimate=estimate, tau=tau)
        agents = SimpleNamespace(estimate=estimate, tau=tau, target=snap.tau0)
        centralized = SimpleNamespace(estimate=snap.centralized)
        world = SimpleNamespace(position=snap.positions, heading=snap.headings)
        recorder.record(snap.t, world, agents, centralized, snap.commands)
        if step in map_steps:
            recorder.record_map(snap.t, agents, centralized)
    failures = SimpleNamespace(solve_failures=np.zeros(1, np.int64))
    summary = build_summary(scenario, recorder, failures, elapsed)
    summary["mode"] = "distributed"
    summary["clock"] = scenario.config["runtime"]["clock"]
    totals: Counter = Counter()
    for counters in node.agent_counters.values():
        totals.update(counters)
    world = node.counters
    agent_steps = params.agents * (steps + 1)
    for link in fix_links:
        world.update(link.counts)
    summary["network"] = {
        "sent": int(totals["sent"] + world["sent"]),
        "received": int(totals["received"] + world["received"]),
        "dropped": int(totals["dropped"]),
        "late": int(totals["late"] + world["late"]),
        "missing": int(totals["missing"]),
        "rejected": int(totals["rejected"] + world["rejected"]),
        "rejected_by_reason": {
            name.removeprefix("rejected_"): int(count)
            for name, count in (totals + world).items()
            if name.startswith("rejected_")
        },
        "injected": {
            name.removeprefix("injected_"): int(count)
            for name, count in (totals + world).items()
            if name.startswith("injected_")
        },
        "skipped_steps": int(totals["skipped_steps"]),
        "intervals_folded": int(totals["intervals_folded"]),
        "rounds_cut": int(totals["rounds_cut"]),
        "fixes_dropped": int(totals["fixes_dropped"]),
        "skipped_step_fraction": round(totals["skipped_steps"] / agent_steps, 4),
        "rounds_done_per_step": round(
            params.rounds - totals["rounds_cut"] / max(1, agent_steps - totals["skipped_steps"]),
            3),
        "agent_states_missing": incomplete,
        "agents_reporting": len(node.agent_counters),
    }
    summary["solve_failures"] = None
    summary["focus_agent"] = focus_agent(params.agents)
    return summary, recorder.series()


def check_out_dir(out: Path) -> Path:
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} exists and is not a directory")
    return out
