"""``flowswarm bench realtime``: how fast the realtime swarm runs here, and why not faster.

For each ``--speed`` (1, 2, 3, 5, 10) and consensus method (pi, ratio,
finite_time) it runs the 12-agent fig2 demo in realtime (150 s of sim time)
and reports what the fig2 issue asks of the engine -- centre spread <= 5 % of
the radius, worst agent / centralized coefficient RMSE <= 1.2 -- with the
estimate gap and what the agents had to leave out to keep time: steps skipped
(their fixes folded into the next step), consensus rounds cut (rounds done per
step), neighbour values missing, estimates held. For every method, the highest
speed whose run stays within the bounds.

Next to it, the CPU budget: the edge messages that ``p`` full rounds need per
second at that speed, times the CPU that Zenoh costs per message on this
machine (:func:`flowswarm.bench.floor.message_cost`), against the cores there are.

With ``FLOWSWARM_BENCH_HOG=N`` (or ``bench(hog=N)``) it runs beside ``N``
busy-loop processes at nice 0, started before the first measurement and
killed after the last: the figures of a machine that is doing something else too.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from agent.spec import RunSpec, load_spec
from flowswarm.bench.common import machine, rounded, to_json
from flowswarm.bench.floor import message_cost
from flowswarm.bench.runtime import message_sizes
from simworld.launcher import run_demo
from simworld.processes import die_with_parent
from simworld.progress import CaseProgress

#: The fig2 issue's bounds on the final state.
SPREAD_BOUND = 0.05
RATIO_BOUND = 1.2
SPEEDS = (1.0, 2.0, 3.0, 5.0, 10.0)
METHODS = ("pi", "ratio", "finite_time")
#: Environment variable with the number of CPU hogs to run beside the benchmark.
HOG_VARIABLE = "FLOWSWARM_BENCH_HOG"


def within_bounds(spread: float | None, ratio: float | None) -> bool:
    """Whether a final state meets the fig2 bounds."""
    return spread is not None and ratio is not None and spread <= SPREAD_BOUND \
        and ratio <= RATIO_BOUND


def _case(spec: RunSpec, out: Path) -> dict:
    method, speed = spec.method.name, float(spec.runtime.speed)
    if run_demo(spec, out, progress=False, report=False) != 0:
        raise RuntimeError(f"the realtime run at speed {speed:g} ({method}) failed; see {out}")
    summary = json.loads((out / "summary.json").read_text())
    network = summary["network"]
    steps = spec.steps + 1
    agent_steps = spec.agents * steps - network["skipped_steps"]
    spread = summary["final"]["center_spread"]
    ratio = summary["ratios"]["coef_rmse_worst"]
    return {
        "speed": speed,
        "consensus": method,
        "rounds_per_step": spec.rounds,
        "wall_s": round(summary["wall_time_s"], 2),
        "world_steps_per_s": round(steps / summary["wall_time_s"], 1),
        "center_spread": rounded(spread),
        "coef_rmse_ratio_worst": rounded(ratio),
        "estimate_gap": rounded(summary["final"].get("estimate_gap")),
        "meets_fig2_bounds": within_bounds(spread, ratio),
        "skipped_step_fraction": network["skipped_step_fraction"],
        "rounds_done_per_step": network["rounds_done_per_step"],
        "rounds_cut": network["rounds_cut"],
        "estimate_held": network["estimate_held"],
        "missing_per_agent_step": round(network["missing"] / max(1, agent_steps), 2),
        "late": network["late"],
    }


def _hog_setup() -> None:  # in the child: dies with this process, at nice 0 if it may
    die_with_parent()
    try:
        os.setpriority(os.PRIO_PROCESS, 0, 0)
    except OSError:  # a niced benchmark may not lower its children's niceness
        pass


def start_hogs(count: int) -> list[subprocess.Popen]:
    """``count`` busy-loop processes at nice 0 (or this process's niceness, if it was niced
    and may not go lower), each dying with this process."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"],
                             stdin=subprocess.DEVNULL, preexec_fn=_hog_setup)
            for _ in range(count)]


