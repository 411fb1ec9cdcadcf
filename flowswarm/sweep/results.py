"""A sweep's results: the figures of a run as a row, ``results.csv`` and
``summary.csv`` (median, interquartile range and count per cell), and the table
printed at the end.

Part of :mod:`flowswarm.sweep` (docs/studies.md).
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from agent import __version__
from flowswarm.sweep.plan import Plan
from simworld.metrics import FINAL_ONLY, SERIES
from simworld.recorder import RATIO_FIGURES
from viz.sweep_report import MAIN_FIGURES

#: ``error`` prefix of a run the executor lost (worker died, task could not be sent):
#: such a row is not done, and a rerun runs it again.
EXECUTOR_FAILURE = "executor: "
#: Files of a run directory: a sweep does not write into one.
RUN_DIR_FILES = ("summary.json", "timeseries.npz", "run.toml")
RESULTS, SUMMARY, SWEEP_JSON, STALE = "results.csv", "summary.csv", "sweep.json", \
    "results.stale.csv"

#: Columns of every per-agent figure (a list of N values) of ``summary["final"]``.
PER_AGENT = tuple(name for name in SERIES if f"{name}_centralized" in SERIES)


#: A run's communication cost: ``(results.csv column, short title)``; the printed
#: table and ``summary.csv`` give each cell's median.
COST_FIGURES = (
    ("consensus_rounds", "rounds/step"),
    ("edge_messages_per_step", "msgs/step"),
)


def figure_columns() -> list[str]:
    """The columns of a run's figures: ``final`` (per-agent ones as worst and median),
    ``ratios``, the cost (``consensus_rounds``, ``messages_per_step``,
    ``edge_messages_per_step``) and ``wall_s``."""
    columns = []
    for name in SERIES:
        columns += [f"{name}_worst", f"{name}_median"] if name in PER_AGENT else [name]
    columns += list(FINAL_ONLY)
    columns += [f"ratio_{name}_worst" for name in RATIO_FIGURES]
    return [*columns, "consensus_rounds", "messages_per_step", "edge_messages_per_step",
            "wall_s"]


def result_columns(grid_keys: Sequence[str]) -> list[str]:
    """Every column of ``results.csv``, in order."""
    return ["seed", *grid_keys, *figure_columns(), "status", "error", "run_key", "flowswarm"]


def _median(values: list[float]) -> float:
    ordered, middle = sorted(values), len(values) // 2
    return ordered[middle] if len(values) % 2 else (ordered[middle - 1] + ordered[middle]) / 2


def figures_of(summary: Mapping[str, Any]) -> dict[str, Any]:
    """A finished run's row figures from its summary (as in ``summary.json``).

    A per-agent figure gives ``<name>_worst`` (max over the agents) and
    ``<name>_median``; both are empty when any agent's value is undefined.
    """
    row: dict[str, Any] = {}
    for name, value in summary["final"].items():
        if isinstance(value, list | tuple) or name in PER_AGENT:
            values = None if value is None else [v for v in value if v is not None]
            complete = values is not None and values and len(values) == len(value)
            row[f"{name}_worst"] = max(values) if complete else None
            row[f"{name}_median"] = _median(values) if complete else None
        else:
            row[name] = value
    for name, value in summary["ratios"].items():
        row[f"ratio_{name}"] = value
    row["consensus_rounds"] = summary.get("consensus_rounds")
    row["messages_per_step"] = summary.get("messages_per_step")
    row["edge_messages_per_step"] = summary.get("edge_messages_per_step")
    row["wall_s"] = summary.get("wall_time_s")
    return row


# -- the files -----------------------------------------------------------------------------


def cell_text(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ""
    return str(value)


def _number(value: Any) -> float | None:
    """A CSV cell or a figure as a finite float, else ``None``."""
    if value is None or value == "":
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def read_rows(path: Path) -> list[dict[str, str]]:
    """The rows of a CSV file (none when it does not exist)."""
    if not path.is_file():
        return []
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def write_rows(path: Path, columns: Sequence[str], rows: Sequence[Mapping[str, Any]]) -> None:
    """Write a CSV file atomically (a temporary file renamed over it)."""
    temporary = path.with_name(path.name + ".tmp")
    with temporary.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(columns), restval="",
                                extrasaction="ignore")
        writer.writeheader()
        writer.writerows({k: cell_text(v) for k, v in row.items()} for row in rows)
    os.replace(temporary, path)


def is_done(row: Mapping[str, str]) -> bool:
    """Whether a stored row stands: it ran to the end or failed by itself, in this version."""
    if not row.get("run_key") or row.get("flowswarm") != __version__:
        return False
    return row.get("status") == "ok" or (
        row.get("status") == "failed" and not row.get("error", "").startswith(EXECUTOR_FAILURE))


def set_aside(directory: Path, rows: list[dict[str, str]]) -> None:
    """Append rows of other descriptions (or versions) to ``results.stale.csv``."""
    path = directory / STALE
    old = read_rows(path)
    columns = list(dict.fromkeys(
        column for row in [*old, *rows] for column in row if column is not None))
    write_rows(path, columns, [*old, *rows])


def _quantiles(values: list[float]) -> tuple[float, float, float]:
    """25th, 50th and 75th percentiles (linear interpolation between order statistics)."""
    ordered = sorted(values)

    def at(q: float) -> float:
        position = q * (len(ordered) - 1)
        low = math.floor(position)
        high = min(low + 1, len(ordered) - 1)
        return ordered[low] + (ordered[high] - ordered[low]) * (position - low)

    return at(0.25), at(0.5), at(0.75)


def _defined(rows: Sequence[Mapping[str, Any]], column: str) -> list[float]:
    """The column's values that are numbers, in row order."""
    return [v for v in (_number(row.get(column)) for row in rows) if v is not None]


