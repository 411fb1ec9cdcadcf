"""Tests for simworld.engine (the in-process swarm), simworld.truth and simworld.recorder."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agent.errors import ConfigError, FlowTooStrongError, UnstableConsensusError
from agent.exchange import Received
from agent.slot_order import sum_in_slot_order
from agent.spec import load_spec
from agent.step import Fix, begin_step, finish_step, initial_state
from simworld import metrics
from simworld.engine import check_engine, run
from simworld.truth import STREAMS, Truth, build_flow, stream_rng

#: Every step recorded, every round run as the processes run them.
EVERY_STEP = ("output.metrics_every=1", "engine.kernel=messages")


def spec_of(overrides=(), **options):
    options.setdefault("duration", 5.0)
    # every step recorded, round by round: what these tests count and compare
    return load_spec("fig2", [*EVERY_STEP, *overrides], **options)


@pytest.fixture(scope="module")
def seed0_runs():
    return run(spec_of(seed=0)), run(spec_of(seed=0))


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
    other = run(spec_of(seed=1))
    for name in ("positions", "estimates", "commands", "true_coefficients"):
        assert first.series[name].shape == other.series[name].shape
        assert not np.array_equal(first.series[name], other.series[name]), name


def test_run_reports_sane_values(seed0_runs) -> None:
    result, _ = seed0_runs
    series = result.series
    assert series["positions"].shape == (51, 12)
    assert series["estimates"].shape == (51, 12, 10)
    assert series["estimate_centralized"].shape == (51, 10)
    assert series["commands"].shape == (51, 12)
    assert np.all(np.isfinite(series["commands"]))
    np.testing.assert_allclose(series["t"], 0.1 * np.arange(51), rtol=0, atol=1e-12)
    assert 0 <= result.summary["solve_failures"] <= 12
    assert 0 < result.summary["consensus_spectral_radius"] < 1


def test_series_hold_every_metric(seed0_runs) -> None:
    result, _ = seed0_runs
    series = result.series
    for name in metrics.SERIES:
        assert name in series and len(series[name]) == 51, name
    for name in ("coef_rmse", "coef_rmse_observable", "flow_rmse_path", "flow_rmse"):
        assert series[name].shape == (51, 12), name
    for name in ("flow_rmse_zero", "flow_estimate_max", "coef_rmse_centralized",
                 "flow_rmse_path_centralized", "estimate_gap", "center_spread"):
        assert series[name].shape == (51,), name
    # the error of "no flow" is the RMS of the true flow: the same at every step
    assert np.all(series["flow_rmse_zero"] == series["flow_rmse_zero"][0])
    assert 0 < series["flow_rmse_zero"][0] < 0.5
    assert np.all(series["flow_estimate_max"][1:] <= 0.9 * 5 + 1e-12)
    # at step 0 nobody has measured: estimates and the maximum estimated flow are zero
    assert series["flow_estimate_max"][0] == 0.0
    # every row is measured in the subspace observed at the end: at step 0 (estimates
    # still zero) the error there is that of the prior, the same for every agent
    observed = series["coef_rmse_observable"]
    assert np.isfinite(observed).all()
    assert np.all(observed[0] == observed[0, 0]) and observed[0, 0] > observed[-1].max()
    assert np.isfinite(series["flow_rmse_path"]).all()
    final = result.summary["final"]
    assert len(final["flow_rmse_path"]) == 12
    assert set(result.summary["ratios"]) == {
        "coef_rmse_worst", "coef_rmse_observable_worst", "flow_rmse_path_worst",
        "flow_rmse_worst"}
    np.testing.assert_array_equal(series["true_coefficients"].shape, (10,))
    assert series["map_percent_error"].shape[1:] == (21, 21)


def test_summary_describes_the_run(seed0_runs) -> None:
    summary = seed0_runs[0].summary
    spec = spec_of(seed=0)
    assert summary["mode"] == "sim" and summary["complete"] is True
    assert summary["scenario"] == "fig2" and summary["agents"] == 12
    assert summary["basis"] == [2, 5] and summary["steps_done"] == 50
    assert summary["consensus"] == "pi" and summary["consensus_rounds"] == 10
    assert summary["messages_per_step"] == 48 * 10
    assert summary["edge_messages_delivered"] == 48 * 10 * 51
    assert summary["engine_kernel"] == "messages"
    assert summary["topology"] == spec.graph.name
    assert summary["config"] == spec.to_dict()
    assert "injected" not in summary  # no faults asked for
    central = load_spec("fig2", ["consensus.method=centralized"], duration=0.5)
    summary = run(central).summary
    assert summary["messages_per_step"] == 48 + 24 and summary["consensus_spectral_radius"] is None


def test_progress_and_observer_are_called() -> None:
    spec = load_spec("fig2", ["output.metrics_every=3"], duration=1.0)
    progress, observed = [], []
    result = run(spec, progress=lambda step, steps, latest: progress.append((step, steps)),
                 observer=lambda step, t, truth, agents, centralized, latest:
                 observed.append((step, t, agents.count, centralized.shape)))
    assert [step for step, _ in progress] == [0, 3, 6, 9, 10]
    assert all(steps == 10 for _, steps in progress)
    assert [o[0] for o in observed] == [0, 3, 6, 9, 10]
    assert observed[-1][1] == pytest.approx(1.0) and observed[-1][2:] == (12, (10,))
    assert len(result.series["t"]) == 5


# ------------------------------------------------------------------ truth


def test_truth_streams_are_independent_and_repeatable() -> None:
    draws = {name: stream_rng(3, name).random(4) for name in STREAMS}
    for name in STREAMS:
        np.testing.assert_array_equal(stream_rng(3, name).random(4), draws[name])
    assert len({tuple(v) for v in draws.values()}) == len(STREAMS)
    assert not np.array_equal(stream_rng(4, "noise").random(4), draws["noise"])


def test_truth_fixes_and_their_previous() -> None:
    spec = load_spec("fig2", ["world.sigma=0.05"], agents=4, duration=1.0)
    truth = Truth(spec, build_flow(spec))
    first = truth.fixes()
    assert isinstance(first, Fix) and first.previous_position is None and first.flow is None
    assert np.abs(first.position - truth.position).max() < 0.5
    truth.advance(np.full(4, 0.5))
    second = truth.fixes()
    np.testing.assert_array_equal(second.previous_position, first.position)
    np.testing.assert_array_equal(second.previous_heading, first.heading)
    np.testing.assert_allclose(second.heading, first.heading + 0.05)
    assert truth.time == pytest.approx(0.1)
    # the same seed starts from the same place, and the start is about the domain's centre
    again = Truth(spec, build_flow(spec))
    np.testing.assert_array_equal(again.fixes().position, first.position)


def test_truth_start_shapes() -> None:
    # the ratio method: no stability check of the PI consensus on a large ring
    disc = load_spec("fig2", ["world.start=disc", "world.start_spread=1.5",
                              "consensus.method=ratio"], agents=60)
    truth = Truth(disc, build_flow(disc))
    assert np.abs(truth.position - (5 + 5j)).max() <= 1.5
    wide = load_spec("fig2", ["world.start_spread=20.0", "consensus.method=ratio"], agents=60)
    truth = Truth(wide, build_flow(wide))
    x, y = truth.position.real, truth.position.imag
    assert x.min() >= 0 and x.max() <= 10 and y.min() >= 0 and y.max() <= 10
    assert (x == 0).any() and (y == 10).any()  # clipped into the domain


def test_direct_flow_sensor_readings() -> None:
    spec = load_spec("fig2", ["estimator.measurement=direct", "world.flow_sigma=0.001"],
                     duration=1.0)
    flow = build_flow(spec)
    truth = Truth(spec, flow)
    fix = truth.fixes()
    assert fix.flow is not None
    assert np.abs(fix.flow - flow.velocity(truth.position)).max() < 0.01
    result = run(spec)
    assert np.all(np.isfinite(result.series["estimates"]))
    assert result.summary["final"]["estimate_gap"] is not None


# ------------------------------------------------------------------ hand loop


def hand_loop(spec):
    """Every agent on its own (leading axis 1): the method's send and take with each
    agent's in-neighbours gathered in sorted slot order, then finish_step."""
    method, graph, count = spec.method, spec.graph, spec.agents
    neighbours = [list(nbrs) for nbrs in graph.in_neighbours]
    in_degree = [np.array([float(len(nbrs))]) for nbrs in neighbours]
    out_degree = [np.array([float(len(nbrs))]) for nbrs in graph.out_neighbours]

    def gathered(values, k):
        return np.stack([values[j][0] for j in neighbours[k]])[None]

    truth = Truth(spec, build_flow(spec))
    agents = [initial_state(spec, np.array([k]), len(neighbours[k])) for k in range(count)]
    estimates, commands = [], []
    for step in range(spec.steps + 1):
        fix = truth.fixes()
        previous = fix.previous_position is not None
        agents = [
            begin_step(spec, agents[k], step, Fix(
                fix.position[k:k + 1], fix.heading[k:k + 1],
                fix.previous_position[k:k + 1] if previous else None,
                fix.previous_heading[k:k + 1] if previous else None))
            for k in range(count)
        ]
        states = [a.consensus for a in agents]
        for rnd in range(method.rounds):
            sent = []
            for k in range(count):
                states[k], values = method.send(states[k], rnd, out_degree[k])
                sent.append(values)
            for k in range(count):
                width = len(neighbours[k])
                values = {name: gathered([s[name] for s in sent], k) for name in sent[0]}
                none = np.zeros((1, width), dtype=bool)
                received = Received(values, ~none, none, none, in_degree[k], out_degree[k])
                states[k] = method.take(states[k], rnd, received)
        centres = [a.centre for a in agents]
        finished = [
            finish_step(spec, replace(agents[k], consensus=states[k]),
                        sum_in_slot_order(gathered(centres, k)[..., None])[..., 0],
                        in_degree[k])
            for k in range(count)
        ]
        agents = [state for state, _ in finished]
        command = np.concatenate([u for _, u in finished])
        estimates.append(np.concatenate([a.estimate for a in agents]))
        commands.append(command)
        if step < spec.steps:
            truth.advance(command)
    return np.array(estimates), np.array(commands)


