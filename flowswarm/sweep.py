"""``flowswarm sweep``: Monte-Carlo sweeps of the engine over seeds x grid cells.

::

    flowswarm sweep --scenario fig2 --seeds 0-19 \\
        --grid consensus.method=pi,ratio,finite_time,centralized --out runs/methods

runs :func:`simworld.engine.run` once for every seed of every grid cell (the
product of the ``--grid`` values, over ``--set`` items on the scenario), on a
``concurrent.futures.Executor``: a local process pool by default, or a Dask
cluster (``--executor dask``; the ``cluster`` extra, imported only then).
``docs/studies.md`` is the user's page. The pieces:

- :func:`parse_seeds`, :func:`parse_grid`: the command line's seeds and grid;
- :func:`plan_sweep`: every run's complete description, built and checked before
  anything runs (an unknown key, a wrong type or a value out of range is refused
  naming it), and its :func:`run_key`;
- :func:`run_task`: one run on a worker (BLAS pinned to one thread, so every
  executor gives the same numbers bit for bit), reduced to a row;
- :func:`run_sweep`: the rows of ``DIR/results.csv`` (appended as runs finish, so
  an interrupted sweep resumes where it stopped), ``DIR/summary.csv`` (median,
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

import argparse
import csv
import ctypes
import hashlib
import itertools
import json
import logging
import math
import os
import re
import socket
import sys
import time
import traceback
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, TextIO

from agent import __version__
from agent.errors import ConfigError, UnstableConsensusError
from agent.spec import RunSpec, load_spec, parse_override
from simworld.metrics import FINAL_ONLY, SERIES
from simworld.recorder import RATIO_FIGURES
from viz.sweep_report import MAIN_FIGURES

#: Environment of every worker: one BLAS/OpenMP thread, so a run's arithmetic (and its
#: rounding) does not depend on the machine's core count or on the executor.
BLAS_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
#: Seconds to reach a Dask scheduler (and for it to have a worker) before giving up.
CONNECT_TIMEOUT = 10.0
#: ``error`` prefix of a run the executor lost (worker died, task could not be sent):
#: such a row is not done, and a rerun runs it again.
EXECUTOR_FAILURE = "executor: "
#: Failures of building a description that make a failed row rather than a refusal.
UNRUNNABLE = (UnstableConsensusError,)
#: Most runs one sweep takes.
MAX_RUNS = 1_000_000
#: Files of a run directory: a sweep does not write into one.
RUN_DIR_FILES = ("summary.json", "timeseries.npz", "run.toml")

RESULTS, SUMMARY, SWEEP_JSON, STALE = "results.csv", "summary.csv", "sweep.json", \
    "results.stale.csv"


# -- the command line's seeds and grid ---------------------------------------------------


def parse_seeds(text: str) -> list[int]:
    """``"0,1,2"``, ``"0-99"`` (both ends included) or mixes like ``"0-3,7"``.

    Raises
    ------
    ValueError
        Anything else: an empty item, a negative or non-integer seed, a range that
        runs backwards, a seed given twice, more than :data:`MAX_RUNS` seeds.
    """
    seeds: list[int] = []
    for part in text.split(","):
        match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if match is None:
            raise ValueError(
                f"--seeds {text!r}: {part.strip()!r} is not a seed or a range A-B (seeds "
                "are integers >= 0: 0,1,2 or 0-99 or 0-3,7)")
        low = int(match[1])
        high = low if match[2] is None else int(match[2])
        if high < low:
            raise ValueError(f"--seeds {text!r}: the range {part.strip()} runs backwards")
        if len(seeds) + high - low + 1 > MAX_RUNS:
            raise ValueError(f"--seeds {text!r}: more than {MAX_RUNS} seeds")
        seeds.extend(range(low, high + 1))
    twice = sorted({seed for seed in seeds if seeds.count(seed) > 1}) if \
        len(set(seeds)) != len(seeds) else []
    if twice:
        raise ValueError(f"--seeds {text!r}: seed {twice[0]} is given twice")
    return seeds


def _split_values(raw: str) -> list[str]:
    """``V1,V2,...`` split at the commas outside brackets, braces and quotes."""
    parts, current, depth, quote = [], [], 0, ""
    for char in raw:
        if quote:
            quote = "" if char == quote else quote
        elif char in "\"'":
            quote = char
        elif char in "[{":
            depth += 1
        elif char in "]}":
            depth -= 1
        elif char == "," and depth == 0:
            parts.append("".join(current).strip())
            current = []
            continue
        current.append(char)
    parts.append("".join(current).strip())
    return parts


def parse_grid(items: Sequence[str]) -> list[tuple[str, list[str]]]:
    """``["consensus.method=pi,ratio", ...]`` -> ``[("consensus.method", ["pi", "ratio"])]``.

    A value is read as TOML, as ``--set`` reads it (``pi`` needs no quotes; a list
    value ``[1, 2]`` may hold commas). Keys are checked against the schema later,
    by :func:`plan_sweep`.
    """
    grid: list[tuple[str, list[str]]] = []
    for item in items:
        name, sep, raw = item.partition("=")
        key = name.strip()
        if not sep or not re.fullmatch(r"[A-Za-z_]\w*\.[A-Za-z_]\w*", key):
            raise ValueError(f"--grid expects section.key=V1,V2,..., got {item!r}")
        values = _split_values(raw)
        if any(not value for value in values):
            raise ValueError(f"--grid {item!r}: an empty value (values are separated by "
                             "commas: --grid consensus.method=pi,ratio)")
        if any(key == seen for seen, _ in grid):
            raise ValueError(f"--grid {key} is given twice: list all its values in one "
                             f"--grid {key}=V1,V2,...")
        if len(set(values)) != len(values):
            raise ValueError(f"--grid {item!r}: a value is given twice")
        grid.append((key, values))
    return grid


# -- the plan: every run's description, checked before anything runs --------------------


@lru_cache(maxsize=1)
def code_hash() -> str:
    """A hash of the code that computes a run (the four packages' Python files): a result
    computed by other code, even of the same version, is never taken for this code's."""
    digest = hashlib.sha256()
    root = Path(__file__).resolve().parent.parent
    for package in ("topologies", "agent", "simworld"):
        for path in sorted((root / package).glob("*.py")):
            digest.update(path.name.encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def run_key(spec: RunSpec) -> str:
    """What identifies a run's result: the complete description, the flowswarm version and
    the code.

    A hash of ``spec.to_dict()`` as canonical JSON with the version and
    :func:`code_hash`, so a changed default, a changed ``--set``, a new version
    or changed code never reuses an old row.
    """
    text = json.dumps({"flowswarm": __version__, "code": code_hash(), "run": spec.to_dict()},
                      sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Run:
    """One run of a sweep: a seed of a grid cell, and its description."""

    index: int  #: position in the sweep: cells in grid order, seeds within a cell
    cell: int
    seed: int
    labels: tuple[tuple[str, str], ...]  #: (grid key, value as given) of the cell
    spec: RunSpec | None  #: ``None`` when the description cannot run (``error`` says why)
    key: str  #: :func:`run_key`, ``""`` without a spec
    error: str = ""


@dataclass(frozen=True)
class Plan:
    """A checked sweep: what it runs, in order."""

    scenario: str
    seeds: list[int]
    grid: list[tuple[str, list[str]]]
    sets: list[str]
    agents: int | None
    duration: float | None
    runs: list[Run]

    @property
    def grid_keys(self) -> list[str]:
        return [key for key, _ in self.grid]

    @property
    def cells(self) -> list[tuple[tuple[str, str], ...]]:
        return _cells(self.grid)

    def describe(self) -> dict[str, Any]:
        return {"scenario": self.scenario, "seeds": self.seeds,
                "grid": [[key, values] for key, values in self.grid], "set": self.sets,
                "agents": self.agents, "duration": self.duration, "runs": len(self.runs)}


def _cells(grid: list[tuple[str, list[str]]]) -> list[tuple[tuple[str, str], ...]]:
    """The grid's cells in order (the last key varies fastest): ``((key, value), ...)``."""
    keys = [key for key, _ in grid]
    return [tuple(zip(keys, texts, strict=True))
            for texts in itertools.product(*(values for _, values in grid))]


def _labels_text(labels: Sequence[tuple[str, str]]) -> str:
    return ", ".join(f"{key}={value}" for key, value in labels)


def _describe_error(error: BaseException) -> str:
    """One line: the error's class and message (and where, for a bug rather than a refusal)."""
    text = f"{type(error).__name__}: {error}".replace("\r", " ").replace("\n", " ")
    if not isinstance(error, ValueError | ArithmeticError) and error.__traceback__:
        frame = traceback.extract_tb(error.__traceback__)[-1]
        text += f" (at {Path(frame.filename).name}:{frame.lineno})"
    return text[:1000]


def _check_flow(spec: RunSpec, where: str) -> None:
    """The ``[flow]`` section's keys, which only the world's flow builder knows."""
    from simworld.truth import build_flow

    try:
        build_flow(spec)
    except ConfigError as error:
        raise ValueError(f"{where}: {error}") from None
    except ValueError:
        pass  # a well-formed flow the vehicles cannot fly in: the run records it


def _build(scenario: str, overrides: Sequence[str], where: str, **options: Any) \
        -> tuple[RunSpec | None, str]:
    """``(spec, "")``, or ``(None, reason)`` for a description that cannot run; raises a
    ``ValueError`` naming ``where`` for one the schema refuses."""
    try:
        return load_spec(scenario, overrides, **options), ""
    except UNRUNNABLE as error:
        return None, _describe_error(error)
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from None


def _check_reserved(grid: list[tuple[str, list[str]]], sets: Sequence[str],
                    agents: int | None, duration: float | None) -> None:
    set_keys = []
    for text in sets:
        section, key, _ = parse_override(text)
        set_keys.append(f"{section}.{key}")
    for key in [*set_keys, *(key for key, _ in grid)]:
        if key == "run.seed":
            raise ValueError("run.seed is what --seeds sweeps: give the seeds with --seeds")
        if key == "run.scenario":
            raise ValueError("run.scenario picks a preset, which --scenario does: run one "
                             "sweep per scenario")
    for key, _ in grid:
        if key in set_keys:
            raise ValueError(f"{key} is both a --set item and a --grid key: give it once")
        for option, value in (("agents", agents), ("duration", duration)):
            if key == f"run.{option}" and value is not None:
                raise ValueError(f"--grid {key} and --{option} both set {key}: drop one")


def plan_sweep(scenario: str, seeds: Sequence[int], grid: list[tuple[str, list[str]]],
               sets: Sequence[str] = (), agents: int | None = None,
               duration: float | None = None) -> Plan:
    """Every run of the sweep with its complete description, checked before anything runs.

    Raises
    ------
    ValueError
        A scenario, ``--set`` item, grid key or grid value the schema refuses (the
        message names it), a grid cell whose parts do not fit together, two runs with
        the same description, or no seeds.
    """
    seeds, sets = list(seeds), list(sets)
    if not seeds:
        raise ValueError("--seeds: no seeds")
    count = len(seeds) * math.prod(len(values) for _, values in grid)
    if count > MAX_RUNS:
        raise ValueError(f"the sweep has {count} runs, more than {MAX_RUNS}")
    _check_reserved(grid, sets, agents, duration)
    options = {"agents": agents, "duration": duration, "seed": seeds[0]}
    base, _ = _build(scenario, sets, "--scenario/--set", **options)
    if base is not None:
        _check_flow(base, "--scenario/--set")
    for key, values in grid:  # each value on its own first: the message names it
        for value in values:
            item = f"{key}={value}"
            spec, _ = _build(scenario, [*sets, item], f"--grid {item}", **options)
            if spec is not None:
                _check_flow(spec, f"--grid {item}")
    runs: list[Run] = []
    for number, labels in enumerate(_cells(grid)):
        overrides = [*sets, *(f"{key}={value}" for key, value in labels)]
        where = f"grid cell {_labels_text(labels)}" if labels else "--scenario/--set"
        for seed_number, seed in enumerate(seeds):
            spec, error = _build(scenario, overrides, where, agents=agents, duration=duration,
                                 seed=seed)
            if spec is not None and seed_number == 0:
                _check_flow(spec, where)
            runs.append(Run(len(runs), number, seed, labels, spec,
                            run_key(spec) if spec is not None else "", error))
    seen: dict[str, Run] = {}
    for run in runs:
        if run.key and run.key in seen:
            other = seen[run.key]
            raise ValueError(
                f"grid cells {_labels_text(other.labels) or 'all'} and "
                f"{_labels_text(run.labels) or 'all'} are the same run description (seed "
                f"{run.seed}): give each value once")
        seen[run.key] = run
    return Plan(str(scenario), seeds, [(key, list(values)) for key, values in grid], sets,
                agents, duration, runs)


# -- one run on a worker --------------------------------------------------------------------

_BLAS_SET = ("openblas_set_num_threads", "openblas_set_num_threads64_",
             "scipy_openblas_set_num_threads", "scipy_openblas_set_num_threads64_",
             "MKL_Set_Num_Threads")
_BLAS_GET = ("openblas_get_num_threads", "openblas_get_num_threads64_",
             "scipy_openblas_get_num_threads", "scipy_openblas_get_num_threads64_",
             "MKL_Get_Max_Threads")


def _blas_libraries() -> list[ctypes.CDLL]:
    """The BLAS libraries loaded in this process (OpenBLAS, MKL), from ``/proc/self/maps``."""
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return []
    paths = set()
    for line in maps.splitlines():
        fields = line.split(maxsplit=5)
        name = fields[5] if len(fields) == 6 else ""
        if ".so" in name and any(part in Path(name).name for part in ("openblas", "mkl_rt")):
            paths.add(name)
    libraries = []
    for path in sorted(paths):
        try:
            libraries.append(ctypes.CDLL(path))
        except OSError:
            continue
    return libraries


def _call_first(library: ctypes.CDLL, names: Sequence[str], *args: int) -> int | None:
    for name in names:
        function = getattr(library, name, None)
        if function is not None:
            return function(*args)
    return None


def blas_threads() -> int | None:
    """The most threads any loaded BLAS library would use (``None``: none found)."""
    counts = [_call_first(library, _BLAS_GET) for library in _blas_libraries()]
    counts = [count for count in counts if count is not None]
    if not counts:
        try:
            from threadpoolctl import threadpool_info
        except ImportError:
            return None
        counts = [info["num_threads"] for info in threadpool_info()
                  if info.get("user_api") == "blas"]
    return max(counts) if counts else None


def pin_blas_threads() -> int | None:
    """One BLAS/OpenMP thread in this process; returns :func:`blas_threads` after.

    The environment (:data:`BLAS_ENV`) covers libraries loaded later and child
    processes; the libraries already loaded (numpy's OpenBLAS, read its thread
    count when it loaded) are set through their own ``*_set_num_threads``
    (threadpoolctl where no library is found in ``/proc/self/maps``). The worker
    initializer of the local pool, and every run (for a Dask worker started by
    someone else), call it.
    """
    os.environ.update(BLAS_ENV)
    libraries = _blas_libraries()
    for library in libraries:
        _call_first(library, _BLAS_SET, 1)
    if not libraries:
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:
            return None
        threadpool_limits(1)
    return blas_threads()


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


def run_task(task: Mapping[str, Any]) -> dict[str, Any]:
    """One run on a worker: ``{"status", "error", "figures", "blas_threads", "worker"}``.

    ``task`` holds the complete description (``spec``: :meth:`RunSpec.to_dict`),
    the directory its relative paths start from (``base_dir``) and the sweep's
    flowswarm version (a worker of another version refuses, as an executor failure).
    Any exception of the run is caught and reported.
    """
    started = time.perf_counter()
    reply: dict[str, Any] = {"status": "failed", "error": "", "figures": {},
                             "blas_threads": pin_blas_threads(),
                             "worker": f"{socket.gethostname()}:{os.getpid()}"}
    if task["flowswarm"] != __version__:
        reply["error"] = (f"{EXECUTOR_FAILURE}the worker runs flowswarm {__version__}, the "
                          f"sweep {task['flowswarm']}: install the same version on every worker")
        return reply
    from simworld.engine import run

    try:
        base_dir = None if task["base_dir"] is None else Path(task["base_dir"])
        spec = RunSpec.from_dict(task["spec"], base_dir=base_dir)
        result = run(spec)
    except Exception as error:  # a failed run is a row, and the sweep goes on
        reply["error"] = _describe_error(error)
        reply["figures"] = {"wall_s": time.perf_counter() - started}
        return reply
    reply["status"], reply["figures"] = "ok", figures_of(result.summary)
    return reply


def _task(run: Run) -> dict[str, Any]:
    assert run.spec is not None
    base_dir = run.spec.base_dir
    return {"spec": run.spec.to_dict(), "flowswarm": __version__,
            "base_dir": None if base_dir is None else str(Path(base_dir).resolve())}


# -- executors -----------------------------------------------------------------------------


def _distributed():
    try:
        import distributed
    except ImportError:
        raise ValueError(
            "--executor dask needs dask.distributed, an optional extra: "
            "pip install -e '.[cluster]' (or pip install 'dask[distributed]')") from None
    return distributed


@contextmanager
def _shut_down_on_error(executor: Executor, cancel) -> Iterator[Executor]:
    try:
        yield executor
    except BaseException:
        cancel()
        raise
    executor.shutdown(wait=True)


@contextmanager
def open_executor(kind: str = "local", scheduler: str | None = None,
                  workers: int | None = None) -> Iterator[Executor]:
    """A ``concurrent.futures.Executor`` for the runs, shut down on leaving.

    ``local``: a process pool of ``workers`` (default: the CPU count) processes,
    each pinned to one BLAS thread. ``dask``: the cluster whose scheduler is at
    ``scheduler``, or without one a ``LocalCluster`` of ``workers`` (default 2)
    single-threaded worker processes on 127.0.0.1 (no dashboard), pinned alike.

    Raises
    ------
    ValueError
        dask.distributed is not installed, or no scheduler (with a worker) answered
        at ``scheduler`` within :data:`CONNECT_TIMEOUT` seconds.
    """
    if kind == "local":
        pool = ProcessPoolExecutor(max_workers=workers or os.cpu_count() or 1,
                                   initializer=pin_blas_threads)
        with _shut_down_on_error(pool, lambda: pool.shutdown(wait=True, cancel_futures=True)):
            yield pool
        return
    if kind != "dask":
        raise ValueError(f"--executor must be local or dask, got {kind!r}")
    distributed = _distributed()
    cluster = client = None
    try:
        if scheduler is None:
            try:
                cluster = distributed.LocalCluster(
                    n_workers=workers or 2, threads_per_worker=1, processes=True,
                    host="127.0.0.1", dashboard_address=None, env=dict(BLAS_ENV),
                    silence_logs=logging.ERROR)
            except Exception as error:
                raise ValueError(f"the local Dask cluster did not start: "
                                 f"{_describe_error(error)}") from None
        try:
            client = distributed.Client(cluster if cluster is not None else scheduler,
                                        timeout=CONNECT_TIMEOUT)
        except Exception as error:
            if cluster is not None:
                raise ValueError(f"cannot reach the local Dask cluster: "
                                 f"{_describe_error(error)}") from None
            raise ValueError(
                f"--scheduler {scheduler}: no Dask scheduler answered within "
                f"{CONNECT_TIMEOUT:g} s ({type(error).__name__}: {error}); start one with "
                "`dask scheduler`, or leave --scheduler out for a local cluster") from None
        try:
            client.wait_for_workers(1, timeout=CONNECT_TIMEOUT)
        except (TimeoutError, OSError):
            raise ValueError(f"the Dask scheduler at {scheduler} has no workers after "
                             f"{CONNECT_TIMEOUT:g} s: start some with `dask worker "
                             f"{scheduler}`") from None
        executor = client.get_executor(pure=False)
        with _shut_down_on_error(executor, lambda: executor.shutdown(wait=False)):
            yield executor
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()


# -- progress ------------------------------------------------------------------------------


def _duration_text(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    return f"{seconds // 60}m{seconds % 60:02d}s" if seconds >= 60 else f"{seconds}s"


class SweepProgress:
    """Runs done, failed and the time left, on stderr (the style of
    :class:`simworld.progress.ProgressLine`: redrawn in place on a terminal at most
    ``refresh`` times a second, otherwise a line every 10 %)."""

    def __init__(self, label: str, total: int, already: int = 0, skipped: int = 0,
                 stream: TextIO | None = None, refresh: float = 4.0) -> None:
        # already: rows there before any run (done before, or failed without running)
        self.label, self.total, self.already, self.skipped = label, total, already, skipped
        self.stream = stream if stream is not None else sys.stderr
        self.interactive = self.stream.isatty()
        self.interval = 1.0 / refresh
        self.started = time.perf_counter()
        self.last_draw, self.last_decile = 0.0, -1

    def __call__(self, computed: int, failed: int) -> None:
        now = time.perf_counter()
        done = self.already + computed
        fraction = done / self.total if self.total else 1.0
        decile, finished = int(fraction * 10), done >= self.total
        if self.interactive:
            if now - self.last_draw < self.interval and not finished:
                return
        elif decile == self.last_decile and not finished:
            return
        self.last_draw, self.last_decile = now, decile
        elapsed = now - self.started
        rate = computed / elapsed if elapsed > 0 else 0.0
        left = (self.total - done) / rate if rate > 0 else float("nan")
        skipped = f"  skipped {self.skipped}" if self.skipped else ""
        text = (f"{self.label} [{'#' * int(20 * fraction):<20}] {done}/{self.total} runs  "
                f"failed {failed}{skipped}  {rate:.2g} runs/s  eta {_duration_text(left)}")
        if self.interactive:
            self.stream.write("\r\x1b[2K" + text + ("\n" if finished else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()


# -- the files -----------------------------------------------------------------------------


def _cell_text(value: Any) -> str:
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
        writer.writerows({k: _cell_text(v) for k, v in row.items()} for row in rows)
    os.replace(temporary, path)


def _is_done(row: Mapping[str, str]) -> bool:
    """Whether a stored row stands: it ran to the end or failed by itself, in this version."""
    if not row.get("run_key") or row.get("flowswarm") != __version__:
        return False
    return row.get("status") == "ok" or (
        row.get("status") == "failed" and not row.get("error", "").startswith(EXECUTOR_FAILURE))


def _set_aside(directory: Path, rows: list[dict[str, str]]) -> None:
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
    done = {row["run_key"]: row for row in stored if _is_done(row) and row["run_key"] in keys}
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
            _set_aside(out, stale)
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
                futures = {pool.submit(run_task, _task(run)): run for run in todo}
                for future in as_completed(futures):
                    run = futures.pop(future)
                    try:
                        reply = future.result()
                    except Exception as error:  # the executor lost it: a rerun runs it
                        reply = {"status": "failed", "figures": {}, "blas_threads": None,
                                 "worker": None,
                                 "error": EXECUTOR_FAILURE + _describe_error(error)}
                    row = _labelled(run, {**reply["figures"], "status": reply["status"],
                                          "error": reply["error"]})
                    rows[run.index] = row
                    writer.writerow({k: _cell_text(v) for k, v in row.items()})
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
        _distributed()  # say that the extra is missing before anything is written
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
