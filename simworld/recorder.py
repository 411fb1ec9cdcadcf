"""What a run reports: the metrics over time, the states the figures need, and ``summary.json``.

The in-process engine and the world process feed the same :class:`Recorder`
(the world from the agents' published states), so both write the same
outputs (``docs/outputs.md``).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from agent import __version__
from agent.consensus import spectral_radius
from agent.information import CentralizedFilter
from agent.spec import RunSpec
from simworld import metrics
from simworld.flowfields import Flowfield

#: Times (s) of the percent-error maps besides the end, as in the note's Fig. 3.
MAP_TIMES = (10.0,)


@dataclass
class RunResult:
    """What a run produced: the summary and the series of ``timeseries.npz``."""

    summary: dict
    series: dict[str, np.ndarray]


class Recorder:
    """Collects the metrics (``docs/metrics.md``) and the states the figures need."""

    def __init__(self, spec: RunSpec, flow: Flowfield) -> None:
        self.spec, self.flow = spec, flow
        #: the grid and coefficients of the truth at the newest recorded time (a flow that
        #: changes is compared with its truth at each row's own time)
        self.grid = metrics.FlowGrid.build(spec.basis, flow, int(spec.output.grid))
        self.truth_coefficients = flow.coefficients if flow.in_span else None
        self._truth_rows: list[np.ndarray] = []
        #: the directions observed at the newest row (:meth:`series` uses them for all rows)
        self._observed: np.ndarray | None = None
        self.rows: dict[str, list] = {name: [] for name in ("t", *metrics.SERIES)}
        self.states: dict[str, list] = {
            "positions": [], "headings": [], "estimates": [], "estimate_centralized": [],
            "commands": [], "centres": [],
        }
        self.maps: list[tuple[float, np.ndarray, np.ndarray]] = []
        self.orbit = 2.0 * np.pi / abs(spec.omega0)
        # (t, basis rows, true flow) of the recorded positions of the last orbit
        self._path: deque[tuple[float, np.ndarray, np.ndarray]] = deque()

    def _path_points(self, t: float, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Basis and true flow where the swarm flew over the last orbit (up to ``t``)."""
        self._path.append((t, self.spec.basis.evaluate(positions),
                           self.flow.at(t).velocity(positions)))
        while self._path and self._path[0][0] < t - self.orbit:
            self._path.popleft()
        return (np.concatenate([psi for _, psi, _ in self._path]),
                np.concatenate([f for _, _, f in self._path]))

    def record(
        self,
        t: float,
        positions: np.ndarray,
        headings: np.ndarray,
        estimates: np.ndarray,
        centralized: CentralizedFilter,
        commands: np.ndarray,
        averages: np.ndarray | None,
        targets: np.ndarray,
    ) -> dict:
        """Record one step; returns its metrics (``None`` where undefined).

        ``averages`` are the agents' consensus estimates of the mean of their
        ``targets`` (filter channels only); ``None`` where the world does not
        know them.
        """
        spec = self.spec
        self._truth_at(t, row=True)
        observable = None
        if self.truth_coefficients is not None:
            observable = metrics.observable_directions(centralized.information,
                                                       spec.prior_information)
            self._observed = observable
        latest = metrics.estimation_metrics(
            estimates, centralized.estimate, self.truth_coefficients, self.grid,
            self._path_points(t, positions), observable)
        spread, radius = metrics.formation_metrics(positions, headings, self.flow.at(t),
                                                   spec.omega0)
        latest["center_spread"], latest["radius_error"] = spread, radius
        latest["consensus_disagreement"] = None if averages is None else \
            metrics.consensus_disagreement(averages, targets, spec.agents)
        self.rows["t"].append(t)
        for name in metrics.SERIES:
            value = latest[name]
            self.rows[name].append(np.nan if value is None else value)
        self.states["positions"].append(positions.copy())
        self.states["headings"].append(headings.copy())
        self.states["estimates"].append(estimates.copy())
        self.states["estimate_centralized"].append(centralized.estimate.copy())
        self.states["commands"].append(np.asarray(commands, dtype=float).copy())
        self.states["centres"].append(metrics.true_centres(positions, headings, self.flow.at(t),
                                                           spec.omega0))
        return latest

    def _truth_at(self, t: float, row: bool = False) -> None:
        """Move the grid and the true coefficients to the truth of time ``t`` (``row``: and
        keep its coefficients as a row's)."""
        if not self.flow.changes:
            return
        now = self.flow.at(t)
        self.grid = metrics.FlowGrid.build(self.spec.basis, now, int(self.spec.output.grid))
        if now.in_span:
            self.truth_coefficients = now.coefficients
            if row:
                self._truth_rows.append(np.asarray(now.coefficients).copy())

    def map_steps(self) -> set[int]:
        """Steps at which :meth:`record_map` is due: :data:`MAP_TIMES` and the last."""
        steps = self.spec.steps
        return {min(steps, int(round(t / self.spec.dt))) for t in MAP_TIMES} | {steps}

    def record_map(self, t: float, estimates: np.ndarray, centralized: np.ndarray) -> None:
        focus = self.spec.focus_agent
        self._truth_at(t)
        self.maps.append((t, self.grid.percent_error(estimates[focus]),
                          self.grid.percent_error(centralized)))

    def copy(self) -> Recorder:
        """A copy whose lists no longer grow (for writing on another thread); the arrays in
        them are never changed after they are recorded, so they are shared."""
        copied = object.__new__(Recorder)
        copied.__dict__.update(self.__dict__)
        copied.rows = {name: list(values) for name, values in self.rows.items()}
        copied.states = {name: list(values) for name, values in self.states.items()}
        copied.maps = list(self.maps)
        copied._truth_rows = list(self._truth_rows)
        return copied

    def series(self) -> dict[str, np.ndarray]:
        """Every row as arrays; the observed-subspace errors in the newest row's subspace.

        Each row's own subspace (eigenvalues above a threshold) gains a direction
        when one crosses it, and the curve jumped (4x at t = 58 s on fig2); taken
        in the subspace observed at the end for every row, it does not. Its last
        row is the same either way, so ``final`` agrees with it.
        """
        out = {name: _stack(values) for name, values in self.rows.items()}
        out.update(self._observed_at_end())
        out.update({name: _stack(values) for name, values in self.states.items()})
        if self.maps:
            out["map_t"] = np.array([m[0] for m in self.maps])
            out["map_percent_error"] = np.stack([m[1] for m in self.maps])
            out["map_percent_error_centralized"] = np.stack([m[2] for m in self.maps])
            out["map_x"] = self.grid.points.reshape(self.grid.shape)[0].real
            out["map_y"] = self.grid.points.reshape(self.grid.shape)[:, 0].imag
        if self._truth_rows:  # a flow that changes: its coefficients per row (rows x l)
            out["true_coefficients"] = np.stack(self._truth_rows)
        elif self.truth_coefficients is not None:
            out["true_coefficients"] = np.asarray(self.truth_coefficients)
        return out

    def _observed_at_end(self) -> dict[str, np.ndarray]:
        """``coef_rmse_observable(_centralized)`` of every row in :attr:`_observed`."""
        if self._observed is None or not self.states["estimates"]:
            return {}
        estimates = np.concatenate([np.stack(self.states["estimates"]),
                                    np.stack(self.states["estimate_centralized"])[:, None]],
                                   axis=1)
        truth = (np.stack(self._truth_rows) if self._truth_rows
                 else np.asarray(self.truth_coefficients))
        if self._truth_rows and len(self._truth_rows) != len(estimates):
            return {}
        if not self._observed.shape[1]:
            errors = np.full(estimates.shape[:2], np.nan)
        else:
            errors = metrics.rms((estimates - np.reshape(truth, (-1, 1, truth.shape[-1])))
                                 @ self._observed)
        return {"coef_rmse_observable": errors[:, :-1],
                "coef_rmse_observable_centralized": errors[:, -1]}

    def near_formation_error(self, centre: complex, radius: float) -> dict[str, list[float]]:
        """Median percent flow error on grid points within ``radius`` of the formation."""
        near = (np.abs(self.grid.points - centre) <= radius).reshape(self.grid.shape)
        return {
            "times": [m[0] for m in self.maps],
            "median_percent_error": [float(np.nanmedian(m[1][near])) for m in self.maps],
            "median_percent_error_centralized": [
                float(np.nanmedian(m[2][near])) for m in self.maps
            ],
        }


