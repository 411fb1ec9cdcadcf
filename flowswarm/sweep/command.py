"""``flowswarm sweep``: the sweep itself (resumable, with a progress line) and its
command line.

Part of :mod:`flowswarm.sweep` (docs/studies.md).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from collections.abc import Mapping
from concurrent.futures import as_completed
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from agent import __version__
from flowswarm.sweep.executors import dask_distributed, open_executor, run_task, task_of
from flowswarm.sweep.plan import Plan, Run, describe_error, parse_grid, parse_seeds, plan_sweep
from flowswarm.sweep.results import (
    EXECUTOR_FAILURE,
    RESULTS,
    RUN_DIR_FILES,
    STALE,
    SUMMARY,
    SWEEP_JSON,
    cell_text,
    is_done,
    read_rows,
    result_columns,
    set_aside,
    summarize,
    summary_columns,
    summary_table,
    write_rows,
)
from simworld.progress import LiveLine, bar
from viz.sweep_report import MAIN_FIGURES

# -- progress ------------------------------------------------------------------------------


def _duration_text(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    return f"{seconds // 60}m{seconds % 60:02d}s" if seconds >= 60 else f"{seconds}s"


class SweepProgress:
    """Runs done, failed and the time left, on stderr, through the sim's live line
    (:class:`simworld.progress.LiveLine`)."""

    def __init__(self, label: str, total: int, already: int = 0, skipped: int = 0,
                 stream: TextIO | None = None, refresh: float = 4.0) -> None:
        # already: rows there before any run (done before, or failed without running)
        self.label, self.total, self.already, self.skipped = label, total, already, skipped
        self.line = LiveLine(stream, refresh)

    def __call__(self, computed: int, failed: int) -> None:
        done = self.already + computed
        fraction = done / self.total if self.total else 1.0
        finished = done >= self.total
        if not self.line.due(fraction, finished):
            return
        elapsed = self.line.elapsed()
        rate = computed / elapsed if elapsed > 0 else 0.0
        left = (self.total - done) / rate if rate > 0 else float("nan")
        skipped = f"  skipped {self.skipped}" if self.skipped else ""
        self.line.show(f"{self.label} {bar(fraction)} {done}/{self.total} runs  "
                       f"failed {failed}{skipped}  {rate:.2g} runs/s  "
                       f"eta {_duration_text(left)}", finished)


# -- the sweep -----------------------------------------------------------------------------


@dataclass
class SweepResult:
    """What :func:`run_sweep` did: rows in sweep order and the counts."""

    rows: list[dict[str, Any]]
    cells: list[dict[str, Any]]
    ran: int = 0  #: runs computed now
    skipped: int = 0  #: runs done by an earlier call, not computed again
    failed: int = 0  #: rows with status failed (computed now or before)
    stale: int = 0  #: rows of other descriptions moved to results.stale.csv
    wall_s: float = 0.0
    blas_threads: list[int | None] = field(default_factory=list)
    workers: int = 0  #: distinct worker processes that ran a run


def _labelled(run: Run, row: Mapping[str, Any]) -> dict[str, Any]:
    """A row with this plan's seed and grid labels, key and version."""
    out = dict(row)
    out.update({"seed": run.seed, **dict(run.labels), "run_key": run.key,
                "flowswarm": __version__})
    return out


