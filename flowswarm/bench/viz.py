"""``flowswarm bench viz``: what the Rerun viewer peer costs a 12-agent swarm.

Runs the same fig2 demo (12 agent processes and the world) with the viewer
off and with it on (saving a recording, ``--rerun save``), in both clocks:

- ``lockstep``: the world's steps per second; a viewer that slowed the swarm
  would show here directly (slowdown = 1 - with / without);
- ``realtime`` (speed 1): the clock sets the pace, so the cost shows as late
  and missing values instead;

and the CPU the viewer process used (all children's CPU with it, minus without).
``--quick`` runs 6 agents for 3 s.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from agent.spec import load_spec
from flowswarm.bench.common import children_cpu, machine, to_json
from simworld.launcher import Viewer, run_demo
from simworld.progress import CaseProgress


def _run(clock: str, viewer: bool, agents: int, duration: float, out: Path) -> dict:
    spec = load_spec("fig2", [f"runtime.clock={clock}"], agents=agents, duration=duration)
    recording = out / "recording.rrd"
    peer = Viewer(("--rerun", "save", str(recording)), True, f"save: {recording}") \
        if viewer else None
    cpu = children_cpu()
    status = run_demo(spec, out, progress=False, report=False, viewer=peer)
    if status != 0:
        raise RuntimeError(f"the {clock} run (viewer {viewer}) failed with status {status}")
    summary = json.loads((out / "summary.json").read_text())
    network = summary["network"]
    return {
        "steps_per_s": round((spec.steps + 1) / summary["wall_time_s"], 2),
        "wall_time_s": round(summary["wall_time_s"], 3),
        "cpu_s_all_processes": round(children_cpu() - cpu, 2),
        "late": network["late"],
        "missing": network["missing"],
        "recording_mib": round(recording.stat().st_size / 2**20, 2)
        if viewer and recording.exists() else None,
    }


def bench_viz(quick: bool = False) -> dict:
    agents, duration = (6, 3.0) if quick else (12, 30.0)
    report: dict = {"machine": machine(), "agents": agents, "scenario": "fig2",
                    "sim_seconds": duration, "quick": quick}
    announce = CaseProgress("bench viz", 4)
    with tempfile.TemporaryDirectory(prefix="flowswarm-bench-viz-") as scratch:
        for clock in ("lockstep", "realtime"):
            figures = {}
            for viewer in (False, True):
                announce(f"{clock}, {agents} agents, {duration:g} s, "
                         f"{'with' if viewer else 'without'} a viewer")
                figures[viewer] = _run(clock, viewer, agents, duration,
                                       Path(scratch) / f"{clock}-{'on' if viewer else 'off'}")
            without, with_viewer = figures[False], figures[True]
            report[clock] = {
                "without_viewer": without,
                "with_viewer": with_viewer,
                "slowdown_percent": round(
                    100 * (1 - with_viewer["steps_per_s"] / without["steps_per_s"]), 1),
                "viewer_cpu_s": round(
                    with_viewer["cpu_s_all_processes"] - without["cpu_s_all_processes"], 2),
            }
    return report


def bench(repeat: int = 3, quick: bool = False) -> str:
    """``flowswarm bench viz``: the report as JSON (one run per case; ``repeat`` unused)."""
    return to_json(bench_viz(quick=quick))
