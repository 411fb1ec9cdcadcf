"""``flowswarm bench faults``: loss and delay against formation and estimation, for the
note's PI consensus, the loss-robust ratio consensus and the finite-time consensus.

- Loss (0, 10, 30, 50 %): the in-process engine, whose in-memory messages draw
  the same per-link losses an agent process would (fig2, N = 12, 150 s). The
  issue asks that finite_time's estimate gap be no larger than ratio's on every
  one of these rows; a line checks it.
- 20 % loss, and 20 % loss with 50 ms delay: real processes over Zenoh in
  realtime (fig2 with 6 agents, 60 s of sim time at speed 1), since delay is
  wall time.
- Lockstep with 20 % loss (``--agents 6 --duration 20 --clock lockstep --set
  faults.loss=0.2 --set consensus.method=ratio``): what the faults cost in wall
  time against the same run without them, and its largest difference from
  ``flowswarm sim`` on the run's own ``run.toml`` (0 means bit for bit).

For every run: final centre spread (formation error, radius 1), worst agent's
coefficient RMSE over the centralized filter's, the estimate gap (largest
distance of an agent's estimate from the centralized one) and the time the
centre spread first stays below 5 % of the radius.

The output is a table, the checks, then the figures as JSON.
"""

from __future__ import annotations

import json
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from agent.spec import RunSpec, load_spec
from flowswarm.bench.common import machine, to_json
from simworld.engine import run
from simworld.launcher import run_demo
from simworld.processes import flowswarm_argv
from simworld.progress import CaseProgress

METHODS = ("pi", "ratio", "finite_time")
LOSSES = (0.0, 0.1, 0.3, 0.5)  # engine rows
PROCESS_FAULTS = ((0.2, 0.0), (0.2, 0.05))  # process rows: (loss, delay in s)
#: The lockstep row's run (besides --agents 6 --duration 20).
LOCKSTEP = ("runtime.clock=lockstep", "consensus.method=ratio")
LOCKSTEP_LOSS = 0.2
#: The series a lockstep run and ``flowswarm sim`` of its run file are compared on.
COMPARED = ("estimates", "positions", "headings", "commands", "estimate_centralized")


def converge_time(t: np.ndarray, spread: np.ndarray, radius: float = 1.0) -> float | None:
    """First time after which ``center_spread`` stays below 5 % of the radius."""
    above = np.flatnonzero(~(spread < 0.05 * radius))  # NaN counts as above
    if above.size == 0:
        return float(t[0])
    if above[-1] + 1 >= len(t):
        return None
    return float(t[above[-1] + 1])


def _row(label: str, method: str, summary: dict, series) -> dict:
    return {
        "case": label,
        "consensus": method,
        "center_spread": summary["final"]["center_spread"],
        "coef_ratio": summary["ratios"]["coef_rmse_worst"],
        "estimate_gap": summary["final"]["estimate_gap"],
        "converge_s": converge_time(np.asarray(series["t"]),
                                    np.asarray(series["center_spread"])),
    }


def _network(row: dict, summary: dict) -> dict:
    network = summary["network"]
    row.update(missing=network["missing"], late=network["late"],
               wall_s=round(float(summary["wall_time_s"]), 3))
    return row


def _demo(spec: RunSpec, out: Path) -> tuple[int, dict | None, dict | None]:
    status = run_demo(spec, out, progress=False, report=False)
    if status != 0:
        return status, None, None
    summary = json.loads((out / "summary.json").read_text())
    return 0, summary, dict(np.load(out / "timeseries.npz"))


def largest_difference(ours: dict, theirs: dict) -> float | None:
    """Largest absolute difference over :data:`COMPARED` (``None`` if the shapes differ)."""
    worst = 0.0
    for name in COMPARED:
        a, b = np.asarray(ours[name]), np.asarray(theirs[name])
        if a.shape != b.shape:
            return None
        if a.size:
            worst = max(worst, float(np.max(np.abs(a - b))))
    return worst


def _lockstep_row(duration: float, scratch: Path, announce) -> dict:
    base = load_spec("fig2", LOCKSTEP, agents=6, duration=duration)
    lossy = base.replace([f"faults.loss={LOCKSTEP_LOSS}"])
    label = f"processes (6, lockstep), loss {LOCKSTEP_LOSS:.0%}"
    announce(f"6 agent processes, lockstep, {duration:g} s, ratio, no faults")
    status, clean, _ = _demo(base, scratch / "lockstep-clean")
    if status != 0:
        return {"case": label, "consensus": "ratio", "failed": status}
    announce(f"6 agent processes, lockstep, {duration:g} s, ratio, loss {LOCKSTEP_LOSS:.0%}")
    out = scratch / "lockstep-loss"
    status, summary, series = _demo(lossy, out)
    if status != 0:
        return {"case": label, "consensus": "ratio", "failed": status}
    row = _network(_row(label, "ratio", summary, series), summary)
    row["fault_free_wall_s"] = round(float(clean["wall_time_s"]), 3)
    row["wall_ratio_vs_fault_free"] = round(
        float(summary["wall_time_s"]) / float(clean["wall_time_s"]), 3)
    row["injected_loss"] = summary["network"]["injected"].get("loss", 0)
    row["sent"] = summary["network"]["sent"]
    announce("flowswarm sim of the lossy run's run.toml")
    sim = scratch / "lockstep-sim"
    result = subprocess.run(
        flowswarm_argv("sim", "--scenario", str(out / "run.toml"), "--quiet", "--out", str(sim)),
        capture_output=True, text=True, timeout=600,
    )
    if result.returncode != 0:
        row["max_abs_difference_from_sim"] = None
        row["sim_failed"] = result.stderr.strip()[-500:]
        return row
    difference = largest_difference(series, dict(np.load(sim / "timeseries.npz")))
    row["max_abs_difference_from_sim"] = difference
    row["bit_for_bit"] = difference == 0.0
    row["compared"] = list(COMPARED)
    return row


