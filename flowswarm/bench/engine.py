"""``flowswarm bench engine``: speed and memory of the in-process engine.

For the two presets (fig2: N=12, l=10; fig3: N=12, l=100; p=10, 1500 steps)
it times the engine with both consensus kernels and the straightforward
per-agent implementation (:mod:`simworld.reference`, timed on a shorter run
and scaled per step), and measures peak traced memory of one engine run.
"""

from __future__ import annotations

import os
import platform
import time
import tracemalloc

from agent.runconfig import load
from simworld.reference import run_reference
from simworld.scenario import build_scenario

from simworld.engine import run


def _best_time(function, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        started = time.process_time()
        function()
        best = min(best, time.process_time() - started)
    return best


def bench_engine(repeat: int = 3, quick: bool = False) -> dict:
    """Figures for fig2 and fig3; CPU seconds (``time.process_time``), best of ``repeat``."""
    report: dict = {
        "machine": {
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "processor": platform.machine(),
        },
        "cases": {},
    }
    for preset in ("fig2", "fig3"):
        duration = 5.0 if quick else None
        case: dict = {}
        for kernel in ("messages", "operator"):
            config = load(preset, [f"engine.kernel={kernel}"], duration=duration)
            scenario = build_scenario(config)
            seconds = _best_time(lambda s=scenario: run(s), repeat)
            steps = config.steps
            case[kernel] = {
                "steps": steps,
                "cpu_s": round(seconds, 4),
                "steps_per_s": round(steps / seconds, 1),
                "us_per_agent_step": round(1e6 * seconds / (steps * config.agents), 2),
            }
        config = load(preset, duration=duration)
        scenario = build_scenario(config)
        reference_steps = min(config.steps, 20 if quick else 150)
        seconds = _best_time(
            lambda s=scenario, n=reference_steps: run_reference(s, n), 1
        )
        per_step = seconds / reference_steps
        case["straightforward"] = {
            "steps_timed": reference_steps,
            "cpu_s_per_step": round(per_step, 6),
            "cpu_s_scaled_to_run": round(per_step * config.steps, 3),
        }
        case["speedup_vs_straightforward"] = {
            kernel: round(per_step * config.steps / case[kernel]["cpu_s"], 1)
            for kernel in ("messages", "operator")
        }
        tracemalloc.start()
        run(scenario)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        case["peak_traced_memory_mib"] = round(peak / 2**20, 2)
        case["agents"], case["basis_size"] = config.agents, scenario.params.basis.size
        case["channels"] = scenario.params.channels
        report["cases"][preset] = case
    return report
