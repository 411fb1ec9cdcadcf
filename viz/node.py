"""The viz peer (``flowswarm viz``): follows a distributed run and streams it to Rerun.

It only subscribes — ``world/truth``, ``world/control`` and ``agent/*/state``;
never the edges, whose traffic would dwarf everything else. Zenoh callbacks
only append to a bounded :class:`agent.transport.Inbox` ring; the loop decodes
(with :func:`agent.codec.decode`, which validates) and keeps only the newest
true state, so a slow viewer drops frames instead of queueing them, and at
most ``max_fps`` frames are logged per second of wall time.

The world publishes its centralized filter's estimate and the sum of the
agents' consensus inputs with every truth message, so the dashboard shows
the centralized figures from whenever the viewer joined to the end of the
run, whatever fixes it could not see.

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
from collections import Counter

import numpy as np
import zenoh

from agent import codec
from agent.codec import StateMessage, TruthMessage
from agent.keys import Keys, default_prefix
from agent.spec import RunSpec
from agent.transport import Endpoints, Inbox, open_session
from simworld.flowfields import Flowfield
from simworld.metrics import FlowGrid, consensus_disagreement, formation_metrics, rms
from simworld.truth import build_flow
from viz.blueprint import for_run
from viz.entities import Frame, SwarmLogger
from viz.sinks import open_recording

log = logging.getLogger("flowswarm.viz")


class LiveRun:
    """Decoded messages of a run, assembled into :class:`viz.entities.Frame` objects."""

    def __init__(self, spec: RunSpec, flow: Flowfield, keys: Keys) -> None:
        self.spec, self.flow, self.keys = spec, flow, keys
        self.agents = spec.agents
        self.shapes = codec.Shapes.of(spec)
        self.grid = FlowGrid.build(spec.basis, flow, int(spec.output.grid))
        self.truth_coefficients = flow.coefficients if flow.in_span else None
        self.truth: TruthMessage | None = None
        self.fresh = False  # a true state not logged yet
        self.dirty = False  # anything new since the last frame
        self.states: dict[int, StateMessage] = {}
        self.counters: Counter = Counter()
        self.stop_reason: str | None = None

    def handle(self, key: str, payload: bytes) -> None:
        """Decode and file one sample; anything invalid is counted and dropped."""
        parsed = self.keys.parse(key)
        if parsed is None or parsed[0] not in ("truth", "control", "state"):
            self.counters["rejected_key"] += 1
            return
        kind, ids = parsed
        sender: int | str = ids[0] if kind == "state" else "world"
        if kind == "state" and not 0 <= ids[0] < self.agents:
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
            if self.truth is None or message.step >= self.truth.step:
                if self.fresh:
                    self.counters["frames_dropped"] += 1
                self.truth, self.fresh = message, True
        elif kind == "state":
            known = self.states.get(sender)
            if known is None or message.step >= known.step:
                self.states[sender] = message
        else:
            self.stop_reason = message.reason or "stop"

    def is_truth(self, key: str) -> bool:
        parsed = self.keys.parse(key)
        return parsed is not None and parsed[0] == "truth"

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
        frame = Frame(step=truth.step, t=truth.t, positions=None, headings=None,
                      final=final, metrics={})
        if not repeat:
            frame.positions, frame.headings = truth.positions, truth.headings
            frame.centres = truth.centres
            spread, radius = formation_metrics(truth.positions, truth.headings, self.flow,
                                               self.spec.omega0)
            frame.metrics.update(center_spread=spread, radius_error=radius)
        frame.centralized = truth.centralized
        if not self.states:
            return frame
        estimates = np.full((self.agents, self.shapes.basis), np.nan, dtype=complex)
        for k, state in self.states.items():
            estimates[k] = state.estimate
        step = max(state.step for state in self.states.values())
        frame.estimates = estimates
        frame.estimate_step, frame.estimate_t = step, step * self.spec.dt
        frame.counters = {k: state.counters for k, state in self.states.items()}
        if len(self.states) == self.agents:
            frame.agent_centres = np.array([self.states[k].centre for k in range(self.agents)])
        frame.metrics.update(self._estimation(estimates, truth))
        return frame

    def _estimation(self, estimates: np.ndarray, truth: TruthMessage) -> dict:
        grid, coefficients = self.grid, self.truth_coefficients
        if self.flow.changes:  # compared with the truth of the message's own time
            now = self.flow.at(truth.t)
            grid = FlowGrid.build(self.spec.basis, now, int(self.spec.output.grid))
            coefficients = now.coefficients if now.in_span else None
        out: dict = {"flow_rmse": grid.flow_rmse(estimates), "flow_rmse_zero": grid.zero_rmse}
        centralized = truth.centralized
        if centralized is not None:
            out["flow_rmse_centralized"] = float(grid.flow_rmse(centralized))
        if coefficients is not None:
            out["coef_rmse"] = rms(estimates - coefficients)
            if centralized is not None:
                error = float(rms(centralized - coefficients))
                out["coef_rmse_centralized"] = error
                gap = rms(estimates - centralized)
                if error and np.all(np.isfinite(gap)):
                    out["estimate_gap"] = float(np.max(gap) / error)
        averages = [self.states[k].average for k in range(self.agents) if k in self.states]
        aligned = {s.step for s in self.states.values()} == {truth.step}
        if (truth.input_sum is not None and len(averages) == self.agents and aligned
                and all(a is not None for a in averages)):
            targets = np.broadcast_to(truth.input_sum / self.agents, (self.agents,
                                                                      truth.input_sum.size))
            out["consensus_disagreement"] = consensus_disagreement(
                np.stack(averages), targets, self.agents)
        return out


class _Follow:
    """The viewer's subscriptions and its loop state."""

    def __init__(self, session, keys: Keys, inbox: Inbox) -> None:
        self.world_gone = threading.Event()
        self.subscribers = [session.declare_subscriber(key, inbox.callback)
                            for key in (keys.truth, keys.control, keys.all_states)]
        self.subscribers.append(session.liveliness().declare_subscriber(
            keys.alive_role("world"), self._on_world, history=True))
        # declared after the subscribers: a world that sees it gets them too
        # (flowswarm world --wait-for-viewer waits for it before its first step)
        self.subscribers.append(session.liveliness().declare_token(
            keys.alive("viz", 0, int(time.time()) & 0xFFFFFFFF)))

    def _on_world(self, sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            self.world_gone.set()

    def close(self) -> None:
        for subscriber in self.subscribers:
            subscriber.undeclare()


class _Frames:
    """Frames to Rerun at most ``max_fps`` per wall second on average, in bursts of up to
    ``max_fps / 2`` (a token bucket), so that truths arriving unevenly are all logged."""

    def __init__(self, logger: SwarmLogger | None, max_fps: float) -> None:
        self.logger, self.max_fps, self.logged = logger, max_fps, 0
        self.burst = self.budget = max(2.0, max_fps / 2.0)
        self.tick = time.monotonic()

    def refill(self, now: float) -> None:
        self.budget = min(self.burst, self.budget + (now - self.tick) * self.max_fps)
        self.tick = now

    def offer(self, live: LiveRun) -> None:
        """Log the live run's newest frame if it is new and the budget allows."""
        if self.logger is not None and live.fresh and self.budget >= 1.0:
            frame = live.frame()
            self.budget -= 1.0
            if frame is not None:
                self.log(frame)

    def log(self, frame: Frame) -> None:
        self.logger.log(frame)
        self.logged += 1


def _follow(live: LiveRun, inbox: Inbox, follow: _Follow, frames: _Frames,
            stop: threading.Event, linger: float) -> str | None:
    """Handle samples and log frames until the run stops (then ``linger`` s more) or
    ``stop``; returns why the world left without a stop, if it did."""
    started, stop_at, hinted, orphaned = time.monotonic(), None, False, None
    while not stop.is_set():
        for key, payload in inbox.take(0.05):
            if live.is_truth(key):
                frames.offer(live)  # a newer truth is about to replace one not logged yet
            live.handle(key, payload)
        now = time.monotonic()
        frames.refill(now)
        if not hinted and live.truth is None and now - started > 10.0:
            hinted = True
            log.warning("viz: nothing on %s after 10 s; check --run-id and --connect",
                        live.keys.truth)
        if follow.world_gone.is_set() and live.stop_reason is None:
            live.stop_reason = orphaned = "the world left without a stop"
            log.warning("viz: %s", orphaned)
        if live.stop_reason is not None and stop_at is None:
            stop_at = now + linger
        if stop_at is not None and now >= stop_at:
            break
        frames.offer(live)
    return orphaned


def run_viz(spec: RunSpec, endpoints: Endpoints, sink_mode: str, sink_target: str | None,
            focus_agent: int, *, max_fps: float = 30.0, linger: float = 0.5,
            stop: threading.Event | None = None) -> int:
    """Follow the run of ``spec`` over Zenoh and log it to Rerun until it stops.

    Returns 0 after the world's stop, 3 when the world left without one, 130
    when interrupted.
    """
    flow = build_flow(spec)
    keys = Keys(default_prefix(spec.runtime.run_id))
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, lambda *_: stop.set())
    sink = open_recording(sink_mode, sink_target, "flowswarm",
                          f"{spec.scenario}-{spec.runtime.run_id}",
                          blueprint=for_run(spec, flow, focus_agent))
    live, inbox = LiveRun(spec, flow, keys), Inbox(capacity=4096)
    orphaned, frames = None, _Frames(None, max_fps)
    try:
        if sink.recording is not None:
            frames.logger = SwarmLogger(sink.recording, spec, flow, focus_agent, batch=1)
        with open_session(endpoints) as session:
            follow = _Follow(session, keys, inbox)
            log.info("viz following %s (%d agents) -> rerun %s", keys.prefix, live.agents,
                     sink_mode)
            orphaned = _follow(live, inbox, follow, frames, stop, linger)
            frame = live.frame(final=True) if live.dirty else None
            if frames.logger is not None:
                if frame is not None:
                    frames.log(frame)
                frames.logger.flush()
            follow.close()
    finally:
        sink.close()
    live.counters["inbox_overflow"] = inbox.overflow
    log.info("viz done (%s): %d frames logged, %s", live.stop_reason or "interrupted",
             frames.logged, dict(live.counters))
    if live.stop_reason is None:
        return 130
    return 3 if orphaned else 0
