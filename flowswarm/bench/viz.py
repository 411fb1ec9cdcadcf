"""``flowswarm bench viz``: what the Rerun viewer peer costs a 12-agent swarm.

Runs the same fig2 demo (12 agent processes and the world) with the viewer
off and with it on (``--rerun save``), in both clocks:

- ``lockstep``: the world's steps per second; a viewer that slowed the swarm
  would show here directly (slowdown = 1 - with / without);
- ``realtime`` (speed 1): the clock sets the pace, so the cost shows as late
  and missing values instead;

and the CPU the viewer process used (all children's CPU with it, minus without).
"""

from __future__ import annotations

import json
import resource
import tempfile
from pathlib import Path

from agent.runconfig import load
from simworld.demo import run_demo

from simworld.progress import CaseProgress


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _run(clock: str, viewer: bool, duration: float, out: Path) -> dict:
    config = load("fig2", [f"runtime.clock={clock}"], agents=12, duration=duration)
    rerun = ("save", str(out / "recording.rrd")) if viewer else ("off", None)
    cpu = _children_cpu()
    status = run_demo(config, out, progress=False, report=False, rerun=rerun)
    if status != 0:
        raise RuntimeError(f"the {clock} run (viewer {viewer}) failed with status {status}")
    summary = json.loads((out / "summary.json").read_text())
    network = summary["network"]
    return {
        "steps_per_s": round(config.steps / summary["wall_time_s"], 2),
        "cpu_s_all_processes": round(_children_cpu() - cpu, 2),
        "late": network["late"],
        "missing": network["missing"],
        "recording_mb": round((out / "recording.rrd").stat().st_size / 2**20, 2)
        if viewer else None,
    }


def bench_viz(quick: bool = False) -> dict:
    duration = 5.0 if quick else 30.0
    report: dict = {"agents": 12, "scenario": "fig2", "sim_seconds": duration}
    announce = CaseProgress("bench viz", 2)
    with tempfile.TemporaryDirectory(prefix="flowswarm-bench-viz-") as scratch:
        for clock in ("lockstep", "realtime"):
            announce(f"{clock}, {duration:g} s without and with a viewer")
            without = _run(clock, False, duration, Path(scratch) / f"{clock}-off")
            with_viewer = _run(clock, True, duration, Path(scratch) / f"{clock}-on")
            report[clock] = {
                "without_viewer": without,
                "with_viewer": with_viewer,
                "slowdown_percent": round(
                    100 * (1 - with_viewer["steps_per_s"] / without["steps_per_s"]), 1
                ),
                "viewer_cpu_s": round(
                    with_viewer["cpu_s_all_processes"] - without["cpu_s_all_processes"], 2
                ),
            }
    return report
