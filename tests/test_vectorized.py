"""The straightforward vectorized implementation (``flowswarm.bench.vectorized``) computes the
engine's run: an independent check of the engine, and the yardstick of ``bench engine``."""

from __future__ import annotations

import ast
import inspect

import numpy as np
import pytest

from agent.errors import ConfigError
from agent.spec import load_spec
from flowswarm.bench import vectorized
from flowswarm.bench.vectorized import check_supported, run_vectorized
from simworld.engine import run


@pytest.mark.parametrize(("preset", "duration"), [("fig2", 15.0), ("fig3", 2.0)])
@pytest.mark.parametrize("kernel", ["messages", "operator"])
def test_the_vectorized_agents_equal_the_engine_at_every_step(preset, duration, kernel):
    # every step recorded, so every estimate and command is compared
    spec = load_spec(preset, ["output.metrics_every=1"], duration=duration)
    ours = run_vectorized(spec)
    engine = run(spec.replace([f"engine.kernel={kernel}"]))
    estimates, commands = engine.series["estimates"], engine.series["commands"]
    assert ours["recorded"] == list(range(spec.steps + 1))
    assert ours["estimates"].shape == estimates.shape == (spec.steps + 1, 12, spec.basis.size)
    assert ours["commands"].shape == commands.shape
    scale = np.abs(estimates).max()
    assert scale > 1e-3  # the swarm has learnt something: the comparison is not of zeros
    assert np.abs(ours["estimates"] - estimates).max() <= 1e-11 * scale
    assert np.abs(ours["commands"] - commands).max() <= 1e-11
    assert engine.summary["solve_failures"] == 0


def test_the_vectorized_agents_record_where_the_engine_records():
    spec = load_spec("fig2", duration=2.0)  # metrics every 5 steps, and the last step
    ours = run_vectorized(spec, steps=12)
    assert ours["recorded"] == [0, 5, 10, 12] and ours["steps"] == 12
    assert ours["estimates"].shape == (4, 12, 10) and ours["commands"].shape == (4, 12)
    assert ours["wall_s"] > 0 and ours["cpu_s"] > 0


@pytest.mark.parametrize("override", [
    "consensus.method=ratio",
    "consensus.method=finite_time",
    "formation.law=consensus",
    "estimator.measurement=paper",
    "estimator.measurement=direct",
    "faults.fixes={loss=0.1}",
])
def test_anything_but_the_presets_defaults_is_refused(override):
    spec = load_spec("fig2", [override], duration=1.0)
    with pytest.raises(ConfigError, match="the vectorized implementation runs"):
        run_vectorized(spec)
    with pytest.raises(ConfigError, match=r"this run has .*(=|faults)"):
        check_supported(spec)


def test_the_vectorized_agents_use_none_of_the_cores_agent_side():
    tree = ast.parse(inspect.getsource(vectorized))
    imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    imported |= {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import)
                 for alias in node.names}
    assert imported <= {"__future__", "time", "typing", "numpy", "agent.errors", "agent.spec",
                        "simworld.truth"}, imported