def _check_directory(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a directory")
    held = [name for name in RUN_DIR_FILES if (out / name).exists()]
    if held:
        raise ValueError(f"--out {out} holds a run directory ({', '.join(held)}): give a "
                         "sweep its own directory")


def _resume(plan: Plan, out: Path) -> tuple[dict[int, dict[str, Any]], list[Run], int, list]:
    """What ``out`` already holds: ``(rows kept by run index, runs to do, runs done before,
    stored rows of other descriptions or versions)``."""
    stored = read_rows(out / RESULTS)
    keys = {run.key for run in plan.runs if run.key}
    done = {row["run_key"]: row for row in stored if is_done(row) and row["run_key"] in keys}
    stale = [row for row in stored if row.get("run_key")
             and (row["run_key"] not in keys or row.get("flowswarm") != __version__)]
    rows: dict[int, dict[str, Any]] = {}
    todo: list[Run] = []
    for run in plan.runs:
        if run.spec is None:  # cannot run: recorded again each time, at no cost
            rows[run.index] = _labelled(run, {"status": "failed", "error": run.error})
        elif run.key in done:
            rows[run.index] = _labelled(run, done[run.key])
        else:
            todo.append(run)
    skipped = sum(run.key in done for run in plan.runs if run.spec is not None)
    return rows, todo, skipped, stale


def run_sweep(plan: Plan, out: Path, executor: str = "local", scheduler: str | None = None,
              workers: int | None = None, progress: bool = True,
              stream: TextIO | None = None) -> SweepResult:
    """Run what of ``plan`` is not done yet in ``out``; write its files; return the rows.

    Rows already in ``out/results.csv`` with a run key of this plan that are done are
    kept and not run again; rows of other descriptions or versions are moved to
    ``results.stale.csv``. New rows are appended to ``results.csv`` as their runs
    finish (an interrupted sweep keeps them); at the end it is rewritten in sweep
    order, with ``summary.csv`` and ``sweep.json``. The executor is started (and a
    scheduler reached) before anything is written, and not at all when nothing is
    left to run.
    """
    started = time.perf_counter()
    stream = stream if stream is not None else sys.stderr
    out = Path(out)
    _check_directory(out)
    rows, todo, skipped, stale = _resume(plan, out)
    result = SweepResult(rows=[], cells=[], skipped=skipped, stale=len(stale))
    columns = result_columns(plan.grid_keys)
    results = out / RESULTS
    seen_workers: set[str] = set()
    with open_executor(executor, scheduler, workers) if todo else nullcontext() as pool:
        out.mkdir(parents=True, exist_ok=True)
        if stale:
            set_aside(out, stale)
            print(f"sweep: moved {len(stale)} rows of other run descriptions or versions "
                  f"from {results} to {out / STALE}", file=stream)
        write_rows(results, columns, [rows[index] for index in sorted(rows)])
        _write_sweep_json(out, plan, executor, scheduler, workers, result, complete=False)
        if pool is not None:
            # seed-major order: every cell has its first runs early
            todo.sort(key=lambda run: (plan.seeds.index(run.seed), run.cell))
            show = SweepProgress(f"sweep {plan.scenario}", len(plan.runs),
                                 len(plan.runs) - len(todo), result.skipped,
                                 stream) if progress else None
            failed = sum(row["status"] == "failed" for row in rows.values())
            with results.open("a", newline="") as handle:
                writer = csv.DictWriter(handle, fieldnames=columns, restval="",
                                        extrasaction="ignore")
                futures = {pool.submit(run_task, task_of(run)): run for run in todo}
                for future in as_completed(futures):
                    run = futures.pop(future)
                    try:
                        reply = future.result()
                    except Exception as error:  # the executor lost it: a rerun runs it
                        reply = {"status": "failed", "figures": {}, "blas_threads": None,
                                 "worker": None,
                                 "error": EXECUTOR_FAILURE + describe_error(error)}
                    row = _labelled(run, {**reply["figures"], "status": reply["status"],
                                          "error": reply["error"]})
                    rows[run.index] = row
                    writer.writerow({k: cell_text(v) for k, v in row.items()})
                    handle.flush()
                    result.ran += 1
                    failed += row["status"] == "failed"
                    if reply["blas_threads"] not in result.blas_threads:
                        result.blas_threads.append(reply["blas_threads"])
                    if reply["worker"] is not None:
                        seen_workers.add(reply["worker"])
                    if show is not None:
                        show(result.ran, failed)
    result.rows = [rows[index] for index in sorted(rows)]
    result.cells = summarize(plan, rows)
    result.failed = sum(row["status"] == "failed" for row in result.rows)
    result.workers = len(seen_workers)
    write_rows(results, columns, result.rows)
    write_rows(out / SUMMARY, summary_columns(plan.grid_keys), result.cells)
    result.wall_s = time.perf_counter() - started
    _write_sweep_json(out, plan, executor, scheduler, workers, result, complete=True)
    return result


def _write_sweep_json(out: Path, plan: Plan, executor: str, scheduler: str | None,
                      workers: int | None, result: SweepResult, complete: bool) -> None:
    data = {"flowswarm": __version__, "complete": complete, **plan.describe(),
            "executor": {"kind": executor, "scheduler": scheduler, "workers": workers},
            "ran": result.ran, "skipped": result.skipped, "failed": result.failed,
            "stale": result.stale, "wall_s": result.wall_s,
            "blas_threads": result.blas_threads, "worker_processes": result.workers,
            "main_figures": [column for column, _ in MAIN_FIGURES]}
    temporary = out / (SWEEP_JSON + ".tmp")
    temporary.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(temporary, out / SWEEP_JSON)


# -- the command ---------------------------------------------------------------------------


def add_sweep_parser(commands) -> None:
    """Register ``flowswarm sweep`` on an argparse subparsers object."""
    sweep = commands.add_parser(
        "sweep", help="run the engine over seeds x grid cells, locally or on Dask",
        description="Run the in-process engine for every seed of every grid cell and write "
        "DIR/results.csv (one row per run), DIR/summary.csv (median, IQR and count of the "
        "main figures per cell) and DIR/sweep.json. A rerun skips the runs already done. "
        "See docs/studies.md.")
    sweep.add_argument("--scenario", required=True, metavar="PRESET|RUNFILE",
                       help="preset (fig2, fig3) or a TOML run file")
    sweep.add_argument("--seeds", required=True,
                       help="run seeds: 0,1,2 or 0-99 (both ends included) or 0-3,7")
    sweep.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                       help="a run-file key and its values (repeatable: the cells are the "
                       "product), e.g. consensus.method=pi,ratio")
    sweep.add_argument("--set", dest="overrides", action="append", default=[],
                       metavar="SECTION.KEY=VALUE",
                       help="override a run-file value for every run (repeatable)")
    sweep.add_argument("--agents", type=int, metavar="N", help="number of agents (run.agents)")
    sweep.add_argument("--duration", type=float, metavar="T",
                       help="simulated seconds (run.duration)")
    sweep.add_argument("--out", type=Path, required=True, metavar="DIR",
                       help="sweep directory (a rerun into it skips what is done)")
    sweep.add_argument("--executor", choices=["local", "dask"],
                       help="local process pool (default) or a Dask cluster (default with "
                       "--scheduler; needs the cluster extra: pip install -e '.[cluster]')")
    sweep.add_argument("--scheduler", metavar="ADDRESS",
                       help="Dask scheduler, e.g. tcp://10.0.0.5:8786 (default with "
                       "--executor dask: a local cluster of --workers processes on 127.0.0.1)")
    sweep.add_argument("--workers", type=int, metavar="N",
                       help="worker processes (local: default the CPU count; dask local "
                       "cluster: default 2)")
    sweep.add_argument("--quiet", action="store_true", help="no progress display")
    sweep.set_defaults(handler=_cmd_sweep)