def stop_hogs(hogs: list[subprocess.Popen]) -> None:
    for hog in hogs:
        if hog.poll() is None:
            hog.kill()
        hog.wait()


def _hog_count(hog: int | None) -> int:
    if hog is not None:
        return int(hog)
    text = os.environ.get(HOG_VARIABLE, "").strip()
    if not text:
        return 0
    if not text.isdigit():
        raise ValueError(f"{HOG_VARIABLE} must be a number of processes, got {text!r}")
    return int(text)


def best_speeds(cases: list[dict], methods: tuple[str, ...]) -> dict:
    """For every method: the highest speed within the bounds, and all that were."""
    found = {}
    for method in methods:
        ran = sorted((c for c in cases if c["consensus"] == method), key=lambda c: c["speed"])
        within = [c["speed"] for c in ran if c["meets_fig2_bounds"]]
        found[method] = {
            "highest_speed_within_bounds": max(within) if within else None,
            "speeds_within_bounds": within,
            "every_lower_speed_within_bounds": bool(within) and all(
                c["meets_fig2_bounds"] for c in ran if c["speed"] <= max(within)),
        }
    return found


def bench_realtime(
    quick: bool = False,
    speeds: tuple[float, ...] = SPEEDS,
    methods: tuple[str, ...] = METHODS,
    hog: int | None = None,
) -> dict:
    """The figures described in the module docstring, as a dict."""
    agents, duration = (6, 5.0) if quick else (12, 150.0)
    if quick:
        speeds = (5.0,)
    hogs = _hog_count(hog)
    base = load_spec("fig2", ['runtime.clock="realtime"'], agents=agents, duration=duration)
    cores = len(os.sched_getaffinity(0))
    report: dict = {
        "machine": machine(), "scenario": "fig2", "agents": agents, "duration": duration,
        "quick": quick, "cores": cores,
        "bounds": {"center_spread": SPREAD_BOUND, "coef_rmse_ratio_worst": RATIO_BOUND},
        "cpu_hog": {"processes": hogs, "nice": None,
                    "note": f"ran beside {hogs} busy-loop process{'es' if hogs > 1 else ''} "
                    f"({HOG_VARIABLE}={hogs})"
                    if hogs else f"no CPU hog (set {HOG_VARIABLE}=N to run beside N)"},
        "cases": [],
    }
    announce = CaseProgress("bench realtime", len(speeds) * len(methods))
    started = start_hogs(hogs)
    try:
        if started:
            report["cpu_hog"]["nice"] = [os.getpriority(os.PRIO_PROCESS, h.pid) for h in started]
            print(f"bench realtime: {hogs} CPU hog processes running beside the benchmark",
                  file=sys.stderr)
        cost = message_cost(count=2000 if quick else 8000, size=message_sizes(base)["edge"])
        report["zenoh_message_cost"] = cost
        with tempfile.TemporaryDirectory(prefix="flowswarm-bench-") as scratch:
            for speed in speeds:
                for method in methods:
                    spec = base.replace([f"runtime.speed={speed}",
                                         f'consensus.method="{method}"'])
                    announce(f"{agents} agents, {duration:g} s at speed {speed:g}, {method}")
                    case = _case(spec, Path(scratch) / f"{speed}-{method}")
                    needed = spec.method.messages_per_step(spec.graph) * float(
                        spec.runtime.rate) * speed
                    case["edge_messages_per_s_for_all_rounds"] = round(needed)
                    case["zenoh_cpu_s_per_s_for_all_rounds"] = round(
                        needed * cost["cpu_us_per_message"] * 1e-6, 3)
                    report["cases"].append(case)
    finally:
        stop_hogs(started)
    report["per_method"] = best_speeds(report["cases"], methods)
    return report


def bench(repeat: int = 3, quick: bool = False, hog: int | None = None) -> str:
    """``flowswarm bench realtime``: the report as JSON (one run per case, so ``repeat`` is
    not used); ``hog`` defaults to ``$FLOWSWARM_BENCH_HOG``."""
    return to_json(bench_realtime(quick=quick, hog=hog))
