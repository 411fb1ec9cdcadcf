"""``flowswarm bench realtime``: how fast the realtime swarm runs here, and why not faster.

For each ``--speed`` and consensus method it runs the 12-agent fig2 demo in
realtime (150 s of sim time) and reports what the fig2 issue asks of the
engine — centre spread < 5 % of the radius, worst agent / centralized
coefficient RMSE <= 1.2 — with what the agents had to leave out to keep time:
steps skipped (their fixes folded into the next step), consensus rounds cut,
neighbour values missing.

Next to it, the CPU budget: the edge messages that ``p`` full rounds need per
second at that speed, times the CPU that Zenoh costs per message on this
machine (:func:`simworld.bench_runtime.message_cost`), against the cores there are.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from agent.plan import plan_swarm
from agent.runconfig import load
from simworld.bench_runtime import message_cost
from simworld.demo import run_demo

from simworld.progress import CaseProgress

#: The fig2 issue's bounds on the final state.
SPREAD_BOUND = 0.05
RATIO_BOUND = 1.2


def _case(agents: int, duration: float, speed: float, method: str, out: Path) -> dict:
    config = load("fig2", [
        'runtime.clock="realtime"', f"runtime.speed={speed}", f'consensus.method="{method}"',
    ], agents=agents, duration=duration)
    if run_demo(config, out, progress=False, report=False) != 0:
        raise RuntimeError(f"the realtime run at speed {speed} ({method}) failed; see {out}")
    summary = json.loads((out / "summary.json").read_text())
    network = summary["network"]
    steps = config.steps + 1
    agent_steps = agents * steps - network["skipped_steps"]
    spread = summary["final"]["center_spread"]
    ratio = summary["ratios"]["coef_rmse_worst"]
    return {
        "speed": speed,
        "consensus": method,
        "wall_s": round(summary["wall_time_s"], 1),
        "world_steps_per_s": round(steps / summary["wall_time_s"], 1),
        "center_spread": round(spread, 4),
        "coef_rmse_ratio_worst": round(ratio, 3),
        "estimate_gap": summary["final"].get("estimate_gap"),
        "meets_fig2_bounds": bool(spread < SPREAD_BOUND and ratio <= RATIO_BOUND),
        "skipped_step_fraction": network["skipped_step_fraction"],
        "rounds_done_per_step": network["rounds_done_per_step"],
        "missing_per_agent_step": round(network["missing"] / max(1, agent_steps), 2),
        "late": network["late"],
    }


def bench_realtime(
    quick: bool = False,
    speeds: tuple[float, ...] = (1.0, 2.0, 3.0, 5.0, 10.0),
    methods: tuple[str, ...] = ("pi", "ratio"),
) -> dict:
    """The figures described in the module docstring, as a dict."""
    agents, duration = (6, 5.0) if quick else (12, 150.0)
    if quick:
        speeds, methods = (5.0,), ("ratio",)
    config = load("fig2", agents=agents)
    plan = plan_swarm(config)
    edges = sum(len(out) for out in plan.graph.out_neighbours)
    cost = message_cost(count=2000 if quick else 8000)
    cores = len(os.sched_getaffinity(0))
    report: dict = {
        "scenario": "fig2", "agents": agents, "duration": duration, "cores": cores,
        "bounds": {"center_spread": SPREAD_BOUND, "coef_rmse_ratio_worst": RATIO_BOUND},
        "zenoh_message_cost": cost, "cases": [],
    }
    announce = CaseProgress("bench realtime", len(speeds) * len(methods))
    with tempfile.TemporaryDirectory(prefix="flowswarm-bench-") as scratch:
        for speed in speeds:
            needed = edges * plan.params.rounds * config["runtime"]["rate"] * speed
            for method in methods:
                announce(f"{agents} agents, {duration:g} s at speed {speed:g}, {method}")
                case = _case(agents, duration, speed, method,
                             Path(scratch) / f"{speed}-{method}")
                case["edge_messages_per_s_for_all_rounds"] = round(needed)
                case["zenoh_cpu_s_per_s_for_all_rounds"] = round(
                    needed * cost["cpu_us_per_message"] * 1e-6, 2)
                report["cases"].append(case)
    return report