def _stack(values: list) -> np.ndarray:
    """Rows of per-agent arrays and numbers as one array (NaN rows where undefined)."""
    if not values:
        return np.zeros(0)
    widths = {np.shape(v) for v in values if np.ndim(v)}
    if len(widths) == 1 and any(np.ndim(v) == 0 for v in values):
        shape = widths.pop()
        values = [v if np.ndim(v) else np.full(shape, v) for v in values]
    return np.asarray(values)


def build_summary(spec: RunSpec, recorder: Recorder, elapsed: float, **extra) -> dict:
    """``summary.json`` (``docs/outputs.md``) from a run's recorder; also used by the world.

    ``extra`` items (``mode``, ``solve_failures``, ``network``, ...) are added or
    override the defaults.
    """
    rows = recorder.rows
    final = {name: _jsonable(rows[name][-1]) for name in metrics.SERIES}
    final["center_drift"] = metrics.center_drift(
        np.asarray(rows["t"]), np.asarray(recorder.states["centres"]), spec.omega0)
    positions = recorder.states["positions"][-1]
    mean_centre = complex(np.mean(positions + 0j))
    method = spec.method
    summary = {
        "flowswarm": __version__,
        "mode": "sim",
        "complete": True,
        "scenario": spec.scenario,
        "agents": spec.agents,
        "basis": [spec.basis.mbar, spec.basis.nbar],
        "duration": float(spec.run.duration),
        "dt": spec.dt,
        "seed": spec.seed,
        "steps_done": int(round(rows["t"][-1] / spec.dt)) if rows["t"] else 0,
        "final": final,
        "ratios": _ratios(final),
        # what ran: a method that fell back says so in its name too
        "consensus": spec.consensus.method if method.fallback is None else
        f"{method.name} ({spec.consensus.method} fell back)",
        "consensus_rounds": method.rounds,
        "consensus_fallback": method.fallback,
        "messages_per_step": method.messages_per_step(spec.graph),
        "focus_agent": spec.focus_agent,
        "flow_error_maps": recorder.near_formation_error(mean_centre, 2.0 / abs(spec.omega0)),
        "topology": spec.graph.name,
        "consensus_spectral_radius": spectral_radius(spec.method, spec.graph),
        "solve_failures": 0,
        "information_projected": 0,
        "wall_time_s": elapsed,
        "config": spec.to_dict(),
    }
    summary.update(extra)
    return summary


def _worst_ratio(final: dict, name: str) -> float | None:
    values, centralized = final.get(name), final.get(f"{name}_centralized")
    if not values or not centralized or any(v is None for v in values):
        return None
    return max(values) / centralized


#: Figures of ``final`` reported as worst agent / centralized in ``ratios``.
RATIO_FIGURES = ("coef_rmse", "coef_rmse_observable", "flow_rmse_path", "flow_rmse")


def _ratios(final: dict) -> dict:
    """Worst agent / centralized error ratios (1.0 is the limit)."""
    return {f"{name}_worst": _worst_ratio(final, name) for name in RATIO_FIGURES}


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return [None if not np.isfinite(v) else float(v) for v in value]
    if value is None:
        return None
    value = float(value)
    return value if np.isfinite(value) else None
