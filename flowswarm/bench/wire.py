"""``flowswarm bench wire``: what each consensus method puts on the wire, and how exact it is.

For ``N`` = 6, 12, 24, 48 and the two presets' bases (fig2: l = 10, fig3: l = 100)
every method runs in the engine (``quick``: N = 6, 12 and a shorter run), and the
table gives rounds per step, edge messages and bytes per agent-step (the encoded
size of what the processes put, :mod:`agent.wire`), the median estimate gap over
the run's second half and the worst agent's path error over the centralized
filter's. docs/benchmarks.md gives the formula each figure follows.
"""

from __future__ import annotations

import json

import numpy as np

from agent.spec import load_spec
from flowswarm.bench.common import machine
from simworld import engine
from simworld.progress import CaseProgress

METHODS = ("pi", "ratio", "finite_time", "flooding")


def _gap(series: dict) -> float:
    """Median over the run's second half of ``max_k RMS(ahat_k - ahat_c) / RMS(ahat_c)``."""
    estimates, centralized = series["estimates"], series["estimate_centralized"]
    half = len(estimates) // 2
    gap = np.sqrt(np.mean(np.abs(estimates[half:] - centralized[half:, None]) ** 2, axis=2))
    scale = np.sqrt(np.mean(np.abs(centralized[half:]) ** 2, axis=1))
    return float(np.median(gap.max(axis=1) / scale))


def bench(repeat: int = 1, quick: bool = False) -> str:
    agents = (6, 12) if quick else (6, 12, 24, 48)
    duration = 5.0 if quick else 20.0
    cases = [(scenario, n, method) for scenario in ("fig2", "fig3") for n in agents
             for method in METHODS]
    progress = CaseProgress("bench wire", len(cases))
    rows = []
    for scenario, n, method in cases:
        progress(f"{scenario} N={n} {method}")
        try:
            spec = load_spec(scenario, [f"consensus.method={method}"], agents=n,
                             duration=duration)
        except ValueError as error:  # e.g. a finite-time schedule this graph cannot have
            rows.append({"scenario": scenario, "agents": n, "method": method,
                         "refused": str(error)[:120]})
            continue
        result = engine.run(spec)
        wire, ratios = result.summary["wire"], result.summary["ratios"]
        rows.append({
            "scenario": scenario, "basis": spec.basis.size, "agents": n, "method": method,
            "rounds": spec.rounds,
            "edge_messages_per_agent_step": round(wire["edge_messages"] / n / (spec.steps + 1),
                                                  2),
            "edge_bytes_per_agent_step": wire["edge_bytes_per_agent_step"],
            "median_gap": _gap(result.series),
            "worst_over_centralized": ratios["flow_rmse_path_worst"],
        })
    lines = [json.dumps({"machine": machine(), "duration_s": duration}),
             "| scenario | l | N | method | rounds/step | edge messages/agent-step | "
             "edge bytes/agent-step | median gap | worst/centralized (path) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for row in rows:
        if "refused" in row:
            lines.append(f"| {row['scenario']} | | {row['agents']} | {row['method']} | "
                         f"refused: {row['refused']} | | | | |")
            continue
        lines.append(
            f"| {row['scenario']} | {row['basis']} | {row['agents']} | {row['method']} | "
            f"{row['rounds']} | {row['edge_messages_per_agent_step']:g} | "
            f"{row['edge_bytes_per_agent_step']:,.0f} | {row['median_gap']:.2g} | "
            f"{row['worst_over_centralized']:.4f} |")
    return "\n".join(lines)
