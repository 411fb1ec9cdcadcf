"""The Rerun entities of one swarm frame, shared by the live viewer and the engine.

:class:`SwarmLogger` writes the same entity tree whether the frames come from
the in-process engine (:func:`viz.engine_view.engine_observer`) or from Zenoh
(:mod:`viz.node`), so both look the same in the viewer. Entity paths
(:data:`ENTITY_PATHS`)::

    swarm/domain                 static   LineStrips2D  the domain boundary
    flow/true                    static   Arrows2D      the true flow on a grid (grey; on the
                                                       timeline when the flow changes)
    swarm/agents                          Points2D      true positions, one batch, labels, colours
    swarm/headings                        Arrows2D      unit headings e^{i theta}
    swarm/velocity                        Arrows2D      inertial velocities e^{i theta} + f(r)
    swarm/trails                          LineStrips2D  the last ``trail`` positions of each agent
    swarm/centres                         Points2D      true circle centres c_k
    swarm/centre_estimates                Points2D      the centres the agents sent
    swarm/target                          LineStrips2D  circle of radius 1/|omega0| about mean(c)
    swarm/graph                           LineStrips2D  communication edges (undirected pairs)
    swarm/follow                          Transform3D   translation to mean(c): the origin of
                                                        the view that follows the formation
    flow/estimate/focus                   Arrows2D      fhat of the focus agent (gold), |fhat|
                                                        clipped at ``estimator.clip``
    flow/estimate/mean                    Arrows2D      fhat of the swarm-mean estimate, clipped
    flow/error/focus                      DepthImage    log10 of the focus agent's percent flow
                                                        error (viridis, fixed range 1-1000 %),
                                                        placed on the domain (static Transform3D)
    flow/error/scale             static   DepthImage    the colour bar of that map
    flow/error/scale_labels      static   Points2D      its labels (1 %, 10 %, 100 %, 1000 %)
    metrics/coef_rmse                     Scalars       per agent + centralized (in-span flows)
    metrics/flow_rmse                     Scalars       per agent + centralized (whole domain)
    metrics/flow_rmse_path                Scalars       per agent + centralized (last orbit's path)
    metrics/log10_coef_rmse               Scalars       log10: worst, median, focus agent,
                                                        centralized
    metrics/log10_flow_rmse_path          Scalars       log10: worst, median, focus, centralized
    metrics/log10_flow_rmse               Scalars       log10: worst, median, centralized, no flow
    metrics/log10_estimate_gap            Scalars       log10 of the estimate gap
    metrics/per_agent/log10_coef_rmse     Scalars       log10, one series per agent
    metrics/per_agent/log10_flow_rmse_path  Scalars     log10, one series per agent
    metrics/center_spread, metrics/radius_error, metrics/consensus_disagreement,
    metrics/estimate_gap                  Scalars
    network/<counter>                     Scalars       per agent: sent, received, late, missing,
                                                        rejected, dropped, injected_loss,
                                                        injected_delay (live runs)
    network/total                         Scalars       sums of sent, late, missing, rejected
    log/events                            TextLog       what the viewer noticed (live runs)

Rerun 0.41 has no logarithmic plot axis, so the error series the dashboard
plots are logged as base-10 logarithms, in entities named ``log10_*`` (the
plain values stay beside them). The summary series (worst and median agent,
the focus agent, the centralized filter) keep the legend short for any N;
the per-agent series are in their own views, legend off, named on hover.

Every temporal row is on the ``sim_time`` (duration) and ``step`` (sequence)
timelines. Rerun's 2D views point y down, so y is logged as ``height - y``:
north is up on screen, exactly as in the report figures.

Speed: the per-frame entities are buffered and sent as columns
(``send_columns``), ``batch`` frames at a time; styling (colours, labels,
radii, series names, arrow origins) is logged once as static data. The flow
estimate arrows and the error map are refreshed every ``map_every`` seconds
of simulated time.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import rerun as rr

from agent.spec import RunSpec
from agent.steering import circle_centre, course
from simworld.flowfields import Flowfield
from simworld.metrics import FlowGrid, path_flow_error

DOMAIN = "swarm/domain"
TRUE_FLOW = "flow/true"
AGENTS = "swarm/agents"
HEADINGS = "swarm/headings"
VELOCITY = "swarm/velocity"
TRAILS = "swarm/trails"
CENTRES = "swarm/centres"
CENTRE_ESTIMATES = "swarm/centre_estimates"
TARGET = "swarm/target"
GRAPH = "swarm/graph"
FOLLOW = "swarm/follow"
ESTIMATE_FOCUS = "flow/estimate/focus"
ESTIMATE_MEAN = "flow/estimate/mean"
ERROR_MAP = "flow/error/focus"
ERROR_SCALE_BAR = "flow/error/scale"
ERROR_SCALE_LABELS = "flow/error/scale_labels"
EVENTS = "log/events"
COEF_RMSE = "metrics/coef_rmse"
FLOW_RMSE = "metrics/flow_rmse"
FLOW_RMSE_PATH = "metrics/flow_rmse_path"
LOG_COEF_RMSE = "metrics/log10_coef_rmse"
LOG_FLOW_RMSE_PATH = "metrics/log10_flow_rmse_path"
LOG_FLOW_RMSE = "metrics/log10_flow_rmse"
LOG_ESTIMATE_GAP = "metrics/log10_estimate_gap"
PER_AGENT_LOG_COEF_RMSE = "metrics/per_agent/log10_coef_rmse"
PER_AGENT_LOG_FLOW_RMSE_PATH = "metrics/per_agent/log10_flow_rmse_path"
#: The log10 entities and what each holds.
LOG10_ENTITIES = (LOG_COEF_RMSE, LOG_FLOW_RMSE_PATH, LOG_FLOW_RMSE, LOG_ESTIMATE_GAP,
                  PER_AGENT_LOG_COEF_RMSE, PER_AGENT_LOG_FLOW_RMSE_PATH)
SCALAR_METRICS = ("center_spread", "radius_error", "consensus_disagreement", "estimate_gap")
#: Agent counters shown under ``network/`` (from the agents' state messages).
COUNTERS = (
    "sent", "received", "late", "missing", "rejected", "dropped", "injected_loss",
    "injected_delay",
)
NETWORK_TOTAL = "network/total"
TOTAL_COUNTERS = ("sent", "late", "missing", "rejected")
#: Edge payload bytes per agent-step between two frames (the agents' ``bytes_sent_edge``),
#: the figure ``summary.json``'s ``wire`` block gives for the whole run.
NETWORK_WIRE = "network/wire"

#: Entities every frame of every run writes (engine and live).
FRAME_ENTITIES = (AGENTS, HEADINGS, VELOCITY, TRAILS, CENTRES, TARGET, GRAPH, FOLLOW)
ENTITY_PATHS = (
    DOMAIN, TRUE_FLOW, *FRAME_ENTITIES, CENTRE_ESTIMATES, ESTIMATE_FOCUS, ESTIMATE_MEAN,
    ERROR_MAP, ERROR_SCALE_BAR, ERROR_SCALE_LABELS, COEF_RMSE, FLOW_RMSE, FLOW_RMSE_PATH,
    *LOG10_ENTITIES, *(f"metrics/{name}" for name in SCALAR_METRICS),
    *(f"network/{name}" for name in COUNTERS), NETWORK_TOTAL, NETWORK_WIRE, EVENTS,
)

GREY = (150, 150, 150)
GOLD = (230, 170, 0)
DARK_GOLD = (170, 110, 0)
BLACK = (20, 20, 20)
WORST = (214, 39, 40)
MEDIAN = (31, 119, 180)
#: The error map's colour scale: log10 of the percent error from 1 % to 1000 % (clipped).
ERROR_LOG10_RANGE = (0.0, 3.0)
ERROR_COLORMAP = "viridis"
#: Percent errors labelled on the colour bar.
ERROR_TICKS = (1.0, 10.0, 100.0, 1000.0)
#: Values below this are logged as it in the log10 series (log10 of 0 is -inf).
LOG_FLOOR = 1e-15
#: Swarms up to this size have every agent labelled in the 2D views.
LABELLED = 12
#: Names of the summary series of the log10 error entities.
SUMMARY_SERIES = ("worst agent", "median agent")
# a 12-colour qualitative palette (tab10 plus two)
_PALETTE = np.array(
    [
        (31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189), (140, 86, 75),
        (214, 39, 40), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
        (57, 59, 121), (99, 121, 57),
    ],
    dtype=np.uint8,
)


def agent_colours(agents: int) -> np.ndarray:
    """One RGB colour per agent, ``(agents, 3)`` uint8."""
    return _PALETTE[np.arange(agents) % len(_PALETTE)]


def log10(values: Any) -> np.ndarray:
    """``log10`` of ``values`` floored at :data:`LOG_FLOOR`; NaN stays NaN (a gap)."""
    values = np.asarray(values, dtype=float)
    with np.errstate(invalid="ignore"):
        return np.log10(np.where(np.isnan(values), np.nan, np.maximum(values, LOG_FLOOR)))


def summary_row(per_agent: Any, focus: int | None, *extra: float | None) -> np.ndarray | None:
    """``[worst, median, (per_agent[focus]), *extra]`` over the agents heard from."""
    values = np.asarray(per_agent, dtype=float)
    heard = values[np.isfinite(values)]
    if not heard.size:
        return None
    row = [float(heard.max()), float(np.median(heard))]
    if focus is not None:
        row.append(float(values[focus]))
    row += [np.nan if value is None else float(value) for value in extra]
    return np.array(row)


@dataclass
class Frame:
    """What one frame shows; arrays are copied where they are kept.

    Parameters
    ----------
    step, t : int, float
        Step and simulated time of the true state.
    positions : complex array (N,) or None
        True positions; ``None`` logs only the estimates, metrics and counters
        (a last frame whose true state was logged already).
    headings : float array (N,)
        True headings.
    centres : complex array (N,), optional
        True circle centres; computed from the true flow when missing.
    estimates : complex array (N, l), optional
        Every agent's coefficient estimate (rows of NaN for agents not heard from).
    centralized : complex array (l,), optional
        The centralized estimate.
    agent_centres : complex array (N,), optional
        The circle centres the agents computed (from their estimates).
    metrics : mapping, optional
        docs/method.md, section 10 metrics, keyed as :data:`simworld.metrics.SERIES`;
        ``None`` values are not logged. Without ``flow_rmse_path`` (the live
        viewer), the logger computes it from the true positions it was given
        over the last orbit and ``estimates`` / ``centralized``.
    counters : mapping of int to mapping, optional
        Each agent's message counters (live runs).
    estimate_step, estimate_t : int, float, optional
        When the estimates (and the metrics derived from them) are from another
        step than the true state; default ``step`` and ``t``.
    final : bool
        The last frame of a run: the flow maps are refreshed whatever the rate.
    """

    step: int
    t: float
    positions: np.ndarray | None
    headings: np.ndarray | None
    centres: np.ndarray | None = None
    estimates: np.ndarray | None = None
    centralized: np.ndarray | None = None
    agent_centres: np.ndarray | None = None
    metrics: Mapping[str, Any] | None = None
    counters: Mapping[int, Mapping[str, int]] | None = None
    estimate_step: int | None = None
    estimate_t: float | None = None
    final: bool = False


class _Columns:
    """Rows of one entity, buffered until :meth:`send` turns them into columns."""

    def __init__(self, archetype: type) -> None:
        self.archetype = archetype
        self.times: list[float] = []
        self.steps: list[int] = []
        self.lengths: list[int] = []
        self.fields: dict[str, list[np.ndarray]] = {}

    def add(self, t: float, step: int, **fields: np.ndarray) -> None:
        lengths = {len(value) for value in fields.values()}
        if len(lengths) != 1:
            raise ValueError(f"fields of one row differ in length: {lengths}")
        self.times.append(t)
        self.steps.append(step)
        self.lengths.append(lengths.pop())
        for name, value in fields.items():
            self.fields.setdefault(name, []).append(value)

    def send(self, recording: rr.RecordingStream, entity: str) -> int:
        rows = len(self.times)
        if rows == 1:  # one row: a plain log call is cheaper than a column batch
            recording.set_time("sim_time", duration=self.times[0])
            recording.set_time("step", sequence=self.steps[0])
            recording.log(entity, self.archetype.from_fields(
                **{name: values[0] for name, values in self.fields.items()}))
        elif rows:
            data = {name: np.concatenate(values) for name, values in self.fields.items()}
            recording.send_columns(
                entity,
                indexes=[
                    rr.TimeColumn("sim_time", duration=np.asarray(self.times)),
                    rr.TimeColumn("step", sequence=np.asarray(self.steps, dtype=np.int64)),
                ],
                columns=self.archetype.columns(**data).partition(self.lengths),
            )
        self.times, self.steps, self.lengths, self.fields = [], [], [], {}
        return rows


class _PathWindow:
    """The true positions of the last orbit, with the basis and the true flow there.

    The live viewer's metrics have no path flow error (the world's recorder
    computes it from every step); this computes the same figure from the true
    states the logger is given (every truth message, every other step).
    """

    def __init__(self, spec: RunSpec, flow: Flowfield) -> None:
        self.basis, self.flow = spec.basis, flow
        self.orbit = 2.0 * np.pi / abs(spec.omega0)
        self.samples: deque[tuple[float, np.ndarray, np.ndarray]] = deque()

    def add(self, t: float, positions: np.ndarray) -> None:
        if self.samples and self.samples[-1][0] > t:  # time went back: start afresh
            self.samples.clear()
        if self.samples and self.samples[-1][0] == t:
            return
        self.samples.append((t, self.basis.evaluate(positions),
                             self.flow.at(t).velocity(positions)))
        while self.samples and self.samples[0][0] < t - self.orbit:
            self.samples.popleft()

    def error(self, coefficients: np.ndarray) -> np.ndarray | None:
        if not self.samples:
            return None
        psi = np.concatenate([s[1] for s in self.samples])
        truth = np.concatenate([s[2] for s in self.samples])
        return path_flow_error(psi, truth, coefficients)


class _Canvas:
    """What every view draws with: the recording, screen coordinates, the agents'
    colours, and the rows buffered until they are sent as columns."""

    def __init__(self, recording: rr.RecordingStream, spec: RunSpec, flow: Flowfield,
                 focus: int) -> None:
        self.recording, self.spec, self.flow, self.focus = recording, spec, flow, focus
        self.agents = spec.agents
        self.height = float(spec.domain.height)
        self.width = float(spec.domain.width)
        self.colours = agent_colours(self.agents)
        self._columns: dict[str, _Columns] = {}

    def xy(self, z: np.ndarray) -> np.ndarray:
        """Complex positions -> ``(..., 2)`` float32 screen points (y flipped)."""
        z = np.asarray(z)
        return np.stack([z.real, self.height - z.imag], axis=-1).astype(np.float32)

    @staticmethod
    def uv(w: np.ndarray) -> np.ndarray:
        """Complex vectors -> ``(..., 2)`` float32 screen vectors (y flipped)."""
        w = np.asarray(w)
        return np.stack([w.real, -w.imag], axis=-1).astype(np.float32)

    def row(self, entity: str, archetype: type, t: float, step: int, **fields) -> None:
        columns = self._columns.get(entity)
        if columns is None:
            columns = self._columns[entity] = _Columns(archetype)
        columns.add(t, step, **fields)

    def send(self) -> int:
        return sum(columns.send(self.recording, entity)
                   for entity, columns in self._columns.items())


class _SwarmView:
    """The true state on the domain: agents, headings, velocities, trails, centres, the
    target circle, the graph, the camera that follows them, and the true flow."""

    def __init__(self, canvas: _Canvas, arrows: FlowGrid, trail_seconds: float,
                 trail_points: int) -> None:
        self.canvas, self.arrows = canvas, arrows
        self.radius = 1.0 / abs(canvas.spec.omega0)
        #: ``(t, positions, inertial velocities)`` of the frames of the last trail_seconds
        self.trail: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        self.trail_seconds = float(trail_seconds)
        self.trail_points = max(2, int(trail_points))
        self.edges = _undirected_edges(canvas.spec.graph.in_neighbours)
        self.path = _PathWindow(canvas.spec, canvas.flow)

    def log_static(self) -> None:
        canvas = self.canvas
        rec, n, focus, colours = canvas.recording, canvas.agents, canvas.focus, canvas.colours
        w, h = canvas.width, canvas.height
        rec.log(
            DOMAIN,
            rr.LineStrips2D([[[0, 0], [w, 0], [w, h], [0, h], [0, 0]]], colors=GREY, radii=0.02),
            static=True,
        )
        if canvas.flow.changes:  # the arrows follow the truth on the timeline (log)
            rec.log(TRUE_FLOW, rr.Arrows2D.from_fields(colors=GREY, radii=0.03,
                                                        draw_order=1.0), static=True)
        else:
            rec.log(
                TRUE_FLOW,
                rr.Arrows2D(
                    origins=canvas.xy(self.arrows.points), vectors=canvas.uv(self.arrows.truth),
                    colors=GREY, radii=0.03, draw_order=1.0,
                ),
                static=True,
            )
        radii = np.full(n, 0.09, dtype=np.float32)
        radii[focus] = 0.16
        # every agent labelled up to LABELLED agents; beyond, only the focus agent (the
        # others are told apart by colour, and named when hovered)
        labels = [f"{k}" if n <= LABELLED else "" for k in range(n)]
        labels[focus] = f"{focus} (focus)"
        rec.log(
            AGENTS,
            rr.Points2D.from_fields(colors=colours, radii=radii, labels=labels,
                                    draw_order=10.0),
            static=True,
        )
        rec.log(HEADINGS, rr.Arrows2D.from_fields(colors=colours, radii=0.02,
                                                   draw_order=9.0), static=True)
        rec.log(VELOCITY, rr.Arrows2D.from_fields(colors=BLACK, radii=0.015, draw_order=8.0),
                static=True)
        rec.log(TRAILS, rr.LineStrips2D.from_fields(colors=colours, radii=0.012,
                                                     draw_order=5.0), static=True)
        rec.log(CENTRES, rr.Points2D.from_fields(colors=colours, radii=0.04,
                                                  draw_order=7.0), static=True)
        rec.log(CENTRE_ESTIMATES, rr.Points2D.from_fields(colors=GOLD, radii=0.03,
                                                           draw_order=6.5), static=True)
        rec.log(TARGET, rr.LineStrips2D.from_fields(colors=(200, 60, 60), radii=0.015,
                                                     draw_order=4.0), static=True)
        rec.log(GRAPH, rr.LineStrips2D.from_fields(colors=(190, 190, 220), radii=0.008,
                                                    draw_order=3.0), static=True)

    def log(self, frame: Frame, t: float, step: int) -> None:
        canvas = self.canvas
        flow = canvas.flow.at(t)
        positions = np.asarray(frame.positions, dtype=complex).copy()
        headings = np.asarray(frame.headings, dtype=float)
        local_flow = flow.velocity(positions)
        centres = frame.centres
        if centres is None:
            _, unit = course(headings, local_flow)
            centres = circle_centre(positions, unit, canvas.spec.omega0)
        points = canvas.xy(positions)
        if canvas.flow.changes:
            canvas.row(TRUE_FLOW, rr.Arrows2D, t, step, origins=canvas.xy(self.arrows.points),
                       vectors=canvas.uv(flow.velocity(self.arrows.points)))
        canvas.row(AGENTS, rr.Points2D, t, step, positions=points)
        canvas.row(HEADINGS, rr.Arrows2D, t, step, origins=points,
                   vectors=canvas.uv(0.35 * np.exp(1j * headings)))
        canvas.row(VELOCITY, rr.Arrows2D, t, step, origins=points,
                   vectors=canvas.uv(0.35 * (np.exp(1j * headings) + local_flow)))
        inertial = np.exp(1j * headings) + local_flow
        canvas.row(TRAILS, rr.LineStrips2D, t, step,
                   strips=self.trail_strips(t, positions, inertial))
        centres = np.asarray(centres, dtype=complex)
        canvas.row(CENTRES, rr.Points2D, t, step, positions=canvas.xy(centres))
        middle = centres.mean()
        circle = middle + self.radius * np.exp(1j * np.linspace(0, 2 * np.pi, 65))
        canvas.row(TARGET, rr.LineStrips2D, t, step, strips=canvas.xy(circle)[None])
        if len(self.edges):
            canvas.row(GRAPH, rr.LineStrips2D, t, step, strips=points[self.edges])
        follow = np.zeros((1, 3), dtype=np.float32)
        follow[0, :2] = canvas.xy(middle)
        canvas.row(FOLLOW, rr.Transform3D, t, step, translation=follow)
        self.path.add(t, positions)

    def trail_strips(self, t: float, positions: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """``(N, trail_points + 1, 2)`` strips: each agent's path over the last
        ``trail_seconds``, at evenly spaced times up to now.

        Between the frames it was given (every step, or every few when the run
        records coarsely) the path is the cubic Hermite arc whose end tangents
        are the inertial velocities ``e^{i theta} + f(r)``: the curve flown, not
        a polygon. Before the first frame the trail waits at the first position.
        """
        trail = self.trail
        if trail and trail[-1][0] > t:  # time went back: start afresh
            trail.clear()
        if trail and trail[-1][0] == t:
            trail.pop()
        trail.append((t, positions, velocity))
        while len(trail) > 1 and trail[1][0] <= t - self.trail_seconds:
            trail.popleft()
        times = np.array([entry[0] for entry in trail])
        targets = np.maximum(np.linspace(t - self.trail_seconds, t, self.trail_points + 1),
                             times[0])
        if len(trail) == 1:
            curve = np.broadcast_to(positions, (len(targets), len(positions)))
        else:
            where = np.stack([entry[1] for entry in trail])
            speed = np.stack([entry[2] for entry in trail])
            i = np.clip(np.searchsorted(times, targets, side="right") - 1, 0, len(times) - 2)
            h = (times[i + 1] - times[i])[:, None]
            u = np.clip((targets - times[i])[:, None] / h, 0.0, 1.0)
            u2, u3 = u * u, u * u * u
            curve = ((2 * u3 - 3 * u2 + 1) * where[i] + (u3 - 2 * u2 + u) * h * speed[i]
                     + (-2 * u3 + 3 * u2) * where[i + 1] + (u3 - u2) * h * speed[i + 1])
        return np.ascontiguousarray(self.canvas.xy(curve.T))


class _MapView:
    """The estimated flow (focus agent, swarm mean) and the focus agent's error map, with
    its colour scale, refreshed every ``map_every`` simulated seconds."""

    def __init__(self, canvas: _Canvas, arrows: FlowGrid, grid: FlowGrid,
                 map_every: float) -> None:
        self.canvas, self.arrows, self.grid = canvas, arrows, grid
        self.map_every = float(map_every)
        #: Longest estimated-flow arrow drawn (longer ones are shortened to it).
        self.arrow_clip = float(canvas.spec.estimator.clip)
        self.last_map = -np.inf

    def log_static(self) -> None:
        canvas = self.canvas
        rec, w, h = canvas.recording, canvas.width, canvas.height
        origins = canvas.xy(self.arrows.points)
        rec.log(ESTIMATE_FOCUS, rr.Arrows2D.from_fields(origins=origins, colors=GOLD,
                                                         radii=0.014, draw_order=2.0), static=True)
        rec.log(ESTIMATE_MEAN, rr.Arrows2D.from_fields(origins=origins, colors=DARK_GOLD,
                                                        radii=0.012, draw_order=2.5), static=True)
        rows, cols = self.grid.shape
        sx, sy = w / (cols - 1), h / (rows - 1)
        # pixel centres on the grid points: pixel (i, r) covers [i - 1/2, i + 1/2] * sx
        rec.log(ERROR_MAP, rr.Transform3D(translation=[-0.5 * sx, -0.5 * sy, 0.0],
                                          scale=[sx, sy, 1.0]), static=True)
        low, high = ERROR_LOG10_RANGE
        width = 256
        strip = np.linspace(low, high, width, dtype=np.float32)[None, :].repeat(2, axis=0)
        top, thick = h + 0.3, 0.35
        rec.log(ERROR_SCALE_BAR, rr.Transform3D(translation=[0.0, top, 0.0],
                                                scale=[w / width, thick / 2, 1.0]), static=True)
        rec.log(ERROR_SCALE_BAR, rr.DepthImage(
            strip, meter=1.0, colormap=ERROR_COLORMAP, depth_range=ERROR_LOG10_RANGE,
            magnification_filter="Linear", draw_order=-5.0), static=True)
        ticks = np.log10(ERROR_TICKS)
        x = w * (ticks - low) / (high - low)
        labels = [f"{p:g} %" for p in ERROR_TICKS]
        labels[0] = f"<= {labels[0]}"
        labels[-1] = f">= {labels[-1]}"
        rec.log(ERROR_SCALE_LABELS, rr.Points2D(
            np.stack([x, np.full_like(x, top + thick + 0.05)], axis=-1).astype(np.float32),
            radii=0.06, colors=BLACK, labels=labels, show_labels=True, draw_order=20.0),
            static=True)

    def due(self, t: float, final: bool) -> bool:
        return final or t - self.last_map >= self.map_every - 1e-9

    def log(self, estimates: np.ndarray, t: float, step: int) -> None:
        canvas = self.canvas
        self.last_map = t
        rec = canvas.recording
        rec.set_time("sim_time", duration=t)
        rec.set_time("step", sequence=step)
        focus = estimates[canvas.focus]
        if np.all(np.isfinite(focus)):
            rec.log(ESTIMATE_FOCUS, rr.Arrows2D.from_fields(
                vectors=canvas.uv(clip_speed(on_grid(self.arrows, focus), self.arrow_clip))))
            rec.log(ERROR_MAP, rr.DepthImage(
                error_image(self.grid, focus), meter=1.0, colormap=ERROR_COLORMAP,
                depth_range=ERROR_LOG10_RANGE, magnification_filter="Linear",
                draw_order=-5.0))
        heard = np.all(np.isfinite(estimates), axis=1)
        if heard.any():
            mean = estimates[heard].mean(axis=0)
            rec.log(ESTIMATE_MEAN, rr.Arrows2D.from_fields(
                vectors=canvas.uv(clip_speed(on_grid(self.arrows, mean), self.arrow_clip))))


class _SeriesView:
    """The error and formation figures over time: per agent and as short summaries."""

    def __init__(self, canvas: _Canvas, path: _PathWindow) -> None:
        self.canvas, self.path = canvas, path

    def log_static(self) -> None:
        canvas = self.canvas
        rec, n, focus = canvas.recording, canvas.agents, canvas.focus
        names = [f"agent {k}" for k in range(n)] + ["centralized"]
        colours = np.vstack([canvas.colours, np.array([BLACK], np.uint8)])
        widths = np.full(n + 1, 1.0, dtype=np.float32)
        widths[focus] = 2.5
        widths[-1] = 3.0
        for entity in (COEF_RMSE, FLOW_RMSE, FLOW_RMSE_PATH):
            rec.log(entity, rr.SeriesLines(names=names, colors=colours, widths=widths),
                    static=True)
        agents_only = dict(names=names[:-1], colors=canvas.colours, widths=widths[:-1])
        for entity in (PER_AGENT_LOG_COEF_RMSE, PER_AGENT_LOG_FLOW_RMSE_PATH):
            rec.log(entity, rr.SeriesLines(**agents_only), static=True)
        summary = [*SUMMARY_SERIES, f"agent {focus} (focus)", "centralized"]
        summary_colours = [WORST, MEDIAN, GOLD, BLACK]
        summary_widths = [1.5, 1.5, 2.0, 2.5]
        for entity in (LOG_COEF_RMSE, LOG_FLOW_RMSE_PATH):
            rec.log(entity, rr.SeriesLines(names=summary, colors=summary_colours,
                                           widths=summary_widths), static=True)
        rec.log(LOG_FLOW_RMSE, rr.SeriesLines(
            names=[*SUMMARY_SERIES, "centralized", "no-flow estimate (RMS of |f|)"],
            colors=[WORST, MEDIAN, BLACK, GREY], widths=[1.5, 1.5, 2.5, 2.0]), static=True)
        rec.log(LOG_ESTIMATE_GAP, rr.SeriesLines(names="estimate gap", colors=WORST,
                                                 widths=2.0), static=True)
        for name in SCALAR_METRICS:
            rec.log(f"metrics/{name}", rr.SeriesLines(names=name, widths=2.0), static=True)

    def path_metrics(self, frame: Frame) -> dict:
        """Path flow errors from the positions of the last orbit (the live viewer)."""
        estimates = np.asarray(frame.estimates)
        out: dict = {}
        errors = self.path.error(estimates)
        if errors is not None:
            out["flow_rmse_path"] = errors
            if frame.centralized is not None:
                out["flow_rmse_path_centralized"] = float(
                    self.path.error(np.asarray(frame.centralized)[None])[0])
        return out

    def log(self, metrics: Mapping[str, Any], t: float, step: int, et: float,
            es: int) -> None:
        row = self.canvas.row
        for entity, name in ((COEF_RMSE, "coef_rmse"), (FLOW_RMSE, "flow_rmse"),
                             (FLOW_RMSE_PATH, "flow_rmse_path")):
            per_agent = metrics.get(name)
            if per_agent is None:
                continue
            central = metrics.get(f"{name}_centralized")
            values = np.append(np.asarray(per_agent, dtype=float),
                               np.nan if central is None else float(central))
            row(entity, rr.Scalars, et, es, scalars=values)
        self._log10(metrics, et, es)
        for name in SCALAR_METRICS:
            value = metrics.get(name)
            if value is None or not np.isfinite(value):
                continue
            when = (t, step) if name in ("center_spread", "radius_error") else (et, es)
            row(f"metrics/{name}", rr.Scalars, *when, scalars=np.array([float(value)]))

    def _log10(self, metrics: Mapping[str, Any], t: float, step: int) -> None:
        """The error series as log10: summaries (short legends) and per agent."""
        row, focus = self.canvas.row, self.canvas.focus
        for name, summary, per_agent in (
            ("coef_rmse", LOG_COEF_RMSE, PER_AGENT_LOG_COEF_RMSE),
            ("flow_rmse_path", LOG_FLOW_RMSE_PATH, PER_AGENT_LOG_FLOW_RMSE_PATH),
        ):
            values = metrics.get(name)
            if values is None:
                continue
            summed = summary_row(values, focus, metrics.get(f"{name}_centralized"))
            if summed is not None:
                row(summary, rr.Scalars, t, step, scalars=log10(summed))
                row(per_agent, rr.Scalars, t, step, scalars=log10(values))
        values = metrics.get("flow_rmse")
        if values is not None:
            summed = summary_row(values, None, metrics.get("flow_rmse_centralized"),
                                 metrics.get("flow_rmse_zero"))
            if summed is not None:
                row(LOG_FLOW_RMSE, rr.Scalars, t, step, scalars=log10(summed))
        gap = metrics.get("estimate_gap")
        if gap is not None and np.isfinite(gap):
            row(LOG_ESTIMATE_GAP, rr.Scalars, t, step, scalars=log10([gap]))


class _NetworkView:
    """The processes' counters per agent, the swarm's totals and the wire's bytes per
    agent-step (styled when the first counters come: the engine has none)."""

    def __init__(self, canvas: _Canvas) -> None:
        self.canvas = canvas
        self.styled = False
        #: ``(step, summed bytes_sent_edge)`` at the last frame with counters
        self.wire_mark: tuple[int, float] | None = None

    def _style(self) -> None:
        canvas = self.canvas
        names = [f"agent {k}" for k in range(canvas.agents)]
        for counter in COUNTERS:
            canvas.recording.log(
                f"network/{counter}", rr.SeriesLines(names=names, colors=canvas.colours),
                static=True,
            )
        canvas.recording.log(NETWORK_TOTAL, rr.SeriesLines(
            names=list(TOTAL_COUNTERS), colors=[MEDIAN, (255, 127, 14), WORST, (148, 103, 189)],
            widths=2.0), static=True)
        rate = float(canvas.spec.runtime.rate)
        canvas.recording.log(NETWORK_WIRE, rr.SeriesLines(
            names=f"edge bytes per agent-step (x {rate:g} steps/s = bytes/s per agent)",
            colors=MEDIAN, widths=2.0), static=True)
        self.styled = True

    def log(self, counters: Mapping[int, Mapping[str, int]], t: float, step: int) -> None:
        canvas = self.canvas
        if not self.styled:
            self._style()
        table = np.full((len(COUNTERS), canvas.agents), np.nan)
        for agent, values in counters.items():
            if 0 <= agent < canvas.agents:
                table[:, agent] = [float(values.get(name, 0)) for name in COUNTERS]
        for row, counter in zip(table, COUNTERS, strict=True):
            canvas.row(f"network/{counter}", rr.Scalars, t, step, scalars=row)
        totals = [
            float(sum(values.get(name, 0) for values in counters.values()))
            for name in TOTAL_COUNTERS
        ]
        canvas.row(NETWORK_TOTAL, rr.Scalars, t, step, scalars=np.array(totals))
        self._wire(counters, t, step)

    def _wire(self, counters: Mapping[int, Mapping[str, int]], t: float, step: int) -> None:
        """Edge bytes per agent-step since the last frame: the change of the swarm's
        ``bytes_sent_edge`` over the steps between, divided by N."""
        sent = float(sum(values.get("bytes_sent_edge", 0) for values in counters.values()))
        mark = self.wire_mark
        if mark is not None and sent == mark[1]:
            return  # no agent's state came since: nothing new to say
        self.wire_mark = (step, sent)
        if mark is None or step <= mark[0] or sent < mark[1]:
            return  # the first frame, or a restarted agent's counters began again
        per_agent_step = (sent - mark[1]) / ((step - mark[0]) * self.canvas.agents)
        self.canvas.row(NETWORK_WIRE, rr.Scalars, t, step, scalars=np.array([per_agent_step]))


class SwarmLogger:
    """Logs swarm frames of one scenario into a Rerun recording, one view at a time:
    the swarm on the domain, the estimated flow and error map, the figures over
    time, and the network.

    Parameters
    ----------
    recording : rerun.RecordingStream
        Where to log (its sink is set up by :func:`viz.sinks.open_recording`).
    spec : RunSpec
        The run; gives the domain, the basis, the graph and the arrow clip.
    flow : Flowfield
        The run's true flow.
    focus_agent : int
        The agent whose estimate and error map are shown.
    trail_seconds : float
        Simulated seconds of trajectory drawn behind each agent.
    trail_points : int
        Points per trail, evenly spaced in time.
    map_every : float
        Simulated seconds between refreshes of the estimated flow and the error map.
    batch : int
        Frames buffered before they are sent (1 for live viewing).
    arrow_grid : int
        Arrows per side of the flow-arrow grids.
    map_grid : int
        Pixels per side of the error map (at least the run's ``output.grid``).
    """

    def __init__(
        self,
        recording: rr.RecordingStream,
        spec: RunSpec,
        flow: Flowfield,
        focus_agent: int,
        *,
        trail_seconds: float = 10.0,
        trail_points: int = 50,
        map_every: float = 0.5,
        batch: int = 256,
        arrow_grid: int = 11,
        map_grid: int = 51,
    ) -> None:
        if not 0 <= focus_agent < spec.agents:
            raise ValueError(f"focus agent must be in [0, {spec.agents - 1}], got {focus_agent}")
        self.recording, self.spec, self.flow = recording, spec, flow
        self.canvas = _Canvas(recording, spec, flow, focus_agent)
        arrows = FlowGrid.build(spec.basis, flow, arrow_grid)
        grid = FlowGrid.build(spec.basis, flow, max(int(map_grid), int(spec.output.grid)))
        self.swarm = _SwarmView(self.canvas, arrows, trail_seconds, trail_points)
        self.maps = _MapView(self.canvas, arrows, grid, map_every)
        self.series = _SeriesView(self.canvas, self.swarm.path)
        self.network = _NetworkView(self.canvas)
        self.batch = max(1, int(batch))
        self._pending = 0
        self.frames = 0
        for view in (self.swarm, self.maps, self.series):
            view.log_static()

    @property
    def trail_seconds(self) -> float:
        return self.swarm.trail_seconds

    @property
    def trail_points(self) -> int:
        return self.swarm.trail_points

    def log(self, frame: Frame) -> None:
        """Log one frame (buffered: sent every ``batch`` frames and by :meth:`flush`)."""
        t, step = float(frame.t), int(frame.step)
        if frame.positions is not None:
            self.swarm.log(frame, t, step)
        et = t if frame.estimate_t is None else float(frame.estimate_t)
        es = step if frame.estimate_step is None else int(frame.estimate_step)
        if frame.agent_centres is not None:
            self.canvas.row(CENTRE_ESTIMATES, rr.Points2D, et, es, positions=self.canvas.xy(
                np.asarray(frame.agent_centres, dtype=complex)))
        if frame.metrics is not None:
            metrics = frame.metrics
            if "flow_rmse_path" not in metrics and frame.estimates is not None:
                metrics = {**metrics, **self.series.path_metrics(frame)}
            self.series.log(metrics, t, step, et, es)
        if frame.counters:
            self.network.log(frame.counters, et, es)
        if frame.estimates is not None and self.maps.due(et, frame.final):
            self.maps.log(np.asarray(frame.estimates), et, es)
        self.frames += 1
        self._pending += 1
        if self._pending >= self.batch:
            self.send()

    def note(self, text: str, t: float | None = None) -> None:
        """A line in the ``log/events`` text log (at ``t``, or the last frame's time)."""
        if t is not None:
            self.recording.set_time("sim_time", duration=t)
        self.recording.log(EVENTS, rr.TextLog(text, level=rr.TextLogLevel.WARN))

    def send(self) -> int:
        """Send the buffered rows as columns; returns the number of rows sent."""
        rows = self.canvas.send()
        self._pending = 0
        return rows

    def flush(self) -> None:
        """Send what is buffered and wait until the sink has it."""
        self.send()
        self.recording.flush()


def on_grid(grid: FlowGrid, coefficients: np.ndarray) -> np.ndarray:
    """``fhat`` on the grid points for coefficients ``(..., l)``.

    The same values as :meth:`FlowGrid.estimate`, by ``einsum``: these
    products are small, and a threaded BLAS burns more CPU on them than it
    saves, which a viewer sharing the machine with the swarm should not do.
    """
    return np.einsum("pj,...j->...p", grid.psi, coefficients)


def clip_speed(vectors: np.ndarray, limit: float) -> np.ndarray:
    """Complex ``vectors`` with any longer than ``limit`` shortened to it (same direction)."""
    speed = np.abs(vectors)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(speed > limit, vectors * (limit / speed), vectors)


def percent_error(grid: FlowGrid, coefficients: np.ndarray) -> np.ndarray:
    """``100 |fhat - f| / |f|`` on the grid, shaped ``(y, x)``; NaN where ``f = 0``."""
    speed = np.abs(grid.truth)
    error = np.abs(on_grid(grid, coefficients) - grid.truth)
    with np.errstate(divide="ignore", invalid="ignore"):
        percent = np.where(speed > 0, 100.0 * error / speed, np.nan)
    return percent.reshape(grid.shape)


def error_image(grid: FlowGrid, coefficients: np.ndarray) -> np.ndarray:
    """The error map as logged: ``log10`` of the percent error, clipped to
    :data:`ERROR_LOG10_RANGE`, north up (row 0 is the top of the domain), float32.

    Where the true flow is zero (no percent error) the map shows the top of the scale.
    """
    low, high = ERROR_LOG10_RANGE
    percent = percent_error(grid, coefficients)[::-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        value = np.log10(percent)
    value = np.clip(np.nan_to_num(value, nan=high, posinf=high, neginf=low), low, high)
    return np.ascontiguousarray(value, dtype=np.float32)


def _undirected_edges(in_neighbours) -> np.ndarray:
    """``(E, 2)`` agent index pairs, one per undirected edge of the graph."""
    pairs = sorted({
        (min(j, k), max(j, k)) for k, nbrs in enumerate(in_neighbours) for j in nbrs if j != k
    })
    return np.array(pairs, dtype=np.intp).reshape(-1, 2)
