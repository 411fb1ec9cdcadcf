"""``flowswarm report RUN_DIR [RUN_DIR ...]``: the note's figures as PNG files.

From one run directory (``summary.json``, ``timeseries.npz``, ``run.toml``),
:func:`make_report` writes:

- ``fig2a_trajectories.png`` -- the agents' trajectories over the true flow,
  with their inertial velocities at the end (whole domain, and a close-up of
  the formation);
- ``fig2b_coefficient_errors.png`` -- on log axes: the focus agent's
  coefficient errors ``|ahat_kj - a_j|``, every agent's coefficient RMSE
  (faint) with the focus agent's and the centralized filter's, and the flow
  errors (on the last orbit's path, over the domain, and of the no-flow
  estimate); only when the true flow is in the span of the basis. Otherwise
  ``fig2b_flow_rmse.png``: the path and domain flow errors of every agent and
  of the centralized filter, with the no-flow line;
- ``fig3_flow_maps.png`` -- one column per map time (t = 10 s and the end,
  the note's Fig. 3a and 3b): the focus agent's estimated flow over the true
  one, and its percent flow error ``100 |fhat - f| / |f|``, with the paths
  flown so far drawn faintly;
- ``fig_methods.png`` -- the run's consensus method: its estimate gap over
  time, its messages per step, and the worst agent's error over the
  centralized filter's (the ratio itself; the turn of a flow marked).

From several run directories of one scenario and seed that differ in
``consensus.method``, :func:`make_comparison` writes ``fig_methods.png``
comparing them: the estimate gap over time (log scale), the messages per step
(bars) and the worst agent's error over the centralized filter's.
:func:`report_command` is what ``flowswarm report`` runs.

matplotlib is an optional extra (``pip install -e '.[report]'``); it is
used through its object API (no pyplot, no global backend change).
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from agent.errors import ConfigError
from agent.spec import load_spec
from agent.steering import circle_centre, course
from simworld.truth import build_flow

#: Seconds of trajectory drawn solid in Fig. 2a (the rest is faded).
SETTLE = 20.0
#: Values below this are drawn at it on the log axes (an exact zero has no logarithm).
LOG_FLOOR = 1e-16
#: A colour per consensus method in the comparison, in the order they are drawn.
METHOD_COLOURS = {"pi": "C0", "ratio": "C1", "finite_time": "C2", "centralized": "k"}


class ReportDependencyError(RuntimeError):
    """matplotlib is missing."""


def new_figure(width: float, height: float):
    """A matplotlib figure (Agg, constrained layout) of ``width`` x ``height`` inches;
    :class:`ReportDependencyError` without matplotlib."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise ReportDependencyError(
            "flowswarm report needs matplotlib, an optional extra: "
            "pip install -e '.[report]' in a checkout (or pip install matplotlib)"
        ) from None
    figure = Figure(figsize=(width, height), dpi=120, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


class RunData:
    """A run directory read back: series, summary, run description and true flow."""

    def __init__(self, run_dir: Path) -> None:
        run_dir = Path(run_dir)
        missing = [name for name in ("summary.json", "timeseries.npz", "run.toml")
                   if not (run_dir / name).is_file()]
        if missing:
            sweep = " (it is a sweep directory: report it on its own)" \
                if (run_dir / "results.csv").is_file() else ""
            raise ConfigError(
                f"{run_dir} is not a run directory: missing {', '.join(missing)}{sweep} "
                "(write one with flowswarm sim --out DIR)"
            )
        try:
            self.summary = json.loads((run_dir / "summary.json").read_text())
            with np.load(run_dir / "timeseries.npz") as data:
                self.series = {name: data[name] for name in data.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
            # a run killed while writing, or a file cut short in a copy
            raise ConfigError(f"{run_dir} holds a damaged run: {type(error).__name__}: "
                              f"{str(error)[:200]}") from None
        self.spec = load_spec(run_dir / "run.toml")
        self.flow = build_flow(self.spec)
        self.width = float(self.spec.domain.width)
        self.height = float(self.spec.domain.height)
        self.name = str(self.summary.get("scenario", self.spec.scenario))
        self.t = self.series["t"]
        if self.summary.get("complete") is False and self.t.size:
            # every title then says that "the end" is where the run stopped
            self.name += (f" (stopped early at t = {float(self.t[-1]):g} s of "
                          f"{float(self.spec.run.duration):g} s)")
        self.agents = self.series["positions"].shape[1]
        self.run_dir = run_dir
        method = self.spec.method
        self.method = str(self.summary.get("consensus", method.name))
        self.rounds = int(self.summary.get("consensus_rounds", method.rounds))
        self.messages_per_step = int(self.summary.get(
            "messages_per_step", method.messages_per_step(self.spec.graph)))
        self.seed = self.summary.get("seed", self.spec.seed)

    def get(self, name: str) -> np.ndarray | None:
        """A series, or ``None`` when the run did not record it (or it is all NaN)."""
        values = self.series.get(name)
        if values is None or not values.size or not np.isfinite(values).any():
            return None
        return values

    def estimate_gap(self) -> tuple[np.ndarray, str]:
        """The estimate gap over time and its label.

        ``max_k RMS(ahat_k - ahat_c) / RMS(ahat_c - a)`` as recorded when there
        are true coefficients; otherwise the same from the recorded estimates,
        relative to ``RMS(ahat_c)`` (the size of the centralized estimate).
        """
        recorded = self.get("estimate_gap")
        if recorded is not None and self.get("coef_rmse") is not None:
            return recorded, r"estimate gap $\max_k \mathrm{RMS}(\hat a_k - \hat a_c)\,/\," \
                r"\mathrm{RMS}(\hat a_c - a)$"
        estimates, central = self.series["estimates"], self.series["estimate_centralized"]
        spread = np.sqrt(np.mean(np.abs(estimates - central[:, None]) ** 2, axis=-1))
        size = np.sqrt(np.mean(np.abs(central) ** 2, axis=-1))
        with np.errstate(divide="ignore", invalid="ignore"):
            gap = np.where(size > 0, spread.max(axis=1) / size, np.nan)
        return gap, r"$\max_k \mathrm{RMS}(\hat a_k - \hat a_c)\,/\,\mathrm{RMS}(\hat a_c)$ " \
            "(no true coefficients)"

    def index_at(self, t: float) -> int:
        return int(np.argmin(np.abs(self.t - t)))

    def grid(self, samples: int, t: float | None = None):
        """A ``samples x samples`` grid: points, basis values, true flow (at ``t``, else at
        the end: a flow may change in time)."""
        x = np.linspace(0.0, self.width, samples)
        y = np.linspace(0.0, self.height, samples)
        points = (x[None, :] + 1j * y[:, None]).reshape(-1)
        psi = self.spec.basis.evaluate(points)
        return points, psi, self.flow.at(self.t[-1] if t is None else t).velocity(points)


def _colours(agents: int):
    from matplotlib import colormaps

    cmap = colormaps["tab20" if agents > 10 else "tab10"]
    return [cmap(k % cmap.N) for k in range(agents)]


def _domain_axes(ax, run: RunData, title: str) -> None:
    ax.set_xlim(0, run.width)
    ax.set_ylim(0, run.height)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(title, fontsize=10)


def _quiver(ax, points, vectors, colour, scale: float, **kwargs) -> None:
    ax.quiver(points.real, points.imag, vectors.real, vectors.imag, color=colour,
              angles="xy", scale_units="xy", scale=scale, **kwargs)


def draw_2a(run: RunData):
    """Trajectories over the true flow, with the final inertial velocities."""
    figure = new_figure(11.5, 5.6)
    whole, close = figure.subplots(1, 2)
    positions, headings = run.series["positions"], run.series["headings"]
    colours = _colours(run.agents)
    points, _, truth = run.grid(17)
    final = positions[-1]
    now = run.flow.at(run.t[-1])
    velocity = np.exp(1j * headings[-1]) + now.velocity(final)
    omega0 = run.spec.omega0
    _, unit = course(headings[-1], now.velocity(final))
    centre = circle_centre(final, unit, omega0).mean()
    circle = centre + np.exp(1j * np.linspace(0.0, 2.0 * np.pi, 200)) / abs(omega0)
    span = 2.2 / abs(omega0)
    settle = run.index_at(min(SETTLE, run.t[-1]))
    for ax, zoom in ((whole, False), (close, True)):
        if zoom:
            fine, _, fine_truth = run.grid(61)
            near = (np.abs(fine.real - centre.real) <= span) & (
                np.abs(fine.imag - centre.imag) <= span)
            _quiver(ax, fine[near], fine_truth[near], "0.6", 1.0, width=0.003)
        else:
            _quiver(ax, points, truth, "0.6", 1.0, width=0.0025)
        faded = _joined(smooth_paths(run, len(run.t) - 1))
        ax.plot(faded.real, faded.imag, color="0.45", lw=0.5, alpha=0.3)
        early = smooth_paths(run, settle)
        for k in range(run.agents):
            ax.plot(early[:, k].real, early[:, k].imag, color=colours[k], lw=1.0)
        ax.plot(circle.real, circle.imag, "k--", lw=0.8,
                label="circle of radius 1/|$\\omega_0$| about the mean centre")
        ax.plot(positions[0].real, positions[0].imag, "o", mfc="none", mec="k", ms=4,
                label="start")
        ax.scatter(final.real, final.imag, c=colours, s=22, zorder=3, label="end")
        _quiver(ax, final, velocity, "k", 2.0 if zoom else 1.0, width=0.004, zorder=4)
    when = f" at t = {run.t[-1]:g} s{_turn_note(run, run.t[-1])}" if run.flow.changes else ""
    _domain_axes(whole, run, f"{run.name}: trajectories over the true flow{when}\n"
                 f"(N = {run.agents}; coloured: first {run.t[settle]:g} s, faint grey: to "
                 f"{run.t[-1]:g} s)")
    close.set_xlim(centre.real - span, centre.real + span)
    close.set_ylim(centre.imag - span, centre.imag + span)
    close.set_aspect("equal")
    close.set_xlabel("x")
    close.set_title("close-up of the formation; black: inertial velocity "
                    r"$e^{i\theta_k} + f(r_k)$ at the end", fontsize=10)
    whole.legend(loc="upper right", fontsize=8)
    return figure


def figure_2a(run: RunData, path: Path) -> Path:
    """:func:`draw_2a` saved to ``path``."""
    return _save(draw_2a(run), path)


def _floor(values: np.ndarray) -> np.ndarray:
    """Values for a log axis: at least :data:`LOG_FLOOR`; exact zeros (e.g. every agent
    still at the prior at t = 0) and NaN are gaps."""
    values = np.asarray(values, dtype=float)
    with np.errstate(invalid="ignore"):
        return np.where(np.isnan(values) | (values == 0.0), np.nan,
                        np.maximum(values, LOG_FLOOR))


def _nanmax(values: np.ndarray, axis: int = 1) -> np.ndarray:
    """``nanmax`` that returns NaN for all-NaN rows without a warning."""
    values = np.asarray(values, dtype=float)
    empty = np.isnan(values).all(axis=axis)
    filled = np.where(np.isnan(values), -np.inf, values).max(axis=axis)
    return np.where(empty, np.nan, filled)


def _tidy_log_axes(figure) -> None:
    """Plain numbers (0.24, not 2.4 x 10^-1) on log axes that span under two decades."""
    from matplotlib.ticker import FuncFormatter, NullFormatter

    plain = FuncFormatter(lambda value, _: f"{value:g}")
    for ax in figure.axes:
        if ax.get_yscale() != "log":
            continue
        low, high = ax.get_ylim()
        if low > 0 and np.log10(high / low) < 2.0:
            ax.yaxis.set_major_formatter(plain)
            ax.yaxis.set_minor_formatter(plain if np.log10(high / low) < 1.0
                                         else NullFormatter())


def _save(figure, path: Path) -> Path:
    _tidy_log_axes(figure)
    figure.savefig(path)
    return path


def _coefficient_colours(count: int) -> list:
    """Colours for the coefficient lines: tab10 without its red (the focus agent's),
    then tab20b."""
    from matplotlib import colormaps

    tab10, tab20b = colormaps["tab10"], colormaps["tab20b"]
    palette = [tab10(i) for i in (0, 1, 2, 4, 5, 6, 7, 8, 9)] + [tab20b(i) for i in range(20)]
    return [palette[j % len(palette)] for j in range(count)]


def _legend_outside(ax, **kwargs) -> None:
    """The legend right of the axes, so that it hides no line."""
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize=8,
              frameon=False, **kwargs)


def _every_agent(ax, run: RunData, values: np.ndarray, focus: int, label: str) -> None:
    """Every agent's series faintly in its colour, the focus agent's bold on top."""
    colours = _colours(run.agents)
    for k in range(values.shape[1]):
        if k != focus:
            ax.plot(run.t, _floor(values[:, k]), color=colours[k], lw=0.6, alpha=0.45)
    ax.plot([], [], color="0.55", lw=0.6, alpha=0.7,
            label=f"the other {run.agents - 1} agents (faint)")
    ax.plot(run.t, _floor(values[:, focus]), color="C3", lw=1.6, label=f"agent {focus} {label}")


def _flow_errors(ax, run: RunData, focus: int | None) -> None:
    """Path and domain flow errors beside the centralized filter's and the no-flow line."""
    t = run.t
    path, domain = run.get("flow_rmse_path"), run.series["flow_rmse"]
    if path is not None:
        if focus is None:
            ax.plot(t, _floor(_nanmax(path)), color="C3", lw=1.4,
                    label="on the last orbit's path: worst agent")
        central = run.get("flow_rmse_path_centralized")
        if central is not None:
            ax.plot(t, _floor(central), "k--", lw=1.2, label="on the path: centralized")
    ax.plot(t, _floor(_nanmax(domain)), color="C0", lw=1.4,
            label="over the domain: worst agent")
    ax.plot(t, _floor(run.series["flow_rmse_centralized"]), color="C0", ls="--", lw=1.2,
            label="over the domain: centralized")
    zero = run.get("flow_rmse_zero")
    if zero is not None:
        ax.plot(t, zero, color="0.5", ls=":", lw=1.6,
                label=r"no-flow estimate $\hat f = 0$ (RMS of $|f|$)")
    ax.set_yscale("log")


def draw_2b(run: RunData, focus: int):
    """On log axes: the focus agent's coefficient errors and RMSE beside the centralized
    filter's; every agent's RMSE; the flow errors and the no-flow line."""
    estimates = run.series["estimates"][:, focus]
    # a flow that changes has its true coefficients per row (rows x l)
    rows = np.broadcast_to(run.series["true_coefficients"], estimates.shape)
    truth = rows[-1]
    t = run.t
    figure = new_figure(12.0, 10.5)
    top, middle, bottom = figure.subplots(3, 1, sharex=True)
    basis = run.spec.basis
    first = basis.first_index
    cmap = _coefficient_colours(truth.size)
    for j in range(truth.size):
        m, n = divmod(j, basis.nbar)
        top.plot(t, _floor(np.abs(estimates[:, j] - rows[:, j])), lw=0.9, color=cmap[j],
                 label=f"$|\\hat a_{{{focus},{m + first}{n + first}}} - a_{{{m + first}"
                 f"{n + first}}}|$" if truth.size <= 24 else None)
    top.plot(t, _floor(run.series["coef_rmse"][:, focus]), color="C3", lw=2.2,
             label=f"agent {focus}: RMSE over the coefficients")
    top.plot(t, _floor(run.series["coef_rmse_centralized"]), "k--", lw=1.6,
             label="centralized filter: RMSE")
    top.set_yscale("log")
    top.set_ylabel("coefficient error")
    note = "" if truth.size <= 24 else f" ({truth.size} coefficients; not labelled)"
    top.set_title(f"{run.name}: coefficient errors of agent {focus}, each coefficient "
                  f"$j = (m, n)$, and their RMSE{note}", fontsize=10)
    _legend_outside(top, ncol=1 if truth.size <= 12 else 2)
    everyone = run.series["coef_rmse"]
    _every_agent(middle, run, everyone, focus, "(coefficient RMSE)")
    middle.plot(t, _floor(run.series["coef_rmse_centralized"]), "k--", lw=1.4,
                label="centralized")
    observable = run.get("coef_rmse_observable")
    if observable is not None:
        middle.plot(t, _floor(_nanmax(observable)), color="C4", lw=1.0,
                    label="worst agent, subspace observed at the end")
        central = run.get("coef_rmse_observable_centralized")
        if central is not None:
            middle.plot(t, _floor(central), color="C4", ls="--", lw=1.0,
                        label="centralized, subspace observed at the end")
    middle.set_yscale("log")
    middle.set_ylabel("coefficient RMSE")
    final = run.summary.get("ratios", {}).get("coef_rmse_worst")
    note = "" if final is None else f" (at the end, worst agent / centralized = {final:.3f})"
    middle.set_title("every agent beside the centralized filter" + note, fontsize=10)
    _legend_outside(middle)
    path_errors = run.get("flow_rmse_path")
    if path_errors is not None:
        _every_agent(bottom, run, path_errors, focus, "(on the path)")
    _flow_errors(bottom, run, focus if path_errors is not None else None)
    bottom.set_xlabel("t (s)")
    bottom.set_ylabel(r"flow error RMS $|\hat f - f|$")
    bottom.set_title("flow error on the last orbit's path (the headline figure) and over the "
                     "whole domain", fontsize=10)
    _mark_the_turn((top, middle, bottom), run)
    _legend_outside(bottom)
    return figure


def figure_2b(run: RunData, focus: int, path: Path) -> Path:
    """:func:`draw_2b` saved to ``path``."""
    return _save(draw_2b(run, focus), path)


def _turn_note(run: RunData, t: float) -> str:
    """`` (after the flow turned 90 deg at t = 75 s)`` for a time after ``flow.turn``, else
    nothing: a map or a path over the flow of one time says which side of the turn it is."""
    turn_at = getattr(run.flow, "turn_at", None)
    if turn_at is None or t < turn_at:
        return ""
    return f" (after the flow turned {float(run.flow.turn_degrees):g} deg at t = {turn_at:g} s)"


def _mark_the_turn(axes, run: RunData) -> None:
    """A vertical line where the flow turns (``flow.turn``), labelled on the last axes."""
    turn_at = getattr(run.flow, "turn_at", None)
    if turn_at is None or not run.t.size or turn_at > run.t[-1]:
        return
    degrees = float(run.flow.turn_degrees)
    for index, ax in enumerate(axes):
        ax.axvline(turn_at, color="0.25", ls="-.", lw=1.0,
                   label=f"the flow turns {degrees:g} deg (t = {turn_at:g} s)"
                   if index == len(axes) - 1 else None)


def draw_flow_rmse(run: RunData, focus: int):
    """Flow errors of every agent and of the centralized filter (flows not in the span)."""
    figure = new_figure(12.0, 7.5)
    upper, lower = figure.subplots(2, 1, sharex=True)
    path_errors = run.get("flow_rmse_path")
    if path_errors is not None:
        _every_agent(upper, run, path_errors, focus, "")
        central = run.get("flow_rmse_path_centralized")
        if central is not None:
            upper.plot(run.t, _floor(central), "k--", lw=1.4, label="centralized")
        upper.set_yscale("log")
    upper.set_ylabel(r"RMS $|\hat f - f|$ on the path")
    upper.set_title(f"{run.name}: the true flow is not in the span of the basis (no true "
                    "coefficients): flow error on the last orbit's path", fontsize=10)
    _legend_outside(upper)
    _every_agent(lower, run, run.series["flow_rmse"], focus, "")
    lower.plot(run.t, _floor(run.series["flow_rmse_centralized"]), "k--", lw=1.4,
               label="centralized")
    zero = run.get("flow_rmse_zero")
    if zero is not None:
        lower.plot(run.t, zero, color="0.5", ls=":", lw=1.6,
                   label=r"no-flow estimate $\hat f = 0$")
    lower.set_yscale("log")
    lower.set_xlabel("t (s)")
    lower.set_ylabel(r"RMS $|\hat f - f|$ over the domain")
    lower.set_title("flow RMSE over the whole domain (most of it never visited)", fontsize=10)
    _mark_the_turn((upper, lower), run)
    _legend_outside(lower)
    return figure


def figure_flow_rmse(run: RunData, focus: int, path: Path) -> Path:
    """:func:`draw_flow_rmse` saved to ``path``."""
    return _save(draw_flow_rmse(run, focus), path)


def _clipped(flow: np.ndarray, limit: float) -> np.ndarray:
    speed = np.abs(flow)
    return np.where(speed > limit, flow * (limit / np.maximum(speed, 1e-300)), flow)


def smooth_paths(run: RunData, upto: int, per_sample: int = 8) -> np.ndarray:
    """The paths flown up to series index ``upto``, ``(points, N)`` complex.

    Where the series is sampled coarsely (``output.metrics_every`` > 1), the
    samples are joined by cubic Hermite arcs whose end tangents are the
    vehicles' inertial velocities ``e^{i theta} + f(r)``, so the paths are the
    curves flown rather than polygons.
    """
    positions = run.series["positions"][: upto + 1]
    headings = run.series["headings"][: upto + 1]
    t = run.t[: upto + 1]
    if len(t) < 2 or float(np.median(np.diff(t))) * abs(run.spec.omega0) <= 0.15:
        return positions
    if run.flow.changes:  # each row's flow at its own time
        local = np.array([run.flow.at(time).velocity(row)
                          for time, row in zip(t, positions, strict=True)])
    else:
        local = run.flow.velocity(positions.ravel()).reshape(positions.shape)
    velocity = np.exp(1j * headings) + local
    s = np.linspace(0.0, 1.0, per_sample, endpoint=False)[None, :, None]
    h = np.diff(t)[:, None, None]
    s2, s3 = s * s, s * s * s
    p0, p1 = positions[:-1, None], positions[1:, None]
    v0, v1 = velocity[:-1, None], velocity[1:, None]
    arcs = ((2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * h * v0
            + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * h * v1)
    return np.concatenate([arcs.reshape(-1, positions.shape[1]), positions[-1:]])


def _joined(paths: np.ndarray) -> np.ndarray:
    """``(points, N)`` paths as one sequence with NaN between agents: drawn as one line,
    whose overlaps are no darker than the rest."""
    gaps = np.full((1, paths.shape[1]), np.nan + 0j)
    return np.concatenate([paths, gaps]).T.ravel()


def _paths(ax, run: RunData, upto: int, colour: str, alpha: float = 0.35) -> None:
    """The paths flown up to series index ``upto``, faint, and the positions then.

    All paths are one line (NaN between agents), so where they overlap they
    are no less faint: the map under them stays readable.
    """
    joined = _joined(smooth_paths(run, upto))
    ax.plot(joined.real, joined.imag, color=colour, lw=0.5, alpha=alpha, solid_joinstyle="round")
    end = run.series["positions"][upto]
    ax.plot(end.real, end.imag, "o", color="C3", ms=3.5, mec="w", mew=0.5)


def draw_3(run: RunData, focus: int, samples: int = 101):
    """True vs estimated flow (top) and percent-error maps (bottom) at each map time.

    As the note's Fig. 3a and 3b: one column per map time (t = 10 s and the
    end), the focus agent's estimated arrows over the true ones above, its
    percent flow error with the paths below. The maps are evaluated on a
    ``samples x samples`` grid from the focus agent's estimates at the map times
    (the same definition as the run's ``map_percent_error``, on a finer grid),
    each against the truth of its own time (a flow may change).
    """
    from matplotlib.colors import LogNorm

    series = run.series
    if "map_t" not in series:
        raise ConfigError("timeseries.npz has no flow-error maps (map_t)")
    map_t = series["map_t"]
    columns = len(map_t)
    figure = new_figure(5.0 * columns + 1.2, 10.8)
    axes = np.asarray(figure.subplots(2, columns)).reshape(2, columns)
    clip = float(run.spec.estimator.clip)
    x = np.linspace(0.0, run.width, samples)
    y = np.linspace(0.0, run.height, samples)
    near = run.summary.get("flow_error_maps", {}).get("median_percent_error") or []
    norm = LogNorm(vmin=1.0, vmax=1000.0)
    image = None
    for number, when in enumerate(map_t):
        index = run.index_at(when)
        estimate_at = series["estimates"][index, focus]
        arrows, ax = axes[0, number], axes[1, number]
        points, psi, truth = run.grid(15, float(when))
        # the estimate wide beneath, the truth thin on top: where they agree both still show
        _quiver(arrows, points, _clipped(psi @ estimate_at, clip), "#d99a00", 1.0,
                width=0.007, label=f"agent {focus}: fhat (|fhat| clipped at {clip:g})")
        _quiver(arrows, points, truth, "0.2", 1.0, width=0.0025, label="true f")
        _paths(arrows, run, index, "C3", alpha=0.25)
        _domain_axes(arrows, run, f"{run.name}: true (dark, thin) and estimated (gold) flow\n"
                     f"of agent {focus} at t = {when:g} s; red: paths flown"
                     f"{_turn_note(run, float(when)).replace(' (after', chr(10) + '(after')}")
        arrows.legend(loc="upper right", fontsize=7)
        _, fine_psi, fine_truth = run.grid(samples, float(when))
        error = np.abs(fine_psi @ estimate_at - fine_truth)
        with np.errstate(divide="ignore", invalid="ignore"):
            percent = (100.0 * error / np.abs(fine_truth)).reshape(samples, samples)
        image = ax.pcolormesh(x, y, np.clip(percent, 1.0, 1000.0), cmap="viridis", norm=norm,
                              shading="gouraud", rasterized=True)
        contours = ax.contour(x, y, percent, levels=[10.0, 100.0], colors=["w", "0.85"],
                              linewidths=0.7)
        ax.clabel(contours, fmt="%g %%", fontsize=7)
        _paths(ax, run, index, "w", alpha=0.15)
        label = f"\nmedian within 2 radii of the formation: {near[number]:.1f} %" \
            if number < len(near) else ""
        _domain_axes(ax, run, f"percent flow error of agent {focus} at t = {when:g} s{label}")
        ax.text(0.01, 0.01, f"faint white: paths flown to t = {run.t[index]:g} s; red: positions",
                transform=ax.transAxes, fontsize=7, color="w", va="bottom",
                bbox={"facecolor": "0.1", "alpha": 0.5, "linewidth": 0, "pad": 1.5})
    figure.colorbar(image, ax=list(axes[1]), shrink=0.85, extend="both",
                    label=r"$100\,|\hat f - f| / |f|$ (%), log scale")
    return figure


def figure_3(run: RunData, focus: int, path: Path, samples: int = 101) -> Path:
    """:func:`draw_3` saved to ``path``."""
    return _save(draw_3(run, focus, samples), path)


# -- consensus methods compared ---------------------------------------------------------


def _labels(runs: Sequence[RunData]) -> list[str]:
    """A label per run: its method, with its directory where a method repeats."""
    methods = [run.method for run in runs]
    return [f"{run.method} ({run.run_dir.name})" if methods.count(run.method) > 1
            else run.method for run in runs]


def _style(run: RunData) -> str:
    """Dashed for the centralized baseline, so that a method equal to it shows beneath."""
    return "--" if run.method == "centralized" else "-"


def _over_centralized(run: RunData) -> tuple[np.ndarray, str] | None:
    """``worst agent / centralized`` over time, by coefficients or else on the path."""
    for name, what in (("coef_rmse", "coefficient RMSE"), ("flow_rmse_path", "path flow error")):
        values, central = run.get(name), run.get(f"{name}_centralized")
        if values is not None and central is not None:
            with np.errstate(divide="ignore", invalid="ignore"):
                return _nanmax(values) / central, what
    return None


def draw_methods(runs: Sequence[RunData]):
    """Consensus methods side by side: estimate gap, messages per step, excess error."""
    figure = new_figure(12.0, 8.0)
    grid = figure.add_gridspec(2, 2, height_ratios=[3, 2])
    gap_ax = figure.add_subplot(grid[0, :])
    bars = figure.add_subplot(grid[1, 0])
    excess_ax = figure.add_subplot(grid[1, 1], sharex=gap_ax)
    labels = _labels(runs)
    methods = [run.method for run in runs]
    # a colour per method; where one repeats, a colour per run so the runs stay apart
    colours = ([METHOD_COLOURS.get(m, f"C{4 + i}") for i, m in enumerate(methods)]
               if len(set(methods)) == len(methods) else [f"C{i}" for i in range(len(runs))])
    gap_label = ""
    for run, label, colour in zip(runs, labels, colours, strict=True):
        gap, gap_label = run.estimate_gap()
        final = gap[np.isfinite(gap)][-1] if np.isfinite(gap).any() else np.nan
        gap_ax.plot(run.t, _floor(gap), color=colour, lw=1.3, ls=_style(run),
                    label=f"{label}: {run.rounds} round{'s' if run.rounds != 1 else ''}/step, "
                    f"final {final:.2g}")
    gap_ax.set_yscale("log")
    gap_ax.set_xlabel("t (s)")
    gap_ax.set_ylabel("estimate gap")
    first = runs[0]
    gap_ax.set_title(f"{first.name}, N = {first.agents}, seed {first.seed}, graph "
                     f"{first.spec.graph.name}: how far the "
                     f"agents' estimates are from the centralized filter's\n{gap_label} "
                     "(exact zeros, as at t = 0, not drawn)", fontsize=10)
    _mark_the_turn((excess_ax, gap_ax), first)  # labelled in the gap's legend
    _legend_outside(gap_ax)
    messages = [run.messages_per_step for run in runs]
    drawn = bars.bar(range(len(runs)), messages, color=colours)
    bars.bar_label(drawn, labels=[
        f"{m:,}\n{r.rounds} round{'s' if r.rounds != 1 else ''}"
        for m, r in zip(messages, runs, strict=True)], fontsize=8, padding=2)
    bars.set_xticks(range(len(runs)), labels, fontsize=8, rotation=15 if len(runs) > 3 else 0)
    bars.set_xlim(-0.6, max(len(runs), 3) - 0.4)
    bars.set_ylabel("messages per step (whole swarm)")
    bars.set_ylim(0, 1.35 * max(messages))
    bars.set_title("messages per step\n(centralized: centres to neighbours,\n"
                   "inputs to a centre and back)", fontsize=9)
    what = None
    for run, label, colour in zip(runs, labels, colours, strict=True):
        ratio = _over_centralized(run)
        if ratio is not None:
            values, what = ratio
            excess_ax.plot(run.t, values, color=colour, lw=1.1, ls=_style(run), label=label)
    excess_ax.axhline(1.0, color="0.3", lw=0.8, ls=":")
    excess_ax.set_xlabel("t (s)")
    excess_ax.set_ylabel("worst / centralized")
    excess_ax.set_title(f"worst agent's {what or 'error'} over the centralized\nfilter's "
                        "(1: as good as it; below 1: the agent happens to be nearer the truth)",
                        fontsize=9)
    return figure


def figure_methods(runs: Sequence[RunData], path: Path) -> Path:
    """:func:`draw_methods` saved to ``path``."""
    return _save(draw_methods(runs), path)


def _check_comparable(runs: Sequence[RunData]) -> None:
    first = runs[0]
    for run in runs[1:]:
        for what, a, b in (("scenario", first.name, run.name), ("agents", first.agents,
                                                                 run.agents),
                           ("seed", first.seed, run.seed)):
            if a != b:
                raise ConfigError(
                    f"cannot compare {run.run_dir} with {first.run_dir}: {what} {b} there, "
                    f"{a} here (compare runs of one scenario, N and seed that differ in "
                    "consensus.method)"
                )


def make_comparison(run_dirs: Sequence[Path | str], out: Path | str) -> list[Path]:
    """``fig_methods.png`` in ``out`` comparing the consensus methods of ``run_dirs``.

    Raises
    ------
    ConfigError
        No run directories, one that is not a run directory, or runs of
        different scenarios, swarm sizes or seeds.
    ReportDependencyError
        matplotlib is not installed.
    """
    new_figure(1, 1)
    if not run_dirs:
        raise ConfigError("no run directories to compare")
    runs = [RunData(Path(run_dir)) for run_dir in run_dirs]
    _check_comparable(runs)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return [figure_methods(runs, out / "fig_methods.png")]


def make_report(
    run_dir: Path | str, out: Path | str | None = None, focus_agent: int | None = None
) -> list[Path]:
    """Write the figures of a run directory; returns the PNG paths.

    Raises
    ------
    ConfigError
        Not a run directory, or a focus agent outside the swarm.
    ReportDependencyError
        matplotlib is not installed.
    """
    new_figure(1, 1)  # fail first, and clearly, without matplotlib
    run = RunData(Path(run_dir))
    out = Path(run_dir) if out is None else Path(out)
    out.mkdir(parents=True, exist_ok=True)
    focus = run.summary.get("focus_agent", min(5, run.agents - 1)) if focus_agent is None \
        else focus_agent
    if not 0 <= focus < run.agents:
        raise ConfigError(f"--focus-agent must be in [0, {run.agents - 1}], got {focus}")
    written = [figure_2a(run, out / "fig2a_trajectories.png")]
    if "true_coefficients" in run.series:
        written.append(figure_2b(run, focus, out / "fig2b_coefficient_errors.png"))
    else:
        written.append(figure_flow_rmse(run, focus, out / "fig2b_flow_rmse.png"))
    if "map_t" in run.series:
        written.append(figure_3(run, focus, out / "fig3_flow_maps.png"))
    written.append(figure_methods([run], out / "fig_methods.png"))
    return written


def report_command(run_dirs: Sequence[Path | str], out: Path | str | None = None,
                   focus_agent: int | None = None) -> list[Path]:
    """``flowswarm report RUN_DIR [RUN_DIR ...] [--out DIR] [--focus-agent K]``.

    One directory: :func:`make_report` (into ``--out``, default the run
    directory). Several: :func:`make_comparison` into ``--out``, which is then
    required (no run directory is the obvious place for a comparison).
    """
    run_dirs = list(run_dirs)
    if len(run_dirs) == 1:
        return make_report(run_dirs[0], out, focus_agent=focus_agent)
    if not run_dirs:
        raise ConfigError("flowswarm report needs a run directory")
    if out is None:
        raise ConfigError("with several run directories flowswarm report compares their "
                          "consensus methods: say where to write it with --out DIR")
    if focus_agent is not None:
        raise ConfigError("--focus-agent applies to the figures of one run directory, not "
                          "to the comparison of several")
    return make_comparison(run_dirs, out)