def _executor_of(args: argparse.Namespace) -> str:
    executor = args.executor or ("dask" if args.scheduler else "local")
    if args.scheduler is not None and executor != "dask":
        raise ValueError("--scheduler is the address of a Dask scheduler: use it with "
                         "--executor dask (or leave --executor out)")
    if args.scheduler is not None and args.workers is not None:
        raise ValueError("--workers sizes a local pool or a local Dask cluster; a cluster "
                         "at --scheduler has the workers started for it")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    return executor


def _cmd_sweep(args: argparse.Namespace) -> int:
    executor = _executor_of(args)
    seeds = parse_seeds(args.seeds)
    plan = plan_sweep(args.scenario, seeds, parse_grid(args.grid), args.overrides,
                      agents=args.agents, duration=args.duration)
    if executor == "dask":
        dask_distributed()  # say that the extra is missing before anything is written
    result = run_sweep(plan, args.out, executor, args.scheduler, args.workers,
                       progress=not args.quiet)
    print(summary_table(plan, result.cells))
    print(f"{len(result.rows)} runs: {result.ran} run now, {result.skipped} done before, "
          f"{result.failed} failed; {result.wall_s:.1f} s")
    print(f"wrote {args.out / RESULTS}, {args.out / SUMMARY} and {args.out / SWEEP_JSON}")
    if result.failed:
        print(f"flowswarm sweep: {result.failed} of {len(result.rows)} runs failed (their "
              f"reasons are in the error column of {args.out / RESULTS})", file=sys.stderr)
        return 1
    return 0
