"""``flowswarm bench faults``: loss and delay against formation and estimation, for the
note's PI consensus and the loss-robust ratio consensus.

- Loss (0, 10, 30, 50 %): the in-process engine, whose in-memory messages draw
  the same per-link losses an agent process would (fig2, N = 12, 150 s).
- Delay (0 and 50 ms, with 20 % loss): real processes over Zenoh in realtime
  (fig2 with 6 agents, 60 s of sim time at speed 1), since delay is wall time.

For every run: final centre spread (formation error, radius 1), worst agent's
coefficient RMSE over the centralized filter's, and the time the centre
spread first stays below 5 % of the radius.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
from agent.runconfig import load
from simworld.demo import run_demo
from simworld.scenario import build_scenario

from simworld.engine import run
from simworld.progress import CaseProgress

METHODS = ("pi", "ratio")
LOSSES = (0.0, 0.1, 0.3, 0.5)  # engine rows
DELAYS = (0.0, 0.05)  # process rows, with 20 % loss


def converge_time(t: np.ndarray, spread: np.ndarray, radius: float = 1.0) -> float | None:
    """First time after which ``center_spread`` stays below 5 % of the radius."""
    above = np.flatnonzero(spread >= 0.05 * radius)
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
        "converge_s": converge_time(np.asarray(series["t"]), np.asarray(series["center_spread"])),
    }


def bench_faults(quick: bool = False) -> dict:
    rows = []
    duration = 20.0 if quick else 150.0
    announce = CaseProgress("bench faults", (len(LOSSES) + len(DELAYS)) * len(METHODS))
    for loss in LOSSES:
        for method in METHODS:
            announce(f"engine, loss {loss:.0%}, {method}")
            config = load("fig2", [f"consensus.method={method}", f"faults.loss={loss}"],
                          duration=duration)
            result = run(build_scenario(config))
            rows.append(_row(f"engine, loss {loss:.0%}", method, result.summary, result.series))
    realtime = 10.0 if quick else 60.0
    with tempfile.TemporaryDirectory(prefix="flowswarm-faults-") as scratch:
        for delay in DELAYS:
            for method in METHODS:
                announce(f"6 agent processes, loss 20 %, delay {delay * 1e3:.0f} ms, {method}")
                config = load("fig2", [
                    f"consensus.method={method}", "faults.loss=0.2", f"faults.delay={delay}",
                    "runtime.clock=realtime",
                ], agents=6, duration=realtime)
                out = Path(scratch) / f"{method}-{delay}"
                status = run_demo(config, out, progress=False, report=False)
                if status != 0:
                    rows.append({"case": f"processes, loss 20%, delay {delay * 1e3:.0f} ms",
                                 "consensus": method, "failed": status})
                    continue
                summary = json.loads((out / "summary.json").read_text())
                series = np.load(out / "timeseries.npz")
                row = _row(f"processes (6, realtime), loss 20%, delay {delay * 1e3:.0f} ms",
                           method, summary, series)
                row["missing"] = summary["network"]["missing"]
                row["late"] = summary["network"]["late"]
                rows.append(row)
    return {"rows": rows, "table": markdown(rows)}


def markdown(rows: list[dict]) -> str:
    def fmt(value, digits=3) -> str:
        if value is None:
            return "never"
        return f"{value:.{digits}g}" if isinstance(value, float) else str(value)

    lines = [
        "| case | consensus | centre spread | coef RMSE / centralized | estimate gap | "
        "converged after (s) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        if "failed" in row:
            lines.append(f"| {row['case']} | {row['consensus']} | failed ({row['failed']}) "
                         "| | | |")
            continue
        lines.append(
            f"| {row['case']} | {row['consensus']} | {fmt(row['center_spread'])} | "
            f"{fmt(row['coef_ratio'])} | {fmt(row['estimate_gap'])} | "
            f"{fmt(row['converge_s'], 4)} |"
        )
    return "\n".join(lines)