def gap_check(rows: list[dict]) -> dict:
    """finite_time's estimate gap <= ratio's on every engine row (same loss)."""
    details, ok = [], True
    for loss in LOSSES:
        label = f"engine, loss {loss:.0%}"
        gaps = {row["consensus"]: row.get("estimate_gap") for row in rows
                if row["case"] == label}
        finite, ratio = gaps.get("finite_time"), gaps.get("ratio")
        holds = finite is not None and ratio is not None and finite <= ratio
        ok &= holds
        details.append({"loss": loss, "finite_time": finite, "ratio": ratio, "holds": holds})
    return {"finite_time_gap_at_most_ratio_on_every_engine_row": ok, "rows": details}


def bench_faults(quick: bool = False) -> dict:
    duration = 20.0 if quick else 150.0
    realtime = 3.0 if quick else 60.0
    lockstep = 2.0 if quick else 20.0
    rows: list[dict] = []
    cases = len(LOSSES) * len(METHODS) + len(PROCESS_FAULTS) * len(METHODS) + 3
    announce = CaseProgress("bench faults", cases)
    for loss in LOSSES:
        for method in METHODS:
            announce(f"engine, {duration:g} s, loss {loss:.0%}, {method}")
            spec = load_spec("fig2", [f"consensus.method={method}", f"faults.loss={loss}"],
                             duration=duration)
            result = run(spec)
            rows.append(_row(f"engine, loss {loss:.0%}", method, result.summary, result.series))
    with tempfile.TemporaryDirectory(prefix="flowswarm-faults-") as scratch:
        for loss, delay in PROCESS_FAULTS:
            label = f"processes (6, realtime), loss {loss:.0%}" + (
                f" + delay {delay * 1e3:.0f} ms" if delay else "")
            for method in METHODS:
                announce(f"6 agent processes, realtime, {realtime:g} s, loss {loss:.0%}, "
                         f"delay {delay * 1e3:.0f} ms, {method}")
                spec = load_spec("fig2", [
                    f"consensus.method={method}", f"faults.loss={loss}",
                    f"faults.delay={delay}", "runtime.clock=realtime",
                ], agents=6, duration=realtime)
                status, summary, series = _demo(spec, Path(scratch) / f"{method}-{delay}")
                if status != 0:
                    rows.append({"case": label, "consensus": method, "failed": status})
                    continue
                rows.append(_network(_row(label, method, summary, series), summary))
        rows.append(_lockstep_row(lockstep, Path(scratch), announce))
    return {
        "machine": machine(), "quick": quick,
        "durations_s": {"engine": duration, "realtime": realtime, "lockstep": lockstep},
        "rows": rows, "checks": gap_check(rows),
    }


def _fmt(value, digits: int = 3) -> str:
    if value is None:
        return "-"
    return f"{value:.{digits}g}" if isinstance(value, float) else str(value)


def markdown(rows: list[dict]) -> str:
    """The rows as a Markdown table."""
    lines = [
        "| case | consensus | centre spread | coef RMSE / centralized | estimate gap | "
        "converged after (s) | missing | late |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        if "failed" in row:
            lines.append(f"| {row['case']} | {row['consensus']} | failed ({row['failed']}) "
                         "| | | | | |")
            continue
        converged = "never" if row["converge_s"] is None else _fmt(row["converge_s"], 4)
        lines.append(
            f"| {row['case']} | {row['consensus']} | {_fmt(row['center_spread'])} | "
            f"{_fmt(row['coef_ratio'])} | {_fmt(row['estimate_gap'])} | {converged} | "
            f"{_fmt(row.get('missing'))} | {_fmt(row.get('late'))} |"
        )
    return "\n".join(lines)


def check_lines(report: dict) -> list[str]:
    """The checks in words: the gap rule, and the lockstep row against its baselines."""
    check = report["checks"]
    parts = [f"loss {d['loss']:.0%}: {_fmt(d['finite_time'])} vs {_fmt(d['ratio'])}"
             for d in check["rows"]]
    verdict = "yes" if check["finite_time_gap_at_most_ratio_on_every_engine_row"] else "NO"
    lines = [f"finite_time estimate gap <= ratio's on every engine row: {verdict} "
             f"({'; '.join(parts)})"]
    lockstep = report["rows"][-1]
    if "failed" in lockstep:
        lines.append(f"lockstep row: failed with status {lockstep['failed']}")
    else:
        difference = lockstep.get("max_abs_difference_from_sim")
        same = "sim failed" if difference is None else (
            "bit for bit" if difference == 0.0 else f"differs by up to {difference:.3g}")
        ratio = lockstep["wall_ratio_vs_fault_free"]
        lines.append(
            f"lockstep row: {lockstep['wall_s']:g} s with {LOCKSTEP_LOSS:.0%} loss vs "
            f"{lockstep['fault_free_wall_s']:g} s without (x{ratio:g}); against flowswarm "
            f"sim of its run.toml: {same}")
    return lines


def bench(repeat: int = 3, quick: bool = False) -> str:
    """``flowswarm bench faults``: the table and the checks, then the report as JSON (one
    run per case, so ``repeat`` is not used)."""
    report = bench_faults(quick=quick)
    return "\n".join([markdown(report["rows"]), "", *check_lines(report), "",
                      to_json(report)])
