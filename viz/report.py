"""``flowswarm report RUN_DIR``: the note's figures as PNG files.

From a run directory (``summary.json``, ``timeseries.npz``, ``run.toml``):

- ``fig2a_trajectories.png`` -- the agents' trajectories over the true flow,
  with their inertial velocities at the end (whole domain, and a close-up of
  the formation);
- ``fig2b_coefficient_errors.png`` -- the focus agent's coefficient errors
  ``|ahat_j - a_j|`` and its coefficient RMSE beside the centralized filter's
  (only when the true flow is in the span of the basis); otherwise
  ``fig2b_flow_rmse.png`` with the flow RMSE of every agent and of the
  centralized filter;
- ``fig3_flow_maps.png`` -- true and estimated flow, and the percent flow
  error ``100 |fhat - f| / |f|`` of the focus agent at the two map times
  (t = 10 s and the end), with the paths flown so far.

matplotlib is an optional extra (``pip install 'flowswarm[report]'``); it is
used through its object API (no pyplot, no global backend change).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from agent.errors import ConfigError
from agent.spec import load_spec
from agent.steering import circle_centre, course
from simworld.truth import build_flow

#: Seconds of trajectory drawn solid in Fig. 2a (the rest is faded).
SETTLE = 20.0


class ReportDependencyError(RuntimeError):
    """matplotlib is missing."""


def _figure(width: float, height: float):
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise ReportDependencyError(
            "flowswarm report needs matplotlib, an optional extra: "
            "pip install 'flowswarm[report]' (or pip install matplotlib)"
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
            raise ConfigError(
                f"{run_dir} is not a run directory: missing {', '.join(missing)} "
                "(write one with flowswarm sim --out DIR)"
            )
        self.summary = json.loads((run_dir / "summary.json").read_text())
        with np.load(run_dir / "timeseries.npz") as data:
            self.series = {name: data[name] for name in data.files}
        self.spec = load_spec(run_dir / "run.toml")
        self.flow = build_flow(self.spec)
        self.width = float(self.spec.domain.width)
        self.height = float(self.spec.domain.height)
        self.name = str(self.summary.get("scenario", self.spec.scenario))
        self.t = self.series["t"]
        self.agents = self.series["positions"].shape[1]

    def index_at(self, t: float) -> int:
        return int(np.argmin(np.abs(self.t - t)))

    def grid(self, samples: int):
        """A ``samples x samples`` grid: points, basis values, true flow."""
        x = np.linspace(0.0, self.width, samples)
        y = np.linspace(0.0, self.height, samples)
        points = (x[None, :] + 1j * y[:, None]).reshape(-1)
        psi = self.spec.basis.evaluate(points)
        return points, psi, self.flow.velocity(points)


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


def figure_2a(run: RunData, path: Path) -> Path:
    """Trajectories over the true flow, with the final inertial velocities."""
    figure = _figure(11.5, 5.6)
    whole, close = figure.subplots(1, 2)
    positions, headings = run.series["positions"], run.series["headings"]
    colours = _colours(run.agents)
    points, _, truth = run.grid(17)
    final = positions[-1]
    velocity = np.exp(1j * headings[-1]) + run.flow.velocity(final)
    omega0 = run.spec.omega0
    _, unit = course(headings[-1], run.flow.velocity(final))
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
        for k in range(run.agents):
            ax.plot(positions[:, k].real, positions[:, k].imag, color=colours[k], lw=0.5,
                    alpha=0.25)
            ax.plot(positions[: settle + 1, k].real, positions[: settle + 1, k].imag,
                    color=colours[k], lw=1.0)
        ax.plot(circle.real, circle.imag, "k--", lw=0.8,
                label="circle of radius 1/|$\\omega_0$| about the mean centre")
        ax.plot(positions[0].real, positions[0].imag, "o", mfc="none", mec="k", ms=4,
                label="start")
        ax.scatter(final.real, final.imag, c=colours, s=22, zorder=3, label="end")
        _quiver(ax, final, velocity, "k", 2.0 if zoom else 1.0, width=0.004, zorder=4)
    _domain_axes(whole, run, f"{run.name}: trajectories over the true flow (N = {run.agents}; "
                 f"solid: first {run.t[settle]:g} s, faded: to {run.t[-1]:g} s)")
    close.set_xlim(centre.real - span, centre.real + span)
    close.set_ylim(centre.imag - span, centre.imag + span)
    close.set_aspect("equal")
    close.set_xlabel("x")
    close.set_title("close-up of the formation; black: inertial velocity "
                    r"$e^{i\theta_k} + f(r_k)$ at the end", fontsize=10)
    whole.legend(loc="upper right", fontsize=8)
    figure.savefig(path)
    return path


def figure_2b(run: RunData, focus: int, path: Path) -> Path:
    """The focus agent's coefficient errors and RMSE beside the centralized filter's."""
    truth = run.series["true_coefficients"]
    estimates = run.series["estimates"][:, focus]
    t = run.t
    figure = _figure(10.0, 7.0)
    top, bottom = figure.subplots(2, 1, sharex=True)
    basis = run.spec.basis
    first = basis.first_index
    for j in range(truth.size):
        m, n = divmod(j, basis.nbar)
        top.plot(t, np.abs(estimates[:, j] - truth[j]), lw=1.0,
                 label=f"$a_{{{m + first},{n + first}}}$")
    top.set_yscale("log")
    top.set_ylabel(rf"$|\hat a_{{{focus},j}} - a_j|$")
    top.set_title(f"{run.name}: coefficient errors of agent {focus}", fontsize=10)
    top.legend(ncol=5, fontsize=7, loc="upper right")
    everyone = run.series["coef_rmse"]
    for k in range(everyone.shape[1]):
        if k != focus:
            bottom.plot(t, everyone[:, k], color="0.75", lw=0.6)
    bottom.plot(t, everyone[:, focus], color="C3", lw=1.6, label=f"agent {focus}")
    bottom.plot(t, run.series["coef_rmse_centralized"], "k--", lw=1.4, label="centralized")
    bottom.plot([], [], color="0.75", lw=0.6, label="other agents")
    bottom.set_yscale("log")
    bottom.set_xlabel("t (s)")
    bottom.set_ylabel("coefficient RMSE")
    final = run.summary.get("ratios", {}).get("coef_rmse_worst")
    note = "" if final is None else f" (final worst / centralized = {final:.3f})"
    bottom.set_title("decentralized vs centralized" + note, fontsize=10)
    bottom.legend(fontsize=8)
    figure.savefig(path)
    return path


def figure_flow_rmse(run: RunData, focus: int, path: Path) -> Path:
    """Flow RMSE of every agent and of the centralized filter (flows not in the span)."""
    figure = _figure(10.0, 4.5)
    ax = figure.subplots()
    rmse = run.series["flow_rmse"]
    for k in range(rmse.shape[1]):
        if k != focus:
            ax.plot(run.t, rmse[:, k], color="0.75", lw=0.6)
    ax.plot(run.t, rmse[:, focus], color="C3", lw=1.6, label=f"agent {focus}")
    ax.plot(run.t, run.series["flow_rmse_centralized"], "k--", lw=1.4, label="centralized")
    ax.plot([], [], color="0.75", lw=0.6, label="other agents")
    ax.set_yscale("log")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("flow RMSE over the domain")
    ax.set_title(f"{run.name}: the true flow is not in the span of the basis, so there are "
                 "no true coefficients; flow RMSE instead", fontsize=10)
    ax.legend(fontsize=8)
    figure.savefig(path)
    return path


def _clipped(flow: np.ndarray, limit: float) -> np.ndarray:
    speed = np.abs(flow)
    return np.where(speed > limit, flow * (limit / np.maximum(speed, 1e-300)), flow)


def _paths(ax, run: RunData, upto: int, colour: str) -> None:
    """The paths flown up to series index ``upto``: lines, or dots where sampled coarsely."""
    positions = run.series["positions"][: upto + 1]
    sampled = float(np.median(np.diff(run.t))) if len(run.t) > 1 else 0.0
    if sampled * abs(run.spec.omega0) > 0.3:  # under ~20 samples per lap
        ax.plot(positions.real.ravel(), positions.imag.ravel(), ".", color=colour, ms=0.8,
                alpha=0.35)
    else:
        ax.plot(positions.real, positions.imag, color=colour, lw=0.4, alpha=0.35)
    ax.plot(positions[-1].real, positions[-1].imag, "o", color="C3", ms=3.5, mec="w",
            mew=0.5)


def figure_3(run: RunData, focus: int, path: Path, samples: int = 101) -> Path:
    """True vs estimated flow, and percent-error maps at the two map times.

    The maps are evaluated on a ``samples x samples`` grid from the focus
    agent's estimates at the map times (the same definition as the run's
    ``map_percent_error``, on a finer grid).
    """
    from matplotlib.colors import LogNorm

    series = run.series
    if "map_t" not in series:
        raise ConfigError("timeseries.npz has no flow-error maps (map_t)")
    map_t = series["map_t"]
    figure = _figure(5.0 * (1 + len(map_t)) + 1.0, 5.6)
    axes = figure.subplots(1, 1 + len(map_t))
    clip = float(run.spec.estimator.clip)
    points, psi, truth = run.grid(15)
    end = run.index_at(map_t[-1])
    estimate = _clipped(psi @ series["estimates"][end, focus], clip)
    ax = axes[0]
    _quiver(ax, points, truth, "0.55", 1.0, width=0.004, label="true f")
    _quiver(ax, points, estimate, "#d99a00", 1.0, width=0.004,
            label=f"agent {focus}: fhat (|fhat| clipped at {clip:g})")
    _paths(ax, run, end, "C3")
    _domain_axes(ax, run, f"{run.name}: true (grey) and estimated (gold) flow\n"
                 f"of agent {focus} at t = {map_t[-1]:g} s; red: paths flown")
    ax.legend(loc="upper right", fontsize=7)
    fine, fine_psi, fine_truth = run.grid(samples)
    x = np.linspace(0.0, run.width, samples)
    y = np.linspace(0.0, run.height, samples)
    near = run.summary.get("flow_error_maps", {}).get("median_percent_error") or []
    norm = LogNorm(vmin=1.0, vmax=1000.0)
    image = None
    for number, (ax, when) in enumerate(zip(axes[1:], map_t, strict=True)):
        index = run.index_at(when)
        error = np.abs(fine_psi @ series["estimates"][index, focus] - fine_truth)
        with np.errstate(divide="ignore", invalid="ignore"):
            percent = (100.0 * error / np.abs(fine_truth)).reshape(samples, samples)
        image = ax.pcolormesh(x, y, np.clip(percent, 1.0, 1000.0), cmap="viridis", norm=norm,
                              shading="gouraud")
        contours = ax.contour(x, y, percent, levels=[10.0, 100.0], colors=["w", "0.85"],
                              linewidths=0.7)
        ax.clabel(contours, fmt="%g %%", fontsize=7)
        _paths(ax, run, index, "w")
        label = f"\nmedian within 2 radii of the formation: {near[number]:.1f} %" \
            if number < len(near) else ""
        _domain_axes(ax, run, f"percent flow error of agent {focus} at t = {when:g} s{label}")
    figure.colorbar(image, ax=list(axes[1:]), shrink=0.85, extend="both",
                    label=r"$100\,|\hat f - f| / |f|$ (%), log scale")
    figure.savefig(path)
    return path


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
    _figure(1, 1)  # fail first, and clearly, without matplotlib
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
    return written
