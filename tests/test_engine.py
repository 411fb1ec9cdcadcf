"""Tests for simworld.engine, simworld.scenario and agent.runconfig."""

from __future__ import annotations

import numpy as np
import pytest

from agent import runconfig
from agent.consensus import sum_in_slot_order
from agent.errors import ConfigError, FlowTooStrongError, UnstableConsensusError
from agent.step import begin_step, consensus_round, finish_step, initial_state
from simworld.engine import run
from simworld.scenario import build_scenario
from simworld.truth import Truth


def scenario(overrides=(), **options):
    options.setdefault("duration", 5.0)
    return build_scenario(runconfig.load("fig2", list(overrides), **options))


@pytest.fixture(scope="module")
def seed0_runs():
    return run(scenario(seed=0)), run(scenario(seed=0))


# ------------------------------------------------------------------ determinism


def test_same_seed_gives_identical_series(seed0_runs) -> None:
    first, second = seed0_runs
    assert first.series.keys() == second.series.keys()
    assert len(first.series["t"]) == 51
    for name, values in first.series.items():
        assert np.array_equal(values, second.series[name], equal_nan=True), name
    assert first.summary["final"] == second.summary["final"]


def test_different_seed_gives_different_series(seed0_runs) -> None:
    first, _ = seed0_runs
    other = run(scenario(seed=1))
    for name in ("positions", "estimates", "commands", "true_coefficients"):
        assert first.series[name].shape == other.series[name].shape
        assert not np.array_equal(first.series[name], other.series[name]), name


def test_run_reports_sane_values(seed0_runs) -> None:
    result, _ = seed0_runs
    series = result.series
    assert series["positions"].shape == (51, 12)
    assert series["estimates"].shape == (51, 12, 10)
    assert series["commands"].shape == (51, 12)
    assert np.all(np.isfinite(series["commands"]))
    np.testing.assert_allclose(series["t"], 0.1 * np.arange(51), rtol=0, atol=1e-12)
    # early consensus values can make an agent's information matrix indefinite for a
    # step or two (README); the agent then keeps its previous estimate
    assert 0 <= result.summary["solve_failures"] <= 12
    assert 0 < result.summary["consensus_spectral_radius"] < 1


# ------------------------------------------------------------------ hand loop


def hand_loop(built):
    """Every agent on its own (leading axis 1), neighbour sums added in sorted slot order."""
    params = built.params
    graph = built.graph
    count = params.agents
    neighbours = [list(nbrs) for nbrs in graph.in_neighbours]
    degree = [np.array([float(len(nbrs))]) for nbrs in neighbours]

    def sums(arrays, k):
        # arrays[j] has shape (1, c) or (1,): stack the in-neighbours' (c,) rows as (D, c)
        rows = [np.atleast_1d(arrays[j][0]) for j in neighbours[k]]
        return sum_in_slot_order(np.stack(rows))

    truth = Truth(built)
    agents = [initial_state(params, 1) for _ in range(count)]
    estimates, commands = [], []
    for step in range(built.config.steps + 1):
        position, heading = truth.fixes()
        agents = [
            begin_step(params, agents[k], step, position[k : k + 1], heading[k : k + 1])
            for k in range(count)
        ]
        for _ in range(params.rounds):
            taus = [a.tau for a in agents]
            etas = [a.eta for a in agents]
            agents = [
                consensus_round(
                    params, agents[k], sums(taus, k)[None], sums(etas, k)[None], degree[k]
                )
                for k in range(count)
            ]
        centres = [a.centre for a in agents]
        finished = [
            finish_step(params, agents[k], sums(centres, k), degree[k]) for k in range(count)
        ]
        agents = [state for state, _ in finished]
        command = np.concatenate([u for _, u in finished])
        estimates.append(np.concatenate([a.estimate for a in agents]))
        commands.append(command)
        if step < built.config.steps:
            truth.advance(command)
    return np.array(estimates), np.array(commands)