@pytest.mark.parametrize("method", ["pi", "ratio", "finite_time"])
def test_engine_equals_hand_loop_over_single_agents(method: str) -> None:
    spec = spec_of([f"consensus.method={method}"], duration=2.0, seed=3)
    result = run(spec)
    estimates, commands = hand_loop(spec)
    assert estimates.shape == result.series["estimates"].shape == (21, 12, 10)
    assert np.array_equal(result.series["estimates"], estimates)
    assert np.array_equal(result.series["commands"], commands)
    assert np.abs(commands).max() > 0


# ------------------------------------------------------------------ kernels and methods


@pytest.mark.parametrize("method", ["pi", "ratio", "finite_time", "centralized"])
def test_operator_kernel_equals_the_messages_up_to_rounding(method: str) -> None:
    messages = run(spec_of([f"consensus.method={method}"], duration=3.0))
    operator = run(spec_of([f"consensus.method={method}", "engine.kernel=operator"],
                           duration=3.0))
    assert operator.summary["engine_kernel"] == "operator"
    scale = np.abs(messages.series["estimates"]).max()
    np.testing.assert_allclose(operator.series["estimates"], messages.series["estimates"],
                               rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(operator.series["positions"], messages.series["positions"],
                               rtol=0, atol=1e-10)


@pytest.mark.parametrize("method", ["finite_time", "centralized"])
def test_exact_methods_equal_the_centralized_filter(method: str) -> None:
    result = run(spec_of([f"consensus.method={method}"], duration=3.0))
    gap = np.abs(result.series["estimates"] - result.series["estimate_centralized"][:, None])
    assert gap.max() < 1e-9 * np.abs(result.series["estimate_centralized"]).max()
    assert result.summary["final"]["estimate_gap"] < 1e-9
    ratios = result.summary["ratios"]
    assert ratios["coef_rmse_worst"] == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("method", ["pi", "ratio", "finite_time"])
def test_a_single_agent_runs(method: str) -> None:
    result = run(load_spec("fig2", [*EVERY_STEP, f"consensus.method={method}"], agents=1,
                           duration=1.0))
    assert result.series["positions"].shape == (11, 1)
    assert result.summary["messages_per_step"] == 0
    assert result.summary["edge_messages_delivered"] == 0
    assert np.all(np.isfinite(result.series["estimates"]))
    if method != "pi":  # the running totals' average is exact: alone, it is the centre
        np.testing.assert_allclose(result.series["estimates"][:, 0],
                                   result.series["estimate_centralized"], rtol=1e-9,
                                   atol=1e-12)


def test_fig3_runs() -> None:
    result = run(load_spec("fig3", EVERY_STEP, agents=4, duration=0.3))
    series = result.series
    assert series["estimates"].shape[1:] == (4, 100)
    # a Fourier flow is not in the span: no coefficient metrics
    assert np.isnan(series["coef_rmse"]).all() and "true_coefficients" not in series
    assert np.isfinite(series["flow_rmse"]).all()


# ------------------------------------------------------------------ refusals


def test_refuses_directed_ring_with_equal_gains() -> None:
    overrides = ["topology.kind=directed_ring", "formation.law=consensus",
                 "consensus.k_p=5", "consensus.k_i=5"]
    with pytest.raises(UnstableConsensusError, match="K_P"):
        spec_of(overrides)
    # the advice works: K_P = 4 K_I is accepted on the same graph
    spec = spec_of(["topology.kind=directed_ring", "formation.law=consensus",
                    "consensus.k_p=20", "consensus.k_i=5"], duration=1.0)
    summary = run(spec).summary
    assert summary["consensus_spectral_radius"] < 1


def test_refuses_too_strong_flow() -> None:
    spec = spec_of(["flow.max_speed=1.2"])
    with pytest.raises(FlowTooStrongError):
        build_flow(spec)
    with pytest.raises(FlowTooStrongError):
        run(spec)
    assert build_flow(spec_of(["flow.max_speed=0.9"])) is not None


def test_refuses_unknown_flow_keys() -> None:
    with pytest.raises(ConfigError, match="maxspeed"):
        run(spec_of(["flow.maxspeed=0.5"]))


def test_engine_refuses_wall_clock_faults() -> None:
    spec = spec_of(["faults.delay=0.01", "runtime.clock=realtime"])
    with pytest.raises(ConfigError, match="flowswarm demo --clock realtime"):
        check_engine(spec)
    with pytest.raises(ConfigError, match="wall-clock"):
        run(spec)
