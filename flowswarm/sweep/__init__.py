"""``flowswarm sweep``: Monte-Carlo sweeps of the engine over seeds x grid cells.

::

    flowswarm sweep --scenario fig2 --seeds 0-19 \\
        --grid consensus.method=pi,ratio,finite_time,centralized --out runs/methods

runs :func:`simworld.engine.run` once for every seed of every grid cell (the
product of the ``--grid`` values, over ``--set`` items on the scenario), on a
``concurrent.futures.Executor``: a local process pool by default, or a Dask
cluster (``--executor dask``; the ``cluster`` extra, imported only then).
``docs/studies.md`` is the user's page. The pieces:

The package, by job:

- :mod:`~flowswarm.sweep.plan` -- :func:`parse_seeds`, :func:`parse_grid`: the command
  line's seeds and grid;
  :func:`plan_sweep`: every run's complete description, built and checked before
  anything runs (an unknown key, a wrong type or a value out of range is refused
  naming it), and its :func:`run_key`;
- :mod:`~flowswarm.sweep.executors` -- :func:`run_task`: one run on a worker (BLAS
  pinned to one thread, so every executor gives the same numbers bit for bit),
  reduced to a row; the local and Dask executors;
- :mod:`~flowswarm.sweep.results` -- a row's figures, the CSV files and their
  statistics;
- :mod:`~flowswarm.sweep.command` -- :func:`run_sweep`: the rows of
  ``DIR/results.csv`` (appended as runs finish, so an interrupted sweep resumes
  where it stopped), ``DIR/summary.csv`` (median,
  interquartile range and count of the main figures per cell) and
  ``DIR/sweep.json`` (what was swept, and how).

What counts as a failed run: a description the schema refuses (key, type,
range, a ``[flow]`` key its kind does not take, parts that do not fit) stops the
sweep before it starts; a well-formed description that cannot run (PI gains
unstable on the graph, refused when the description is built) or fails running
(a flow too strong to fly in, a non-finite estimate, any exception) is a row
with ``status = failed`` and its ``error``, and the sweep goes on. A row is
done, and skipped by a rerun, when it is ``ok`` or failed by the run itself;
rows the executor lost (``error`` starting with ``executor:``) run again.
"""

from __future__ import annotations

from flowswarm.sweep.command import SweepResult, add_sweep_parser, run_sweep
from flowswarm.sweep.executors import blas_threads, open_executor, pin_blas_threads, run_task
from flowswarm.sweep.plan import (
    Plan,
    Run,
    code_hash,
    parse_grid,
    parse_seeds,
    plan_sweep,
    run_key,
    split_values,
)
from flowswarm.sweep.results import EXECUTOR_FAILURE, figures_of, result_columns

__all__ = [
    "EXECUTOR_FAILURE", "Plan", "Run", "SweepResult", "add_sweep_parser", "blas_threads",
    "code_hash", "figures_of", "open_executor", "parse_grid", "parse_seeds", "pin_blas_threads",
    "plan_sweep", "result_columns", "run_key", "run_sweep", "run_task", "split_values",
]
