"""``flowswarm report SWEEP_DIR``: the main figures of a sweep, per grid cell, as PNG files.

From a directory written by ``flowswarm sweep`` (``results.csv``, and
``sweep.json`` for the grid's order), :func:`make_sweep_report` writes one
figure per main figure of :data:`MAIN_FIGURES`, each a box plot per grid cell
(median, quartiles, whiskers to 1.5 IQR) with every run drawn over it as a
jittered point, and the cell's failed runs named under its label:

- ``sweep_coef_ratio.png`` -- worst agent's coefficient RMSE over the centralized
  filter's (1 is the limit);
- ``sweep_estimate_gap.png`` -- the estimate gap (0 is the limit);
- ``sweep_path_flow_error.png`` -- the worst agent's flow error on the swarm's path;
- ``sweep_centre_spread.png`` -- the formation's centre spread.

A figure no run defines (the coefficient figures of a flow outside the span of
the basis) is left out. :func:`report_directory` picks the sweep report or the
run report (:func:`viz.report.make_report`) by what the directory holds.

matplotlib is an optional extra (``pip install -e '.[report]'``), imported
only here, through its object API (no pyplot, no global backend change).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from agent.errors import ConfigError
from viz.report import new_figure

#: The figures a sweep summarizes: ``(results.csv column, short title)``.
MAIN_FIGURES = (
    ("ratio_coef_rmse_worst", "coef ratio worst/central"),
    ("estimate_gap", "estimate gap"),
    ("flow_rmse_path_worst", "path flow err (worst)"),
    ("center_spread", "centre spread"),
)
#: Per main figure: the PNG's name, the axis label, and whether a log axis may suit it.
PLOTS = {
    "ratio_coef_rmse_worst": ("sweep_coef_ratio.png", "worst agent / centralized\n"
                              "coefficient RMSE (1 is the limit)", False),
    "estimate_gap": ("sweep_estimate_gap.png", "estimate gap\n"
                     r"$\max_k \mathrm{RMS}(\hat a_k - \hat a_c)\,/\,\mathrm{RMS}(\hat a_c - a)$",
                     True),
    "flow_rmse_path_worst": ("sweep_path_flow_error.png", "worst agent's flow RMSE\n"
                             "on the swarm's last orbit", True),
    "center_spread": ("sweep_centre_spread.png", r"centre spread $\max_k |c_k - \bar c|$",
                      True),
}
#: Columns of results.csv that are not grid keys (the figures come between these).
_NOT_GRID = ("seed",)


def is_sweep_dir(path: Path | str) -> bool:
    """Whether ``path`` is a sweep directory (it holds ``results.csv``)."""
    return (Path(path) / "results.csv").is_file()


def _number(text: str | None) -> float | None:
    try:
        value = float(text) if text not in (None, "") else None
    except ValueError:
        return None
    return value if value is not None and math.isfinite(value) else None


class SweepData:
    """A sweep directory read back: its grid keys, and its rows grouped by grid cell."""

    def __init__(self, sweep_dir: Path) -> None:
        sweep_dir = Path(sweep_dir)
        if not is_sweep_dir(sweep_dir):
            raise ConfigError(f"{sweep_dir} is not a sweep directory: no results.csv "
                              "(write one with flowswarm sweep --out DIR)")
        with (sweep_dir / "results.csv").open(newline="") as handle:
            reader = csv.DictReader(handle)
            columns = list(reader.fieldnames or [])
            self.rows = list(reader)
        described = {}
        if (sweep_dir / "sweep.json").is_file():
            described = json.loads((sweep_dir / "sweep.json").read_text())
        grid = described.get("grid")
        if grid is not None:
            self.grid_keys = [key for key, _ in grid]
            order = {key: list(values) for key, values in grid}
        else:  # the grid keys come between seed and the first figure column
            first = min((columns.index(c) for c, _ in MAIN_FIGURES if c in columns),
                        default=len(columns))
            self.grid_keys = [c for c in columns[:first] if c not in _NOT_GRID]
            order = {}
        self.scenario = str(described.get("scenario", sweep_dir.name))
        self.name = sweep_dir.name
        cells: dict[tuple[str, ...], list[dict[str, str]]] = {}
        for row in self.rows:
            cells.setdefault(tuple(row.get(key, "") for key in self.grid_keys), []).append(row)

        def rank(cell: tuple[str, ...]) -> tuple:
            return tuple(order[key].index(value) if value in order.get(key, []) else math.inf
                         for key, value in zip(self.grid_keys, cell, strict=True))

        self.cells = sorted(cells.items(), key=lambda item: rank(item[0]))

    def label(self, cell: tuple[str, ...]) -> str:
        if not self.grid_keys:
            return "all runs"
        if len(self.grid_keys) == 1:
            return cell[0]
        return "\n".join(f"{key.split('.')[-1]}={value}"
                         for key, value in zip(self.grid_keys, cell, strict=True))

    def values(self, column: str) -> list[list[float]]:
        """Per cell, the defined values of ``column`` over its ok runs."""
        return [[v for v in (_number(row.get(column)) for row in rows
                             if row.get("status") == "ok") if v is not None]
                for _, rows in self.cells]

    def failed(self) -> list[int]:
        return [sum(row.get("status") != "ok" for row in rows) for _, rows in self.cells]


def draw_cells(data: SweepData, column: str):
    """A box plot per cell of ``column``, every run a jittered point over it."""
    import numpy as np

    _, axis_label, may_log = PLOTS[column]
    values = data.values(column)
    failed = data.failed()
    figure = new_figure(max(5.0, 1.4 * len(values) + 2.0), 4.6)
    ax = figure.subplots()
    positions = np.arange(1, len(values) + 1)
    shown = [v if v else [np.nan] for v in values]
    ax.boxplot(shown, positions=positions, widths=0.55, showfliers=False,
               medianprops={"color": "C3", "lw": 1.6}, boxprops={"color": "0.3"},
               whiskerprops={"color": "0.3"}, capprops={"color": "0.3"})
    rng = np.random.default_rng(0)  # the same jitter every time
    for position, cell_values in zip(positions, values, strict=True):
        if cell_values:
            jitter = rng.uniform(-0.16, 0.16, len(cell_values))
            ax.plot(position + jitter, cell_values, "o", color="C0", ms=3.5, alpha=0.55,
                    mec="none")
    labels = [data.label(cell) for cell, _ in data.cells]
    labels = [f"{label}\n{len(v)} runs" + (f", {n} failed" if n else "")
              for label, v, n in zip(labels, values, failed, strict=True)]
    ax.set_xticks(positions, labels, fontsize=8)
    flat = [v for cell_values in values for v in cell_values]
    positive = [v for v in flat if v > 0]
    if may_log and positive and min(flat) >= 0 and max(positive) / min(positive) > 30:
        if min(flat) > 0:
            ax.set_yscale("log")
        else:  # exact zeros (the centralized baseline's gap): linear below the least value
            ax.set_yscale("symlog", linthresh=min(positive))
    if column == "ratio_coef_rmse_worst" and flat:
        ax.axhline(1.0, color="0.5", lw=0.8, ls="--")
    ax.set_ylabel(axis_label, fontsize=9)
    ax.set_xlabel(" x ".join(data.grid_keys) or "")
    ax.grid(axis="y", color="0.9", lw=0.6)
    title = dict(MAIN_FIGURES)[column]
    ax.set_title(f"{data.scenario}: {title} per grid cell\nbox: median and quartiles, "
                 "whiskers to 1.5 IQR; a dot per run", fontsize=9)
    return figure


def make_sweep_report(sweep_dir: Path | str, out: Path | str | None = None) -> list[Path]:
    """Write the sweep's figures (into ``out``, default the sweep directory); the PNG paths.

    Raises
    ------
    ConfigError
        Not a sweep directory, or one without a finished run.
    ReportDependencyError
        matplotlib is not installed.
    """
    new_figure(1, 1)  # fail first, and clearly, without matplotlib
    data = SweepData(Path(sweep_dir))
    if not any(row.get("status") == "ok" for row in data.rows):
        raise ConfigError(f"{sweep_dir}: no run of the sweep finished (status ok): nothing "
                          "to draw")
    out = Path(sweep_dir) if out is None else Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for column, _ in MAIN_FIGURES:
        if not any(data.values(column)):
            continue  # undefined in this sweep (no true coefficients)
        figure = draw_cells(data, column)
        path = out / PLOTS[column][0]
        figure.savefig(path)
        written.append(path)
    return written


def report_directory(run_dir: Path | str, out: Path | str | None = None,
                     focus_agent: int | None = None) -> list[Path]:
    """``flowswarm report DIR``: a sweep directory's figures, or a run directory's."""
    if not is_sweep_dir(run_dir):
        from viz.report import make_report

        return make_report(run_dir, out, focus_agent=focus_agent)
    if focus_agent is not None:
        raise ConfigError("--focus-agent applies to the figures of a run directory, not to "
                          "a sweep's")
    return make_sweep_report(run_dir, out)


__all__ = ["MAIN_FIGURES", "SweepData", "is_sweep_dir", "make_sweep_report",
           "report_directory"]
