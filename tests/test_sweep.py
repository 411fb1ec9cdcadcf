"""``flowswarm sweep``: seeds x grid cells on a process pool or a Dask cluster.

The rows equal ``flowswarm sim`` figure by figure, and the same on every executor
(BLAS pinned to one thread in every worker); a second call skips what is done; a
changed description never reuses a row; bad grids are refused before any run; a
run that fails is a row; an unreachable scheduler is an error within 30 s; the
report draws the main figures per cell.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agent import __version__
from flowswarm.cli import main
from flowswarm.sweep import (
    EXECUTOR_FAILURE,
    figures_of,
    parse_grid,
    parse_seeds,
    result_columns,
    split_values,
)
from tests.helpers import environment, finish, flowswarm, free_port, kill_tree

SHORT = ["--agents", "4", "--duration", "2"]
METHODS = ["--grid", "consensus.method=pi,ratio"]
#: Columns that differ between two computations of the same run.
TIMING = ("wall_s",)


def _sweep(out: Path, *args: str, timeout: float = 120.0, quiet: bool = True) \
        -> tuple[int, str, str, float]:
    """``flowswarm sweep`` as its own process, bounded: (status, stdout, stderr, seconds)."""
    argv = flowswarm("sweep", "--scenario", "fig2", *SHORT, "--out", str(out), *args,
                     *(["--quiet"] if quiet else []))
    started = time.monotonic()
    process = subprocess.Popen(argv, env=environment(), stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, start_new_session=True)
    stdout, stderr = finish(process, timeout, "flowswarm sweep")
    return process.returncode, stdout, stderr, time.monotonic() - started


def _rows(directory: Path, name: str = "results.csv") -> list[dict[str, str]]:
    with (directory / name).open(newline="") as handle:
        return list(csv.DictReader(handle))


def _figures(rows: list[dict[str, str]]) -> dict[tuple[str, str], dict[str, str]]:
    """Rows by (seed, method), timings left out."""
    return {(row["seed"], row["consensus.method"]): {k: v for k, v in row.items()
                                                     if k not in TIMING} for row in rows}


def _sweep_json(directory: Path) -> dict:
    return json.loads((directory / "sweep.json").read_text())


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory) -> tuple[Path, str, str]:
    """2 methods x 4 seeds on the local pool of 2 workers, with the progress shown."""
    out = tmp_path_factory.mktemp("sweep") / "local"
    status, stdout, stderr, _ = _sweep(out, "--seeds", "0-3", *METHODS, "--workers", "2",
                                       quiet=False)
    assert status == 0, stderr
    return out, stdout, stderr


# -- parsing and refusals (no runs) ----------------------------------------------------------


def test_seeds_take_lists_ranges_and_mixes():
    assert parse_seeds("0,1,2") == [0, 1, 2]
    assert parse_seeds("0-99") == list(range(100))
    assert parse_seeds("0-3,7") == [0, 1, 2, 3, 7]
    assert parse_seeds(" 5 ") == [5]


@pytest.mark.parametrize(("text", "reason"), [
    ("", "not a seed"), ("1,,2", "not a seed"), ("-1", "not a seed"), ("a", "not a seed"),
    ("1.5", "not a seed"), ("5-2", "backwards"), ("0-3,2", "given twice"), ("0-", "not a seed"),
])
def test_bad_seeds_are_refused(text, reason):
    with pytest.raises(ValueError, match=reason):
        parse_seeds(text)


def test_grid_values_split_outside_brackets_and_quotes():
    assert split_values("pi, ratio") == ["pi", "ratio"]
    assert split_values("[0.01, 0.02],0.5") == ["[0.01, 0.02]", "0.5"]
    assert split_values('"a,b",c') == ['"a,b"', "c"]
    assert parse_grid(["consensus.k_p=1,5", "world.sigma=0.01,[0.01,0.02,0.01,0.02]"]) == [
        ("consensus.k_p", ["1", "5"]), ("world.sigma", ["0.01", "[0.01,0.02,0.01,0.02]"])]
    for bad, reason in (("consensus.k_p", "expects"), ("k_p=1,2", "expects"),
                        ("consensus.k_p=1,,2", "empty value"), ("consensus.k_p=1,1", "twice")):
        with pytest.raises(ValueError, match=reason):
            parse_grid([bad])
    with pytest.raises(ValueError, match="given twice"):
        parse_grid(["consensus.k_p=1", "consensus.k_p=2"])


@pytest.mark.parametrize(("args", "named"), [
    (["--grid", "consensus.bogus=1,2"], "consensus.bogus"),
    (["--grid", "bogus.k_p=1,2"], "bogus"),
    (["--grid", "consensus.k_p=5,fast"], "consensus.k_p must be a number, got 'fast'"),
    (["--grid", "consensus.method=pi,gossip"], "consensus.method must be one of"),
    (["--grid", "basis.mbar=2,0"], "--grid basis.mbar=0"),
    (["--grid", "flow.speed=0.3,0.5"],
     "flow.speed=0.3: flow kind 'basis' does not take key(s) ['speed']"),
    (["--grid", "consensus.method=pi,finite_time", "--set", "consensus.rounds=20"],
     "consensus.method=finite_time"),
    (["--grid", "consensus.k_p=5,5.0"], "same run description"),
    (["--grid", "run.seed=1,2"], "--seeds"),
    (["--grid", "consensus.method=pi,ratio", "--set", "consensus.method=pi"], "both"),
    (["--set", "consensus.k_p=-1"], "consensus.k_p must be >= 0"),
    (["--seeds", "3-1"], "backwards"),
    (["--workers", "0"], "--workers must be >= 1"),
    (["--executor", "local", "--scheduler", "tcp://127.0.0.1:1"], "--executor dask"),
])
def test_a_bad_sweep_is_refused_before_any_run(tmp_path, capsys, args, named):
    out = tmp_path / "sweep"
    argv = ["sweep", "--scenario", "fig2", *SHORT, "--out", str(out), "--quiet", *args]
    if "--seeds" not in args:
        argv += ["--seeds", "0-1"]
    started = time.monotonic()
    assert main(argv) == 2
    error = capsys.readouterr().err
    assert named in error and error.startswith("flowswarm sweep: error:"), error
    assert error.count("\n") == 1
    assert not out.exists()  # nothing ran, nothing was written
    assert time.monotonic() - started < 10


def test_a_missing_dask_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed fails
    out = tmp_path / "sweep"
    assert main(["sweep", "--scenario", "fig2", "--seeds", "0", *SHORT, "--out", str(out),
                 "--executor", "dask"]) == 2
    assert "pip install -e '.[cluster]'" in capsys.readouterr().err
    assert not out.exists()


def test_a_per_agent_figure_gives_worst_and_median_and_undefined_stays_empty():
    summary = {"final": {"coef_rmse": [0.3, 0.1, 0.2, 0.4], "flow_rmse": [0.1, None],
                         "center_spread": 0.5, "estimate_gap": None},
               "ratios": {"coef_rmse_worst": 2.0}, "consensus_rounds": 10, "wall_time_s": 1.5,
               "messages_per_step": 480, "edge_messages_per_step": 240.0}
    row = figures_of(summary)
    assert row["coef_rmse_worst"] == 0.4 and row["coef_rmse_median"] == 0.25
    assert row["flow_rmse_worst"] is None and row["flow_rmse_median"] is None
    assert row["center_spread"] == 0.5 and row["estimate_gap"] is None
    assert row["ratio_coef_rmse_worst"] == 2.0
    assert row["consensus_rounds"] == 10 and row["wall_s"] == 1.5
    assert row["messages_per_step"] == 480 and row["edge_messages_per_step"] == 240
    assert set(row) <= set(result_columns([]))
    # a summary without the delivered count (a process run) leaves the column empty
    del summary["edge_messages_per_step"]
    assert figures_of(summary)["edge_messages_per_step"] is None


@pytest.mark.processes
def test_blas_is_pinned_to_one_thread_in_a_fresh_process():
    env = {k: v for k, v in environment().items()
           if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    code = ("import numpy, os; from flowswarm.sweep import blas_threads, pin_blas_threads; "
            "before = blas_threads(); after = pin_blas_threads(); "
            "print(before, after, os.environ['OPENBLAS_NUM_THREADS'])")
    shown = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                           text=True, timeout=60, check=True).stdout.split()
    before, after, variable = shown
    assert after == "1" and variable == "1"
    if (os.cpu_count() or 1) > 1 and before != "None":
        assert int(before) > 1  # the pinning changed something here


# -- the local pool --------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.processes
def test_a_local_sweep_has_a_row_per_run_equal_to_flowswarm_sim(local_sweep, tmp_path):
    out, stdout, stderr = local_sweep
    rows = _rows(out)
    assert len(rows) == 8
    assert list(rows[0]) == result_columns(["consensus.method"])
    assert {(r["seed"], r["consensus.method"]) for r in rows} == {
        (str(s), m) for s in range(4) for m in ("pi", "ratio")}
    assert {r["status"] for r in rows} == {"ok"} and {r["flowswarm"] for r in rows} == {__version__}
    # every worker ran with one BLAS thread
    described = _sweep_json(out)
    assert described["blas_threads"] == [1] and described["ran"] == 8
    # the progress display and the table
    assert "8/8 runs" in stderr and "failed 0" in stderr and "eta" in stderr
    assert "coef ratio worst/central" in stdout and "4/4" in stdout
    assert "rounds/step" in stdout and "msgs/step" in stdout
    cells = _rows(out, "summary.csv")
    # fault-free, every message the method sends (p rounds x the edges) arrives
    sent = {r["messages_per_step"] for r in rows}
    assert len(sent) == 1 and int(sent.pop()) % 10 == 0
    assert {(float(c["consensus_rounds_median"]), float(c["edge_messages_per_step_median"]))
            for c in cells} == {(10.0, float(rows[0]["messages_per_step"]))}
    assert [c["consensus.method"] for c in cells] == ["pi", "ratio"]
    assert {c["ok"] for c in cells} == {"4"} and {c["estimate_gap_count"] for c in cells} == {"4"}

    # seed 2 with ratio consensus is flowswarm sim --seed 2 --set consensus.method=ratio
    assert main(["sim", "--scenario", "fig2", *SHORT, "--seed", "2", "--set",
                 "consensus.method=ratio", "--out", str(tmp_path / "sim"), "--quiet"]) == 0
    summary = json.loads((tmp_path / "sim" / "summary.json").read_text())
    row = next(r for r in rows if r["seed"] == "2" and r["consensus.method"] == "ratio")
    compared = 0
    for name, value in summary["final"].items():
        if isinstance(value, list):
            assert float(row[f"{name}_worst"]) == max(value), name
            assert float(row[f"{name}_median"]) == statistics.median(value), name
        else:
            assert (row[name] == "" if value is None else float(row[name]) == value), name
        compared += 1
    for name, value in summary["ratios"].items():
        assert float(row[f"ratio_{name}"]) == value, name
    assert int(row["consensus_rounds"]) == summary["consensus_rounds"]
    assert float(row["edge_messages_per_step"]) == summary["edge_messages_per_step"]
    assert compared == len(summary["final"]) >= 14


@pytest.mark.slow
@pytest.mark.processes
def test_a_second_call_skips_every_done_run(local_sweep, tmp_path):
    out = tmp_path / "again"
    shutil.copytree(local_sweep[0], out)
    before = (out / "results.csv").read_text()
    status, stdout, _, seconds = _sweep(out, "--seeds", "0-3", *METHODS, "--workers", "2")
    assert status == 0
    assert "0 run now, 8 done before, 0 failed" in stdout
    assert seconds < 10
    assert (out / "results.csv").read_text() == before  # no new rows, nothing recomputed
    described = _sweep_json(out)
    assert described["ran"] == 0 and described["skipped"] == 8
    # more seeds: only the new ones run
    status, stdout, _, _ = _sweep(out, "--seeds", "0-4", *METHODS, "--workers", "2")
    assert status == 0 and "2 run now, 8 done before" in stdout
    assert len(_rows(out)) == 10


@pytest.mark.slow
@pytest.mark.processes
def test_a_changed_description_does_not_reuse_old_rows(local_sweep, tmp_path):
    out = tmp_path / "changed"
    shutil.copytree(local_sweep[0], out)
    old = _rows(out)
    status, stdout, stderr, _ = _sweep(out, "--seeds", "0-3", *METHODS, "--workers", "2",
                                       "--set", "consensus.rounds=12")
    assert status == 0, stderr
    assert "8 run now, 0 done before" in stdout
    new = _rows(out)
    assert len(new) == 8 and {r["consensus_rounds"] for r in new} == {"12"}
    assert not {r["run_key"] for r in new} & {r["run_key"] for r in old}
    # the old rows are kept aside, not mixed in
    assert {r["run_key"] for r in _rows(out, "results.stale.csv")} == {
        r["run_key"] for r in old}
    assert "results.stale.csv" in stderr


@pytest.mark.slow
@pytest.mark.processes
def test_a_failed_run_is_a_row_and_the_sweep_goes_on(tmp_path):
    out = tmp_path / "failing"
    # max_speed 1.5: a valid description whose flow the run refuses (|f| >= 1);
    # k_p 5000: PI gains the stability check refuses when the description is built
    grid = ["--grid", "consensus.k_p=5,5000", "--grid", "flow.max_speed=0.5,1.5"]
    status, stdout, stderr, _ = _sweep(out, "--seeds", "0-1", *grid, "--workers", "2")
    assert status == 1 and "6 of 8 runs failed" in stderr
    rows = _rows(out)
    assert len(rows) == 8
    by_cell = {}
    for row in rows:
        by_cell.setdefault((row["consensus.k_p"], row["flow.max_speed"]), []).append(row)
    assert {r["status"] for r in by_cell[("5", "0.5")]} == {"ok"}
    assert all(r["status"] == "failed" and r["error"].startswith("FlowTooStrongError")
               for r in by_cell[("5", "1.5")])
    assert all(r["status"] == "failed" and r["error"].startswith("UnstableConsensusError")
               and r["run_key"] == "" for cell in (("5000", "0.5"), ("5000", "1.5"))
               for r in by_cell[cell])
    assert "4 run now" in stdout  # the unstable cells never reach a worker
    # a failure of the run itself is done: a rerun does not repeat it ...
    status, stdout, _, _ = _sweep(out, "--seeds", "0-1", *grid, "--workers", "2")
    assert status == 1 and "0 run now, 4 done before, 6 failed" in stdout
    # ... but a run the executor lost runs again
    rows = _rows(out)
    lost = next(r for r in rows if r["status"] == "ok")
    lost.update(status="failed", error=EXECUTOR_FAILURE + "KilledWorker: worker died")
    with (out / "results.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    status, stdout, _, _ = _sweep(out, "--seeds", "0-1", *grid, "--workers", "2")
    assert "1 run now, 3 done before, 6 failed" in stdout
    assert next(r for r in _rows(out) if r["run_key"] == lost["run_key"])["status"] == "ok"


# -- Dask ----------------------------------------------------------------------------------


def _stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(15)
        except subprocess.TimeoutExpired:
            kill_tree(process)


@pytest.mark.slow
@pytest.mark.processes
def test_a_dask_cluster_gives_the_rows_of_the_local_pool(local_sweep, tmp_path):
    """A `dask scheduler` and a `dask worker` of two single-threaded worker processes,
    on 127.0.0.1, as separate processes: the sweep at --scheduler equals the local one."""
    distributed = pytest.importorskip("distributed")
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    logs = tmp_path / "logs"
    logs.mkdir()
    env = environment()
    common = dict(env=env, stderr=subprocess.STDOUT, start_new_session=True)
    scheduler = subprocess.Popen(
        [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
         "--port", str(port), "--no-dashboard"],
        stdout=(logs / "scheduler.log").open("w"), **common)
    workers = None
    try:
        workers = subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nworkers", "2",
             "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard"],
            stdout=(logs / "workers.log").open("w"), **common)
        with distributed.Client(address, timeout=30) as client:
            client.wait_for_workers(2, timeout=60)
        out = tmp_path / "dask"
        status, stdout, stderr, seconds = _sweep(out, "--seeds", "0-3", *METHODS,
                                                 "--scheduler", address)
        assert status == 0, stderr
    finally:
        if workers is not None:
            _stop(workers)
        _stop(scheduler)
    assert _figures(_rows(out)) == _figures(_rows(local_sweep[0]))
    described = _sweep_json(out)
    assert described["blas_threads"] == [1]
    assert described["worker_processes"] == 2
    assert described["executor"] == {"kind": "dask", "scheduler": address, "workers": None}


@pytest.mark.slow
@pytest.mark.processes
def test_a_local_dask_cluster_gives_the_rows_of_the_local_pool(local_sweep, tmp_path):
    pytest.importorskip("distributed")
    out = tmp_path / "dask-local"
    status, _, stderr, seconds = _sweep(out, "--seeds", "0-3", *METHODS, "--executor", "dask",
                                        "--workers", "2")
    assert status == 0, stderr
    assert _figures(_rows(out)) == _figures(_rows(local_sweep[0]))
    assert _sweep_json(out)["blas_threads"] == [1]


@pytest.mark.slow
@pytest.mark.processes
def test_an_unreachable_scheduler_is_a_clear_error_within_30_s(tmp_path):
    pytest.importorskip("distributed")
    address = f"tcp://127.0.0.1:{free_port()}"  # nothing listens there
    out = tmp_path / "unreachable"
    status, _, stderr, seconds = _sweep(out, "--seeds", "0-1", "--scheduler", address,
                                        timeout=60)
    assert status == 2
    assert seconds < 30
    assert f"--scheduler {address}: no Dask scheduler answered" in stderr
    assert not out.exists()


# -- the report ------------------------------------------------------------------------------


def _synthetic_sweep(directory: Path) -> None:
    """A sweep directory as flowswarm sweep writes it, with made-up figures."""
    import random

    directory.mkdir()
    random.seed(1)
    rows = []
    for method in ("pi", "ratio", "finite_time"):
        for seed in range(6):
            failed = method == "finite_time" and seed == 5
            rows.append({
                "seed": seed, "consensus.method": method,
                "status": "failed" if failed else "ok",
                "error": "FlowTooStrongError: made up" if failed else "",
                **({} if failed else {
                    "ratio_coef_rmse_worst": 1 + random.random() / 10,
                    "estimate_gap": random.random() / 5, "center_spread": random.random(),
                    "flow_rmse_path_worst": 0.02 + random.random() / 50}),
            })
    with (directory / "results.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=result_columns(["consensus.method"]))
        writer.writeheader()
        writer.writerows(rows)
    (directory / "sweep.json").write_text(json.dumps(
        {"scenario": "fig2", "grid": [["consensus.method", ["pi", "ratio", "finite_time"]]]}))


def test_the_sweep_report_writes_a_png_per_main_figure(tmp_path):
    pytest.importorskip("matplotlib")
    from viz.sweep_report import SweepData, make_sweep_report, report_directory

    sweep = tmp_path / "sweep"
    _synthetic_sweep(sweep)
    data = SweepData(sweep)
    assert [cell for cell, _ in data.cells] == [("pi",), ("ratio",), ("finite_time",)]
    assert data.failed() == [0, 0, 1]
    written = make_sweep_report(sweep, tmp_path / "figures")
    assert [p.name for p in written] == ["sweep_coef_ratio.png", "sweep_estimate_gap.png",
                                         "sweep_path_flow_error.png", "sweep_centre_spread.png"]
    for path in written:
        data = path.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, path
    # what flowswarm report DIR runs: the sweep report for a sweep directory
    assert [p.name for p in report_directory(sweep)] == [p.name for p in written]
    with pytest.raises(ValueError, match="--focus-agent"):
        report_directory(sweep, focus_agent=2)
    # a figure no run defines is left out
    rows = _rows(sweep)
    for row in rows:
        row["ratio_coef_rmse_worst"] = row["estimate_gap"] = ""
    with (sweep / "results.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    assert [p.name for p in make_sweep_report(sweep, tmp_path / "fewer")] == [
        "sweep_path_flow_error.png", "sweep_centre_spread.png"]


def test_the_sweep_report_refuses_a_directory_without_results(tmp_path):
    pytest.importorskip("matplotlib")
    from viz.sweep_report import make_sweep_report

    with pytest.raises(ValueError, match="not a sweep directory"):
        make_sweep_report(tmp_path)


def test_the_code_hash_covers_the_code_that_computes_a_run():
    """It hashes every Python file of topologies, agent and simworld (the package moved
    one level down once, and a hash of nothing would let a stale result resume)."""
    import hashlib

    from flowswarm.sweep import code_hash
    from tests.helpers import REPO

    digest = hashlib.sha256()
    for package in ("topologies", "agent", "simworld"):
        for path in sorted((REPO / package).glob("*.py")):
            digest.update(path.name.encode())
            digest.update(path.read_bytes())
    assert code_hash() == digest.hexdigest()[:16]
