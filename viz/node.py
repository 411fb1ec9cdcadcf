"""The viz peer (``flowswarm viz``): follows a distributed run and streams it to Rerun.

It only subscribes — ``world/truth``, ``world/control``, ``agent/*/state``
and ``world/fix/<k>`` for every agent; never the edges, whose traffic would
dwarf everything else. Zenoh callbacks only append to a bounded
:class:`agent.transport.Inbox` ring; the loop decodes (with
:func:`agent.codec.decode`, which validates) and keeps only the newest true
state, so a slow viewer drops frames instead of queueing them, and at most
``max_fps`` frames are logged per second of wall time.

From the world's fixes it runs the same centralized filter the world does
(the accuracy limit of SPEC section 6) and the consensus inputs, so the
dashboard shows the SPEC section 10 metrics of the run as it goes. That needs
every fix from step 0: a viewer that joined late, or lost a fix, shows the
decentralized metrics only (and drops its fix subscriptions). The world
publishes its fixes with congestion control DROP in realtime runs, so a busy
machine can lose some on the way to a viewer (the agents, one fix each per
step, are not affected). In lockstep runs the fixes are sent with BLOCK;
they are a small stream (N short messages a step) that the viewer's callbacks
only copy, and a viewer that freezes is dropped by Zenoh's lease (10 s)
long before its socket buffers fill, so it does not hold the world up.
``--no-centralized`` leaves the fixes alone altogether.

It exits when the world says ``stop`` (after a short wait for the agents'
final states), when the world's liveliness token goes away without one (a
crashed world, or a viewer that was cut off), or on SIGINT / SIGTERM,
closing the Zenoh session and the sink.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections import Counter, OrderedDict

import numpy as np

from agent import codec
from agent.keys import Keys, default_prefix
from agent.runconfig import RunConfig
from agent.step import begin_step, initial_state
from agent.transport import Endpoints, Inbox, open_session
from simworld.engine import CentralizedFilter
from simworld.metrics import FlowGrid, formation_metrics, rms
from simworld.scenario import Scenario, build_scenario
from viz.blueprint import for_scenario
from viz.entities import Frame, SwarmLogger
from viz.sinks import open_recording

log = logging.getLogger("flowswarm.viz")


class CentralizedTracker:
    """The world's centralized filter, replayed from the fixes it publishes.

    Parameters
    ----------
    scenario : Scenario
    keep : int
        Steps of history kept (estimate and the sum of the consensus inputs).
    """

    def __init__(self, scenario: Scenario, keep: int = 64) -> None:
        params = scenario.params
        self.params = params
        self.agents = params.agents
        self.observer = initial_state(params, params.agents)
        self.filter = CentralizedFilter(params.layout, params.eps)
        self.channels = params.layout.channels
        self.pending: dict[int, dict[int, tuple[complex, float]]] = {}
        self.next_step = 0
        self.last_seen = np.full(params.agents, -1, dtype=np.int64)
        self.keep = keep
        self.history: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self.broken: str | None = None

    def add_fix(self, step: int, agent: int, position: complex, heading: float) -> None:
        """One agent's fix; completes steps in order as their fixes are all in.

        Zenoh delivers one publisher's samples in order, so a fix of agent
        ``k`` for a step after the next one expected from ``k`` means a fix
        was lost (or the viewer joined late): the replay then stops for good.
        """
        if self.broken is not None:
            return
        expected = self.last_seen[agent] + 1
        if step != expected:
            if step > expected:
                self.break_off(f"lost the fix of agent {agent} for step {expected}"
                               if expected else f"joined the run at step {step}")
            return
        self.last_seen[agent] = step
        self.pending.setdefault(step, {})[agent] = (position, heading)
        while len(self.pending.get(self.next_step, ())) == self.agents:
            self._advance(self.pending.pop(self.next_step))

    def break_off(self, reason: str) -> None:
        """Give up the replay (the centralized metrics are then not shown)."""
        self.broken = reason
        self.pending.clear()
        self.history.clear()

    def _advance(self, fixes: dict[int, tuple[complex, float]]) -> None:
        order = range(self.agents)
        position = np.array([fixes[k][0] for k in order], dtype=complex)
        heading = np.array([fixes[k][1] for k in order], dtype=float)
        self.observer = begin_step(self.params, self.observer, self.next_step, position, heading)
        self.filter.update(self.observer.tau0)
        total = self.observer.tau0[:, : self.channels].sum(axis=0)
        self.history[self.next_step] = (self.filter.estimate.copy(), total)
        while len(self.history) > self.keep:
            self.history.popitem(last=False)
        self.next_step += 1

    def at(self, step: int) -> tuple[np.ndarray, np.ndarray] | None:
        """``(centralized estimate, sum of tau0)`` after ``step``, if known."""
        return None if self.broken is not None else self.history.get(step)


class LiveRun:
    """Decoded messages of a run, assembled into :class:`viz.entities.Frame` objects."""

    def __init__(self, scenario: Scenario, keys: Keys) -> None:
        params = scenario.params
        self.scenario = scenario
        self.keys = keys
        self.agents = params.agents
        self.dt = params.dt
        self.shapes = codec.Shapes(
            channels=params.channels, basis=params.basis.size, agents=params.agents,
            filter_channels=params.layout.channels,
        )
        self.grid = FlowGrid.build(params.basis, scenario.flow, scenario.config["output"]["grid"])
        self.truth_coefficients = scenario.flow.coefficients if scenario.flow.in_span else None
        self.tracker = CentralizedTracker(scenario)
        self.truth: dict | None = None
        self.fresh = False  # a true state not logged yet
        self.dirty = False  # anything new since the last frame
        self.states: dict[int, dict] = {}
        self.counters: Counter = Counter()
        self.stop_reason: str | None = None

    def handle(self, key: str, payload: bytes) -> None:
        """Decode and file one sample; anything invalid is counted and dropped."""
        parsed = self.keys.parse(key)
        if parsed is None or parsed[0] not in ("truth", "control", "fix", "state"):
            self.counters["rejected_key"] += 1
            return
        kind, ids = parsed
        sender: int | str = ids[0] if kind == "state" else "world"
        if kind in ("fix", "state") and not 0 <= ids[0] < self.agents:
            self.counters["rejected_sender"] += 1
            return
        try:
            message = codec.decode(payload, kind, sender, self.shapes)
        except codec.WireError as error:
            self.counters[f"rejected_{error.reason}"] += 1
            return
        self.counters[kind] += 1
        self.dirty = self.dirty or kind in ("truth", "state")
        if kind == "truth":
            if self.truth is None or message["step"] >= self.truth["step"]:
                if self.fresh:
                    self.counters["frames_dropped"] += 1
                self.truth, self.fresh = message, True
        elif kind == "state":
            known = self.states.get(sender)
            if known is None or message["step"] >= known["step"]:
                self.states[sender] = message
        elif kind == "fix":
            self.tracker.add_fix(message["step"], ids[0], message["position"], message["heading"])
        elif message["command"] == "stop":
            self.stop_reason = message["reason"] or "stop"

    def frame(self, final: bool = False) -> Frame | None:
        """The newest true state with the newest estimates; ``None`` before any truth.

        A ``final`` frame whose true state was logged already carries only
        the estimates, metrics and counters (the agents' final states).
        """
        truth = self.truth
        if truth is None:
            return None
        repeat = final and not self.fresh
        self.fresh = self.dirty = False
        frame = Frame(step=truth["step"], t=truth["t"], positions=None, headings=None,
                      final=final, metrics={})
        if not repeat:
            frame.positions, frame.headings = truth["positions"], truth["headings"]
            frame.centres = truth["centres"]
            spread, radius = formation_metrics(
                truth["positions"], truth["headings"], self.scenario.flow,
                self.scenario.params.omega0,
            )
            frame.metrics.update(center_spread=spread, radius_error=radius)
        if not self.states:
            return frame
        n = self.agents
        estimates = np.full((n, self.shapes.basis), np.nan, dtype=complex)
        for k, state in self.states.items():
            estimates[k] = state["estimate"]
        steps = {state["step"] for state in self.states.values()}
        step = max(steps)
        frame.estimates = estimates
        frame.estimate_step, frame.estimate_t = step, step * self.dt
        frame.counters = {k: state["counters"] for k, state in self.states.items()}
        complete = len(self.states) == n
        if complete:
            frame.agent_centres = np.array([self.states[k]["centre"] for k in range(n)])
        central = self.tracker.at(step)
        frame.metrics.update(self._estimation(estimates, central, complete and steps == {step}))
        return frame

    def _estimation(self, estimates: np.ndarray, central, aligned: bool) -> dict:
        grid, truth = self.grid, self.truth_coefficients
        out: dict = {"flow_rmse": grid.flow_rmse(estimates)}
        centralized = None if central is None else central[0]
        if centralized is not None:
            out["flow_rmse_centralized"] = float(grid.flow_rmse(centralized))
        if truth is not None:
            out["coef_rmse"] = rms(estimates - truth)
            if centralized is not None:
                error = float(rms(centralized - truth))
                out["coef_rmse_centralized"] = error
                gap = rms(estimates - centralized)
                if error and np.all(np.isfinite(gap)):
                    out["estimate_gap"] = float(np.max(gap) / error)
        if aligned and central is not None:
            taus = [self.states[k]["tau"] for k in range(self.agents)]
            total = central[1]
            scale = np.linalg.norm(total)
            if all(tau is not None for tau in taus) and scale > 0:
                spread = np.linalg.norm(self.agents * np.stack(taus) - total, axis=1)
                out["consensus_disagreement"] = float(np.max(spread) / scale)
        return out


def _on_world(sample, gone: threading.Event) -> None:
    """Liveliness of the world peer: its token going away ends the run for the viewer."""
    import zenoh

    if sample.kind == zenoh.SampleKind.DELETE:
        gone.set()


def run_viz(
    config: RunConfig,
    endpoints: Endpoints,
    sink_mode: str,
    sink_target: str | None,
    focus_agent: int,
    *,
    max_fps: float = 10.0,
    linger: float = 0.5,
    centralized: bool = True,
    stop: threading.Event | None = None,
) -> int:
    """Follow the run of ``config`` over Zenoh and log it to Rerun until it stops.

    Parameters
    ----------
    config : RunConfig
        The run (the same file the world and agents read: it gives the shapes,
        the true flow for the metrics, and ``runtime.run_id`` for the keys).
    endpoints : Endpoints
        Where this peer listens and connects.
    sink_mode, sink_target : str
        See :func:`viz.sinks.open_recording`.
    focus_agent : int
        The agent whose estimate and error map are shown.
    max_fps : float
        Most frames logged per second of wall time.
    linger : float
        Seconds to wait for the agents' final states after ``stop``.
    centralized : bool
        Subscribe to the fixes and replay the centralized filter (see the
        module docstring); ``False`` follows truth, states and control only.
    stop : threading.Event, optional
        Set it to end the loop (SIGINT and SIGTERM do too, in the main thread).

    Returns
    -------
    int
        0 after the world's stop, 3 when the world left without one, 130 when
        interrupted.
    """
    scenario = build_scenario(config)
    keys = Keys(default_prefix(config["runtime"]["run_id"]))
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, lambda *_: stop.set())
    sink = open_recording(
        sink_mode, sink_target, "flowswarm", f"{config['run']['scenario']}-"
        f"{config['runtime']['run_id']}", blueprint=for_scenario(scenario, focus_agent),
    )
    live = LiveRun(scenario, keys)
    inbox = Inbox(capacity=4096)
    interval = 1.0 / max_fps
    logged = moved = 0
    orphaned = None
    try:
        logger = None if sink.recording is None else SwarmLogger(
            sink.recording, scenario, focus_agent, batch=1
        )
        with open_session(endpoints) as session:
            subscribers = [
                session.declare_subscriber(key, inbox.callback)
                for key in (keys.truth, keys.control, keys.all_states)
            ]
            fix_subscribers = [
                session.declare_subscriber(keys.fix(k), inbox.callback)
                for k in range(live.agents)
            ] if centralized else []
            if not centralized:
                live.tracker.break_off("not asked for (--no-centralized)")
            world_gone = threading.Event()
            subscribers.append(session.liveliness().declare_subscriber(
                keys.alive("world", 0), lambda sample: _on_world(sample, world_gone),
                history=True,
            ))
            log.info("viz following %s (%d agents) -> rerun %s", keys.prefix, live.agents,
                     sink_mode)
            started = last = time.monotonic()
            stop_at = None
            hinted = False
            while not stop.is_set():
                item = inbox.get(0.05)
                for key, payload in ([item] if item else []) + inbox.drain():
                    live.handle(key, payload)
                now = time.monotonic()
                if live.tracker.broken and fix_subscribers:
                    for subscriber in fix_subscribers:
                        subscriber.undeclare()
                    fix_subscribers = []
                    log.warning("viz: centralized metrics off from here: %s",
                                live.tracker.broken)
                    if logger is not None:
                        logger.note(f"centralized metrics off: {live.tracker.broken}")
                if not hinted and live.truth is None and now - started > 10.0:
                    hinted = True
                    log.warning("viz: nothing on %s after 10 s; check --run-id and --connect",
                                keys.truth)
                if world_gone.is_set() and live.stop_reason is None:
                    live.stop_reason = orphaned = "the world left without a stop"
                    log.warning("viz: %s", orphaned)
                if live.stop_reason is not None and stop_at is None:
                    stop_at = now + linger
                if stop_at is not None and now >= stop_at:
                    break
                if live.fresh and now - last >= interval:
                    last = now
                    frame = live.frame()
                    if logger is not None and frame is not None:
                        logger.log(frame)
                        logged += 1
                        moved += 1
            frame = live.frame(final=True) if live.dirty else None
            if logger is not None:
                if frame is not None:
                    logger.log(frame)
                    logged += 1
                    moved += frame.positions is not None
                logger.flush()
            for subscriber in subscribers + fix_subscribers:
                subscriber.undeclare()
    finally:
        sink.close()
    live.counters["inbox_overflow"] = inbox.overflow
    log.info("viz done (%s): %d frames logged (%d with a new true state), %s",
             live.stop_reason or "interrupted", logged, moved, dict(live.counters))
    if live.stop_reason is None:
        return 130
    return 3 if orphaned else 0