def test_engine_equals_hand_loop_over_single_agents() -> None:
    built = scenario(duration=3.0, seed=3)
    result = run(built)
    estimates, commands = hand_loop(built)
    assert estimates.shape == result.series["estimates"].shape == (31, 12, 10)
    assert np.array_equal(result.series["estimates"], estimates)
    assert np.array_equal(result.series["commands"], commands)
    assert np.abs(commands).max() > 0


# ------------------------------------------------------------------ refusals


def test_refuses_directed_ring_with_equal_gains() -> None:
    overrides = ["topology.kind=directed_ring", "formation.law=consensus",
                 "consensus.k_p=5", "consensus.k_i=5"]
    with pytest.raises(UnstableConsensusError, match="K_P"):
        scenario(overrides)
    # the advice works: K_P = 4 K_I is accepted on the same graph
    built = scenario(["topology.kind=directed_ring", "formation.law=consensus",
                      "consensus.k_p=20", "consensus.k_i=5"])
    assert built.spectral_radius < 1


def test_refuses_too_strong_flow() -> None:
    with pytest.raises(FlowTooStrongError):
        scenario(["flow.max_speed=1.2"])
    assert scenario(["flow.max_speed=0.9"]).flow is not None


def test_refuses_laplacian_law_on_directed_graph() -> None:
    with pytest.raises(ConfigError, match="symmetric"):
        scenario(["topology.kind=directed_ring", "consensus.k_p=20"])
    with pytest.raises(ConfigError, match="symmetric"):
        scenario(["topology.kind=random_balanced", "topology.degree=3", "consensus.k_p=20"])


def test_refuses_all_to_all_law_on_ring() -> None:
    with pytest.raises(ConfigError, match="all_to_all"):
        scenario(["formation.law=all_to_all"])


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("consensus.kp=1", "unknown key"),
        ("solver.tolerance=1", "unknown section"),
        ("consensus.rounds=2.5", "must be int"),
        ('run.agents="12"', "must be int"),
        ("basis.mbar=true", "must be int"),
        ("formation.gain=[1, 2]", "must be"),
    ],
)
def test_load_refuses_bad_overrides(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        runconfig.load("fig2", [override])


def test_load_refuses_unknown_scenario() -> None:
    with pytest.raises(ConfigError):
        runconfig.load("fig9")


def test_override_values_are_applied() -> None:
    config = runconfig.load("fig2", ["consensus.k_p=7.5", "formation.law=consensus"], seed=4)
    assert config["consensus"]["k_p"] == 7.5
    assert config["formation"]["law"] == "consensus"
    assert config["run"]["seed"] == 4
    assert config["run"]["scenario"] == "fig2"


# ------------------------------------------------------------------ round trip


@pytest.mark.parametrize(
    "overrides",
    [[], ["consensus.k_p=7.5", "formation.law=consensus", "topology.kind=directed_ring",
          "topology.hops=2", "world.sigma=0.02"]],
)
def test_dump_load_round_trip(tmp_path, overrides) -> None:
    config = runconfig.load("fig2", overrides, duration=5.0, seed=9)
    path = tmp_path / "run.toml"
    path.write_text(runconfig.dump(config))
    again = runconfig.load(path)
    assert again == config
    assert isinstance(again, runconfig.RunConfig)
    # types survive (5.0 stays a float, 9 an int)
    assert type(again["run"]["duration"]) is float
    assert type(again["run"]["seed"]) is int
    assert again.steps == config.steps == 50


def test_run_file_overrides_preset(tmp_path) -> None:
    path = tmp_path / "run.toml"
    path.write_text('[run]\nscenario = "fig3"\nduration = 2.0\n[consensus]\nk_i = 0.5\n')
    config = runconfig.load(path)
    assert config["basis"]["mbar"] == 10  # from the fig3 preset
    assert config["consensus"]["k_i"] == 0.5
    assert config["consensus"]["k_p"] == 5.0
    path.write_text("[consensus]\nkp = 1.0\n")
    with pytest.raises(ConfigError, match="unknown key"):
        runconfig.load(path)
