"""The Rerun entities of one swarm frame, shared by the live viewer and the engine.

:class:`SwarmLogger` writes the same entity tree whether the frames come from
the in-process engine (:func:`viz.cli.engine_observer`) or from Zenoh
(:mod:`viz.node`), so both look the same in the viewer. Entity paths
(:data:`ENTITY_PATHS`)::

    swarm/domain                 static   LineStrips2D  the domain boundary
    flow/true                    static   Arrows2D      the true flow on a grid (grey)
    swarm/agents                          Points2D      true positions, one batch, labels, colours
    swarm/headings                        Arrows2D      unit headings e^{i theta}
    swarm/velocity                        Arrows2D      inertial velocities e^{i theta} + f(r)
    swarm/trails                          LineStrips2D  the last ``trail`` positions of each agent
    swarm/centres                         Points2D      true circle centres c_k
    swarm/centre_estimates                Points2D      the centres the agents sent
    swarm/target                          LineStrips2D  circle of radius 1/|omega0| about mean(c)
    swarm/graph                           LineStrips2D  communication edges (undirected pairs)
    flow/estimate/focus                   Arrows2D      fhat of the focus agent (gold)
    flow/estimate/mean                    Arrows2D      fhat of the swarm-mean estimate
    flow/error/focus                      Image         percent flow error of the focus agent
    metrics/coef_rmse                     Scalars       per agent + centralized (in-span flows)
    metrics/flow_rmse                     Scalars       per agent + centralized
    metrics/center_spread, metrics/radius_error, metrics/consensus_disagreement,
    metrics/estimate_gap                  Scalars
    network/<counter>                     Scalars       per agent: sent, received, late, missing,
                                                        rejected, dropped, injected_loss,
                                                        injected_delay (live runs)
    network/total                         Scalars       sums of sent, late, missing, rejected
    log/events                            TextLog       what the viewer noticed (live runs)

Every temporal row is on the ``sim_time`` (duration) and ``step`` (sequence)
timelines. Rerun's 2D views point y down, so y is logged as ``height - y``:
north is up on screen, exactly as in the report figures.

Speed: the per-frame entities are buffered and sent as columns
(``send_columns``), ``batch`` frames at a time; styling (colours, labels,
radii, series names, arrow origins) is logged once as static data. The flow
estimate arrows and the error image are refreshed every ``map_every`` seconds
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
from simworld.metrics import FlowGrid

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
ESTIMATE_FOCUS = "flow/estimate/focus"
ESTIMATE_MEAN = "flow/estimate/mean"
ERROR_MAP = "flow/error/focus"
EVENTS = "log/events"
COEF_RMSE = "metrics/coef_rmse"
FLOW_RMSE = "metrics/flow_rmse"
SCALAR_METRICS = ("center_spread", "radius_error", "consensus_disagreement", "estimate_gap")
#: Agent counters shown under ``network/`` (from the agents' state messages).
COUNTERS = (
    "sent", "received", "late", "missing", "rejected", "dropped", "injected_loss",
    "injected_delay",
)
NETWORK_TOTAL = "network/total"
TOTAL_COUNTERS = ("sent", "late", "missing", "rejected")

#: Entities every frame of every run writes (engine and live).
FRAME_ENTITIES = (AGENTS, HEADINGS, VELOCITY, TRAILS, CENTRES, TARGET, GRAPH)
ENTITY_PATHS = (
    DOMAIN, TRUE_FLOW, *FRAME_ENTITIES, CENTRE_ESTIMATES, ESTIMATE_FOCUS, ESTIMATE_MEAN,
    ERROR_MAP, COEF_RMSE, FLOW_RMSE, *(f"metrics/{name}" for name in SCALAR_METRICS),
    *(f"network/{name}" for name in COUNTERS), NETWORK_TOTAL, EVENTS,
)

GREY = (150, 150, 150)
GOLD = (230, 170, 0)
DARK_GOLD = (170, 110, 0)
BLACK = (20, 20, 20)
#: Largest percent error of the colour scale of the error map (clipped above).
ERROR_SCALE = 100.0
# a 12-colour qualitative palette (tab10 plus two)
_PALETTE = np.array(
    [
        (31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189), (140, 86, 75),
        (214, 39, 40), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
        (57, 59, 121), (99, 121, 57),
    ],
    dtype=np.uint8,
)
# viridis at 9 stops, for the error map without matplotlib
_VIRIDIS = np.array(
    [
        (68, 1, 84), (71, 44, 122), (59, 81, 139), (44, 113, 142), (33, 144, 141),
        (39, 173, 129), (92, 200, 99), (170, 220, 50), (253, 231, 37),
    ],
    dtype=float,
)


def agent_colours(agents: int) -> np.ndarray:
    """One RGB colour per agent, ``(agents, 3)`` uint8."""
    return _PALETTE[np.arange(agents) % len(_PALETTE)]


def colourize(values: np.ndarray, top: float = ERROR_SCALE) -> np.ndarray:
    """Map ``values`` in ``[0, top]`` to viridis RGB (uint8); NaN becomes grey."""
    scaled = np.clip(np.nan_to_num(values, nan=0.0) / top, 0.0, 1.0) * (len(_VIRIDIS) - 1)
    low = np.floor(scaled).astype(int).clip(0, len(_VIRIDIS) - 2)
    frac = (scaled - low)[..., None]
    rgb = _VIRIDIS[low] * (1.0 - frac) + _VIRIDIS[low + 1] * frac
    rgb[np.isnan(values)] = GREY
    return rgb.round().astype(np.uint8)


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
        SPEC section 10 metrics, keyed as :data:`simworld.metrics.SERIES`;
        ``None`` values are not logged.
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


class SwarmLogger:
    """Logs swarm frames of one scenario into a Rerun recording.

    Parameters
    ----------
    recording : rerun.RecordingStream
        Where to log (its sink is set up by :func:`viz.sinks.open_recording`).
    spec : RunSpec
    flow : Flowfield
        The run's true flow.
        The run; gives the domain, the true flow, the basis and the graph.
    focus_agent : int
        The agent whose estimate and error map are shown.
    trail_seconds : float
        Simulated seconds of trajectory drawn behind each agent.
    trail_points : int
        Points per trail (the trail is sampled every ``trail_seconds / trail_points``).
    map_every : float
        Simulated seconds between refreshes of the estimated flow and the error map.
    batch : int
        Frames buffered before they are sent (1 for live viewing).
    arrow_grid : int
        Arrows per side of the flow-arrow grids.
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
        map_every: float = 1.0,
        batch: int = 256,
        arrow_grid: int = 11,
    ) -> None:
        if not 0 <= focus_agent < spec.agents:
            raise ValueError(f"focus agent must be in [0, {spec.agents - 1}], got {focus_agent}")
        self.recording = recording
        self.spec, self.flow = spec, flow
        self.focus = focus_agent
        self.agents = spec.agents
        self.height = float(spec.domain.height)
        self.width = float(spec.domain.width)
        self.radius = 1.0 / abs(spec.omega0)
        self.trail: deque[tuple[float, np.ndarray]] = deque(maxlen=max(2, trail_points))
        self.trail_seconds = float(trail_seconds)
        self.map_every = float(map_every)
        self.batch = max(1, int(batch))
        self.arrows = FlowGrid.build(spec.basis, flow, arrow_grid)
        self.grid = FlowGrid.build(spec.basis, flow, int(spec.output.grid))
        self.edges = _undirected_edges(spec.graph.in_neighbours)
        self.colours = agent_colours(self.agents)
        self._columns: dict[str, _Columns] = {}
        self._pending = 0
        self._last_map = -np.inf
        self._network_styled = False
        self.frames = 0
        self._log_static()

    # -- coordinates ---------------------------------------------------------------
    def xy(self, z: np.ndarray) -> np.ndarray:
        """Complex positions -> ``(..., 2)`` float32 screen points (y flipped)."""
        z = np.asarray(z)
        return np.stack([z.real, self.height - z.imag], axis=-1).astype(np.float32)

    @staticmethod
    def uv(w: np.ndarray) -> np.ndarray:
        """Complex vectors -> ``(..., 2)`` float32 screen vectors (y flipped)."""
        w = np.asarray(w)
        return np.stack([w.real, -w.imag], axis=-1).astype(np.float32)

    # -- static styling --------------------------------------------------------------
    def _log_static(self) -> None:
        rec, n = self.recording, self.agents
        w, h = self.width, self.height
        rec.log(
            DOMAIN,
            rr.LineStrips2D([[[0, 0], [w, 0], [w, h], [0, h], [0, 0]]], colors=GREY, radii=0.02),
            static=True,
        )
        rec.log(
            TRUE_FLOW,
            rr.Arrows2D(
                origins=self.xy(self.arrows.points), vectors=self.uv(self.arrows.truth),
                colors=GREY, radii=0.015, draw_order=1.0,
            ),
            static=True,
        )
        radii = np.full(n, 0.09, dtype=np.float32)
        radii[self.focus] = 0.16
        labels = [f"{k}" for k in range(n)]
        labels[self.focus] = f"{self.focus} (focus)"
        rec.log(
            AGENTS,
            rr.Points2D.from_fields(colors=self.colours, radii=radii, labels=labels,
                                    draw_order=10.0),
            static=True,
        )
        rec.log(HEADINGS, rr.Arrows2D.from_fields(colors=self.colours, radii=0.02,
                                                   draw_order=9.0), static=True)
        rec.log(VELOCITY, rr.Arrows2D.from_fields(colors=BLACK, radii=0.015, draw_order=8.0),
                static=True)
        rec.log(TRAILS, rr.LineStrips2D.from_fields(colors=self.colours, radii=0.012,
                                                     draw_order=5.0), static=True)
        rec.log(CENTRES, rr.Points2D.from_fields(colors=self.colours, radii=0.04,
                                                  draw_order=7.0), static=True)
        rec.log(CENTRE_ESTIMATES, rr.Points2D.from_fields(colors=GOLD, radii=0.03,
                                                           draw_order=6.5), static=True)
        rec.log(TARGET, rr.LineStrips2D.from_fields(colors=(200, 60, 60), radii=0.015,
                                                     draw_order=4.0), static=True)
        rec.log(GRAPH, rr.LineStrips2D.from_fields(colors=(190, 190, 220), radii=0.008,
                                                    draw_order=3.0), static=True)
        origins = self.xy(self.arrows.points)
        rec.log(ESTIMATE_FOCUS, rr.Arrows2D.from_fields(origins=origins, colors=GOLD,
                                                         radii=0.02, draw_order=2.0), static=True)
        rec.log(ESTIMATE_MEAN, rr.Arrows2D.from_fields(origins=origins, colors=DARK_GOLD,
                                                        radii=0.012, draw_order=2.5), static=True)
        names = [f"agent {k}" for k in range(n)] + ["centralized"]
        colours = np.vstack([self.colours, np.array([BLACK], np.uint8)])
        widths = np.full(n + 1, 1.0, dtype=np.float32)
        widths[self.focus] = 2.5
        widths[-1] = 3.0
        for entity in (COEF_RMSE, FLOW_RMSE):
            rec.log(entity, rr.SeriesLines(names=names, colors=colours, widths=widths),
                    static=True)
        for name in SCALAR_METRICS:
            rec.log(f"metrics/{name}", rr.SeriesLines(names=name, widths=2.0), static=True)

    def _style_network(self) -> None:
        names = [f"agent {k}" for k in range(self.agents)]
        for counter in COUNTERS:
            self.recording.log(
                f"network/{counter}", rr.SeriesLines(names=names, colors=self.colours),
                static=True,
            )
        self.recording.log(NETWORK_TOTAL, rr.SeriesLines(names=list(TOTAL_COUNTERS)),
                           static=True)
        self._network_styled = True

    # -- frames ----------------------------------------------------------------------
    def _row(self, entity: str, archetype: type, t: float, step: int, **fields) -> None:
        columns = self._columns.get(entity)
        if columns is None:
            columns = self._columns[entity] = _Columns(archetype)
        columns.add(t, step, **fields)

    def log(self, frame: Frame) -> None:
        """Log one frame (buffered: sent every ``batch`` frames and by :meth:`flush`)."""
        t, step = float(frame.t), int(frame.step)
        if frame.positions is not None:
            self._log_swarm(frame, t, step)
        et = t if frame.estimate_t is None else float(frame.estimate_t)
        es = step if frame.estimate_step is None else int(frame.estimate_step)
        if frame.agent_centres is not None:
            self._row(CENTRE_ESTIMATES, rr.Points2D, et, es,
                      positions=self.xy(np.asarray(frame.agent_centres, dtype=complex)))
        if frame.metrics is not None:
            self._log_metrics(frame.metrics, t, step, et, es)
        if frame.counters:
            self._log_counters(frame.counters, et, es)
        if frame.estimates is not None and (frame.final or et - self._last_map >= self.map_every
                                            - 1e-9):
            self._log_maps(np.asarray(frame.estimates), et, es)
        self.frames += 1
        self._pending += 1
        if self._pending >= self.batch:
            self.send()

    def _log_swarm(self, frame: Frame, t: float, step: int) -> None:
        """The true state: agents, headings, velocities, trails, centres, graph."""
        flow = self.flow
        positions = np.asarray(frame.positions, dtype=complex).copy()
        headings = np.asarray(frame.headings, dtype=float)
        local_flow = flow.velocity(positions)
        centres = frame.centres
        if centres is None:
            _, unit = course(headings, local_flow)
            centres = circle_centre(positions, unit, self.spec.omega0)
        points = self.xy(positions)
        self._row(AGENTS, rr.Points2D, t, step, positions=points)
        self._row(HEADINGS, rr.Arrows2D, t, step, origins=points,
                  vectors=self.uv(0.35 * np.exp(1j * headings)))
        self._row(VELOCITY, rr.Arrows2D, t, step, origins=points,
                  vectors=self.uv(0.35 * (np.exp(1j * headings) + local_flow)))
        self._row(TRAILS, rr.LineStrips2D, t, step, strips=self._trail(t, points))
        centres = np.asarray(centres, dtype=complex)
        self._row(CENTRES, rr.Points2D, t, step, positions=self.xy(centres))
        circle = centres.mean() + self.radius * np.exp(1j * np.linspace(0, 2 * np.pi, 65))
        self._row(TARGET, rr.LineStrips2D, t, step, strips=self.xy(circle)[None])
        if len(self.edges):
            self._row(GRAPH, rr.LineStrips2D, t, step, strips=points[self.edges])

    def _trail(self, t: float, points: np.ndarray) -> np.ndarray:
        """``(N, trail_points + 1, 2)`` strips: the sampled past and the current point."""
        trail = self.trail
        if trail and trail[-1][0] > t:  # time went back: start afresh
            trail.clear()
        while trail and trail[0][0] < t - self.trail_seconds:
            trail.popleft()
        spacing = self.trail_seconds / trail.maxlen
        if not trail or t - trail[-1][0] >= spacing - 1e-9:
            trail.append((t, points))
        history = [p for _, p in trail]
        if trail[-1][0] != t:
            history.append(points)
        history = [history[0]] * (trail.maxlen + 1 - len(history)) + history
        return np.ascontiguousarray(np.stack(history, axis=1))

    def _log_metrics(self, metrics: Mapping[str, Any], t: float, step: int, et: float,
                     es: int) -> None:
        for entity, name in ((COEF_RMSE, "coef_rmse"), (FLOW_RMSE, "flow_rmse")):
            per_agent = metrics.get(name)
            if per_agent is None:
                continue
            central = metrics.get(f"{name}_centralized")
            values = np.append(np.asarray(per_agent, dtype=float),
                               np.nan if central is None else float(central))
            self._row(entity, rr.Scalars, et, es, scalars=values)
        for name in SCALAR_METRICS:
            value = metrics.get(name)
            if value is None or not np.isfinite(value):
                continue
            when = (t, step) if name in ("center_spread", "radius_error") else (et, es)
            self._row(f"metrics/{name}", rr.Scalars, *when,
                      scalars=np.array([float(value)]))

    def _log_counters(self, counters: Mapping[int, Mapping[str, int]], t: float,
                      step: int) -> None:
        if not self._network_styled:
            self._style_network()
        table = np.full((len(COUNTERS), self.agents), np.nan)
        for agent, values in counters.items():
            if 0 <= agent < self.agents:
                table[:, agent] = [float(values.get(name, 0)) for name in COUNTERS]
        for row, counter in zip(table, COUNTERS, strict=True):
            self._row(f"network/{counter}", rr.Scalars, t, step, scalars=row)
        totals = [
            float(sum(values.get(name, 0) for values in counters.values()))
            for name in TOTAL_COUNTERS
        ]
        self._row(NETWORK_TOTAL, rr.Scalars, t, step, scalars=np.array(totals))

    def _log_maps(self, estimates: np.ndarray, t: float, step: int) -> None:
        """Estimated-flow arrows (focus agent, swarm mean) and the focus agent's error map."""
        self._last_map = t
        rec = self.recording
        rec.set_time("sim_time", duration=t)
        rec.set_time("step", sequence=step)
        focus = estimates[self.focus]
        if np.all(np.isfinite(focus)):
            rec.log(ESTIMATE_FOCUS, rr.Arrows2D.from_fields(
                vectors=self.uv(on_grid(self.arrows, focus))))
            rec.log(ERROR_MAP, rr.Image(colourize(np.ascontiguousarray(
                percent_error(self.grid, focus)[::-1])), color_model="RGB"))
        heard = np.all(np.isfinite(estimates), axis=1)
        if heard.any():
            mean = estimates[heard].mean(axis=0)
            rec.log(ESTIMATE_MEAN, rr.Arrows2D.from_fields(
                vectors=self.uv(on_grid(self.arrows, mean))))

    def note(self, text: str, t: float | None = None) -> None:
        """A line in the ``log/events`` text log (at ``t``, or the last frame's time)."""
        if t is not None:
            self.recording.set_time("sim_time", duration=t)
        self.recording.log(EVENTS, rr.TextLog(text, level=rr.TextLogLevel.WARN))

    def send(self) -> int:
        """Send the buffered rows as columns; returns the number of rows sent."""
        rows = sum(columns.send(self.recording, entity)
                   for entity, columns in self._columns.items())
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


def percent_error(grid: FlowGrid, coefficients: np.ndarray) -> np.ndarray:
    """``100 |fhat - f| / |f|`` on the grid, shaped ``(y, x)``; NaN where ``f = 0``."""
    speed = np.abs(grid.truth)
    error = np.abs(on_grid(grid, coefficients) - grid.truth)
    with np.errstate(divide="ignore", invalid="ignore"):
        percent = np.where(speed > 0, 100.0 * error / speed, np.nan)
    return percent.reshape(grid.shape)


def _undirected_edges(in_neighbours) -> np.ndarray:
    """``(E, 2)`` agent index pairs, one per undirected edge of the graph."""
    pairs = sorted({
        (min(j, k), max(j, k)) for k, nbrs in enumerate(in_neighbours) for j in nbrs if j != k
    })
    return np.array(pairs, dtype=np.intp).reshape(-1, 2)