def summarize(plan: Plan, rows: Mapping[int, Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per cell: its grid values, runs, ok, failed, and the median, quartiles,
    interquartile range and count (of defined values) of each main figure."""
    by_cell: dict[int, list[Mapping[str, Any]]] = {}
    for run in plan.runs:
        by_cell.setdefault(run.cell, []).append(rows[run.index])
    cells = []
    for number, labels in enumerate(plan.cells):
        cell_rows = by_cell.get(number, [])
        ok = [row for row in cell_rows if row.get("status") == "ok"]
        entry: dict[str, Any] = dict(labels)
        entry.update(runs=len(cell_rows), ok=len(ok), failed=len(cell_rows) - len(ok))
        for column, _ in COST_FIGURES:
            values = _defined(ok, column)
            entry[f"{column}_median"] = _quantiles(values)[1] if values else None
        for column, _ in MAIN_FIGURES:
            values = _defined(ok, column)
            q25, median, q75 = _quantiles(values) if values else (None, None, None)
            entry.update({f"{column}_median": median, f"{column}_q25": q25,
                          f"{column}_q75": q75,
                          f"{column}_iqr": None if q25 is None else q75 - q25,
                          f"{column}_count": len(values)})
        cells.append(entry)
    return cells


def summary_columns(grid_keys: Sequence[str]) -> list[str]:
    columns = [*grid_keys, "runs", "ok", "failed",
               *(f"{column}_median" for column, _ in COST_FIGURES)]
    for column, _ in MAIN_FIGURES:
        columns += [f"{column}_{part}" for part in ("median", "q25", "q75", "iqr", "count")]
    return columns


def _g(value: float | None, digits: int = 5) -> str:
    return "n/a" if value is None else f"{value:.{digits}g}"


def summary_table(plan: Plan, cells: Sequence[Mapping[str, Any]]) -> str:
    """The table ``flowswarm sweep`` prints: per cell, ok/runs, the median cost
    (rounds and edge messages delivered per step) and each main figure's median,
    interquartile range and count of defined values."""
    keys = plan.grid_keys or ["cell"]
    label_rows = [[str(cell.get(key, "all runs")) for key in keys] for cell in cells]
    widths = [max(len(key), *(len(row[i]) for row in label_rows)) for i, key in enumerate(keys)]
    blocks = [max(len(title) + 2, 27) for _, title in MAIN_FIGURES]
    head = "  ".join(f"{key:<{w}}" for key, w in zip(keys, widths, strict=True)) + "  "
    cost = "".join(f"{title:<{len(title) + 2}}" for _, title in COST_FIGURES)
    lines = [head + f"{'runs':<8}" + cost + "".join(
                 f"{title:<{block}}" for (_, title), block in zip(MAIN_FIGURES, blocks,
                                                                 strict=True)),
             " " * len(head) + f"{'ok/all':<8}" + "".join(
                 f"{'median':<{len(title) + 2}}" for _, title in COST_FIGURES) + "".join(
                 f"{'median':<11}{'IQR':<11}{'n':<{block - 22}}" for block in blocks)]
    for labels, cell in zip(label_rows, cells, strict=True):
        text = "  ".join(f"{label:<{w}}" for label, w in zip(labels, widths, strict=True))
        text += "  " + f"{cell['ok']}/{cell['runs']}".ljust(8)
        for column, title in COST_FIGURES:
            text += f"{_g(cell.get(f'{column}_median'), 4):<{len(title) + 2}}"
        for (column, _), block in zip(MAIN_FIGURES, blocks, strict=True):
            text += (f"{_g(cell[f'{column}_median']):<11}{_g(cell[f'{column}_iqr'], 3):<11}"
                     f"{cell[f'{column}_count']:<{block - 22}}")
        lines.append(text)
    return "\n".join(line.rstrip() for line in lines)


