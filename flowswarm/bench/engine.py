"""``flowswarm bench engine``: speed and memory of the in-process engine.

For the two presets (fig2: N = 12, l = 10; fig3: N = 12, l = 100; p = 10,
1500 steps) it runs the engine with both consensus kernels
(``engine.kernel = messages | operator``) and reports, best of ``--repeat``:

- the run's own ``wall_time_s`` (``summary.json``'s: the step loop, set-up
  excluded) and its CPU time (``time.process_time`` around the run, set-up
  included), steps per second and microseconds per agent-step;
- the same figures of the straightforward vectorized implementation
  (:mod:`flowswarm.bench.vectorized`: the agents in plain numpy, vectorized
  over agents, written from ``docs/method.md`` without the core's agent
  side), timed in the same benchmark run on the same run (the whole run, or
  ``--quick``'s short one), best of ``--repeat`` as the kernels; per kernel
  the engine's speed-up over it (``speedup_vs_straightforward``: its time over
  the kernel's, wall and CPU, > 1 when the engine is faster), and the largest
  difference of the estimates and commands between the two at every recorded
  step (they compute the same run: an independent check of the engine). The
  engine's figures include what the vectorized run leaves out: its metrics and
  the centralized filter;
- a secondary column, the per-agent loop (:mod:`flowswarm.bench.reference`,
  a plain loop over agents calling the core step functions), timed on a
  shorter run (150 steps, 10 with ``--quick``) and scaled to the run, the
  engine's speed-up over it, and its difference from the engine on that run;
- the targets ``wall_time_s <= 0.30`` (fig2) and ``<= 5.5`` (fig3), met or missed
  by each kernel (``--quick`` projects its short runs to the whole run);
- peak traced Python memory of one run (``tracemalloc``).

Then the peak resident memory of one sweep worker on fig3: one fig3 engine run
in a fresh ``python -c`` process, its maximum RSS as the kernel counts it for
that child (``os.wait4``, the per-child figure behind ``RUSAGE_CHILDREN``),
against the 300 MB bound (MB = 10^6 bytes).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import numpy as np

from agent.spec import RunSpec, load_spec
from flowswarm.bench.common import machine, rounded, to_json, verdict
from flowswarm.bench.reference import run_reference
from flowswarm.bench.vectorized import run_vectorized
from simworld.engine import run
from simworld.progress import CaseProgress

PRESETS = ("fig2", "fig3")
KERNELS = ("messages", "operator")
#: Largest ``wall_time_s`` of one whole run, per preset.
TARGETS = {"fig2": 0.30, "fig3": 5.5}
#: Largest resident memory of one sweep worker running fig3, MB (10^6 bytes).
RSS_BOUND_MB = 300.0

_WORKER = (
    "import sys\n"
    "from agent.spec import load_spec\n"
    "from simworld.engine import run\n"
    "duration = float(sys.argv[1]) if sys.argv[1] else None\n"
    "run(load_spec('fig3', duration=duration))\n"
)


def _engine_run(spec: RunSpec) -> tuple[float, dict]:
    """One engine run: ``summary.json``'s ``wall_time_s``, and its recorded estimates and
    commands."""
    result = run(spec)
    return float(result.summary["wall_time_s"]), {
        "estimates": result.series["estimates"], "commands": result.series["commands"],
        "solve_failures": int(result.summary["solve_failures"])}


def _vectorized_run(spec: RunSpec) -> tuple[float, dict]:
    """One run of the vectorized implementation: its step loop's wall time, and its
    estimates and commands at the steps the engine records."""
    result = run_vectorized(spec)
    return float(result["wall_s"]), result


def _timed(spec: RunSpec, repeat: int,
           one: Callable[[RunSpec], tuple[float, dict]] = _engine_run) -> tuple[dict, dict]:
    """Best of ``repeat`` runs: the run's own wall time (the step loop), its CPU (set-up
    included) and wall with set-up; and what the last run computed."""
    walls, cpus, outer = [], [], []
    for _ in range(repeat):
        started, cpu = time.perf_counter(), time.process_time()
        loop, computed = one(spec)
        cpus.append(time.process_time() - cpu)
        outer.append(time.perf_counter() - started)
        walls.append(loop)
    return {"wall_time_s": min(walls), "cpu_s": min(cpus),
            "wall_s_with_setup": min(outer)}, computed


def _figures(spec: RunSpec, timed: dict) -> dict:
    """Times of one run of ``spec`` and what they are per step and per agent-step."""
    executed = spec.steps + 1  # step 0 included
    wall, cpu = timed["wall_time_s"], timed["cpu_s"]
    return {
        "steps": spec.steps,
        "wall_time_s": rounded(wall),
        "cpu_s": rounded(cpu),
        "wall_s_with_setup": rounded(timed["wall_s_with_setup"]),
        "steps_per_s": rounded(executed / wall),
        "us_per_agent_step": rounded(1e6 * wall / (executed * spec.agents)),
        "cpu_us_per_agent_step": rounded(1e6 * cpu / (executed * spec.agents)),
    }


def _kernel_case(spec: RunSpec, full: RunSpec, repeat: int,
                 target: float) -> tuple[dict, dict]:
    timed, series = _timed(spec, repeat)
    wall = timed["wall_time_s"]
    projected = wall * (full.steps + 1) / (spec.steps + 1)
    return {
        **_figures(spec, timed),
        "target": {
            "wall_time_s_at_most": target,
            "wall_time_s_of_whole_run": rounded(projected),
            "projected_from_a_shorter_run": spec.steps != full.steps,
            "verdict": verdict(projected, target),
        },
    }, series


def _vectorized_case(spec: RunSpec, repeat: int, engine: dict) -> tuple[dict, dict]:
    """The vectorized implementation on the run of ``spec``, best of ``repeat``; and its
    largest differences from each kernel's run (``engine``: kernel -> estimates, commands)
    over every recorded step."""
    timed, series = _timed(spec, repeat, _vectorized_run)
    figures = {"implementation": "flowswarm.bench.vectorized", **_figures(spec, timed)}
    difference = {}
    for kernel, theirs in engine.items():
        gap = np.abs(series["estimates"] - theirs["estimates"])
        difference[kernel] = {
            "steps": spec.steps,
            "records": len(series["recorded"]),
            "estimates": float(gap.max()),
            "estimates_relative": float(gap.max() / np.abs(theirs["estimates"]).max()),
            "commands": float(np.max(np.abs(series["commands"] - theirs["commands"]))),
            "engine_solve_failures": theirs["solve_failures"],
        }
    return figures, difference


def _speedup(slower: dict, case: dict, scale: float = 1.0) -> dict:
    """Per kernel, ``slower``'s wall and CPU times (times ``scale``) over the kernel's."""
    return {
        kernel: {
            "wall": rounded(slower["wall"] * scale / case[kernel]["wall_time_s"], 3),
            "cpu": rounded(slower["cpu"] * scale / case[kernel]["cpu_s"], 3),
        }
        for kernel in KERNELS
    }


def _per_agent_loop(spec: RunSpec, full: RunSpec, steps: int) -> tuple[dict, dict]:
    """The per-agent loop on ``steps`` steps, scaled to the whole run; and its difference
    from the engine on the same steps."""
    reference = run_reference(spec, steps)
    executed = steps + 1
    wall, cpu = reference["wall_s"] / executed, reference["cpu_s"] / executed
    whole = full.steps + 1
    engine = run(spec.replace(["engine.kernel=messages"], duration=steps * spec.dt))
    difference = {
        "steps": steps,
        "estimates": float(np.max(np.abs(reference["estimates"][-1]
                                         - engine.series["estimates"][-1]))),
        "commands": float(np.max(np.abs(reference["commands"][-1]
                                        - engine.series["commands"][-1]))),
    }
    return {
        "steps_timed": steps,
        "wall_s_per_step": rounded(wall),
        "cpu_s_per_step": rounded(cpu),
        "wall_s_scaled_to_run": rounded(wall * whole),
        "cpu_s_scaled_to_run": rounded(cpu * whole),
        "us_per_agent_step": rounded(1e6 * wall / spec.agents),
    }, difference


def _traced_peak(spec: RunSpec) -> float:
    tracemalloc.start()
    try:
        run(spec)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak / 2**20


def sweep_worker_rss(duration: float | None) -> dict:
    """Peak RSS of a fresh process that runs one fig3 engine run (``None``: the whole run)."""
    with tempfile.TemporaryDirectory(prefix="flowswarm-bench-rss-") as scratch:
        log = Path(scratch) / "worker.log"
        with open(log, "wb") as handle:
            started = time.perf_counter()
            process = subprocess.Popen(
                [sys.executable, "-c", _WORKER, "" if duration is None else repr(duration)],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=handle,
            )
            _, status, usage = os.wait4(process.pid, 0)
            process.returncode = os.waitstatus_to_exitcode(status)
            elapsed = time.perf_counter() - started
        if process.returncode != 0:
            raise RuntimeError(f"the fig3 worker failed ({process.returncode}): "
                               f"{log.read_text(errors='replace')[-1500:]}")
    rss_mb = usage.ru_maxrss * 1024 / 1e6  # Linux counts ru_maxrss in KiB
    return {
        "scenario": "fig3",
        "duration": duration if duration is not None else load_spec("fig3").run.duration,
        "peak_rss_mb": round(rss_mb, 1),
        "bound_mb": RSS_BOUND_MB,
        "verdict": verdict(rss_mb, RSS_BOUND_MB),
        "wall_s_of_worker": round(elapsed, 2),
        "unit": "MB = 10^6 bytes; os.wait4 ru_maxrss of the worker",
    }


def bench_engine(repeat: int = 3, quick: bool = False) -> dict:
    """The figures of the module docstring, as a dict."""
    duration = 5.0 if quick else None
    report: dict = {
        "machine": machine(),
        "repeat": repeat,
        "quick": quick,
        "targets_wall_time_s": TARGETS,
        "cases": {},
    }
    announce = CaseProgress("bench engine", len(PRESETS) * (len(KERNELS) + 3) + 1)
    for preset in PRESETS:
        full = load_spec(preset)
        spec = load_spec(preset, duration=duration)
        case: dict = {
            "agents": spec.agents,
            "basis_size": spec.basis.size,
            "channels": spec.channels,
            "rounds": spec.rounds,
            "messages_per_step": spec.method.messages_per_step(spec.graph),
        }
        engine = {}
        for kernel in KERNELS:
            announce(f"{preset}, {kernel} kernel, {spec.steps} steps, best of {repeat}")
            case[kernel], engine[kernel] = _kernel_case(
                spec.replace([f"engine.kernel={kernel}"]), full, repeat, TARGETS[preset])
        announce(f"{preset}, straightforward vectorized implementation, {spec.steps} steps, "
                 f"best of {repeat}")
        straightforward, difference = _vectorized_case(spec, repeat, engine)
        case["straightforward"] = straightforward
        case["straightforward_vs_engine_max_abs_difference"] = difference
        case["speedup_vs_straightforward"] = _speedup(
            {"wall": straightforward["wall_time_s"], "cpu": straightforward["cpu_s"]}, case)
        steps = min(spec.steps, 10 if quick else 150)
        announce(f"{preset}, per-agent loop, {steps} steps")
        loop, loop_difference = _per_agent_loop(spec, full, steps)
        case["per_agent_loop"] = loop
        case["per_agent_loop_vs_engine_max_abs_difference"] = loop_difference
        scale = (spec.steps + 1) / (full.steps + 1)  # both at this run's length
        case["speedup_vs_per_agent_loop"] = _speedup(
            {"wall": loop["wall_s_scaled_to_run"], "cpu": loop["cpu_s_scaled_to_run"]}, case,
            scale)
        announce(f"{preset}, peak traced memory of one run")
        case["peak_traced_memory_mib"] = round(_traced_peak(spec), 2)
        report["cases"][preset] = case
    announce(f"fig3 sweep worker in a fresh process ({'5 s' if quick else 'whole run'}), "
             "peak RSS")
    report["sweep_worker_fig3"] = sweep_worker_rss(duration)
    return report


def bench(repeat: int = 3, quick: bool = False) -> str:
    """``flowswarm bench engine``: the report as JSON."""
    return to_json(bench_engine(repeat=repeat, quick=quick))
