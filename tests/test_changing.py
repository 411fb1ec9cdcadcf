"""Flows that change in time (simworld.changing) and the filter that forgets
(estimator.half_life): the truth integrated with time, metrics against the truth of their
own time, and the discount's linearity (finite_time still equals the centralized filter)."""

from __future__ import annotations

import numpy as np
import pytest

from agent.basis import CosineBasis
from agent.errors import ConfigError, FlowTooStrongError
from agent.information import CentralizedFilter
from agent.spec import load_spec
from simworld.changing import ChangingFlow, Rotated, with_changes
from simworld.dynamics import step_vehicles
from simworld.engine import run
from simworld.flowfields import DoubleGyre, UniformFlow, random_basis_flow
from simworld.truth import build_flow

X = Y = 10.0


def test_rk4_takes_a_drifting_flow_at_its_stage_times() -> None:
    """A uniform current whose strength drifts linearly, a vehicle flying straight:
    ``r(t) = r0 + e^{i theta} t + v (a t + (b - a) t^2 / (2 T))``, a polynomial RK4
    integrates exactly. A step that ignored time would be off by ``(b - a) v t^2 / 2T``."""
    v, a, b, duration = 0.3 - 0.2j, 1.0, 0.4, 20.0
    flow = ChangingFlow(UniformFlow(v), duration, strength=(a, b))
    r, theta = np.array([1 + 1j, 4 + 2j]), np.array([0.5, -1.0])
    dt, t = 0.1, 0.0
    for _ in range(150):
        r, theta = step_vehicles(r, theta, 0.0, dt, flow, t)
        t += dt
    start = np.array([1 + 1j, 4 + 2j])
    exact = start + np.exp(1j * np.array([0.5, -1.0])) * t + v * (a * t + (b - a) * t**2
                                                                   / (2 * duration))
    np.testing.assert_allclose(r, exact, rtol=0, atol=1e-12)


def test_a_turn_turns_the_flow_and_its_coefficients_from_its_time_on() -> None:
    basis = CosineBasis(2, 5, X, Y)
    base = random_basis_flow(basis, np.random.default_rng(0))
    flow = ChangingFlow(base, 150.0, turn_at=75.0, turn_degrees=90.0)
    r = np.array([2 + 3j, 7 + 1j])
    assert flow.changes and flow.in_span
    np.testing.assert_array_equal(flow.at(74.9).velocity(r), base.velocity(r))
    np.testing.assert_allclose(flow.at(75.0).velocity(r), 1j * base.velocity(r), rtol=1e-15)
    np.testing.assert_allclose(flow.at(80.0).coefficients, 1j * base.coefficients, rtol=1e-15)
    turned = Rotated(base, np.pi / 2)
    f_x, f_y = turned.jacobian(r)
    np.testing.assert_allclose(f_x, 1j * base.jacobian(r)[0], rtol=1e-15)
    np.testing.assert_allclose(f_y, 1j * base.jacobian(r)[1], rtol=1e-15)


def test_the_periodic_gyre_is_divergence_free_and_its_jacobian_is_right() -> None:
    gyre = DoubleGyre(0.3, X, Y, epsilon=0.25, period=10.0)
    assert gyre.changes
    rng = np.random.default_rng(2)
    r = rng.uniform(0, X, 40) + 1j * rng.uniform(0, Y, 40)
    for t in (0.0, 2.5, 7.0):
        now = gyre.at(t)
        f_x, f_y = now.jacobian(r)
        h = 1e-6
        fd_x = (now.velocity(r + h) - now.velocity(r - h)) / (2 * h)
        fd_y = (now.velocity(r + 1j * h) - now.velocity(r - 1j * h)) / (2 * h)
        np.testing.assert_allclose(f_x, fd_x, atol=1e-7)
        np.testing.assert_allclose(f_y, fd_y, atol=1e-7)
        np.testing.assert_allclose(f_x.real + f_y.imag, 0.0, atol=1e-12)  # u_x + v_y
    # the boundary sways: a quarter period on, the flow is not the steady one
    assert np.abs(gyre.at(2.5).velocity(r) - DoubleGyre(0.3, X, Y).velocity(r)).max() > 1e-2
    # epsilon = 0 is the steady gyre, to the bit
    np.testing.assert_array_equal(DoubleGyre(0.3, X, Y, 0.0).at(3.0).velocity(r),
                                  DoubleGyre(0.3, X, Y).velocity(r))


@pytest.mark.parametrize("section, match", [
    ({"turn": {"at": 10.0}}, "flow.turn"),
    ({"turn": {"at": -1.0, "degrees": 90.0}}, "flow.turn"),
    ({"turn": [75, 90]}, "flow.turn"),
    ({"strength": [1.0]}, "flow.strength"),
    ({"strength": [1.0, -0.5]}, "flow.strength"),
    ({"strength": "1 to 2"}, "flow.strength"),
])
def test_a_malformed_change_is_refused_naming_the_key(section: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        with_changes(UniformFlow(0.3), section, 150.0, X, Y)


def test_a_flow_too_strong_at_the_end_of_its_drift_is_refused() -> None:
    # the refusal names the key, the time, and the largest strength that flies
    with pytest.raises(FlowTooStrongError,
                       match=r"flow.strength = \[1.0, 2.5\]: at t = 150 s .* below 2\b"):
        with_changes(UniformFlow(0.5), {"strength": [1.0, 2.5]}, 150.0, X, Y)
    with pytest.raises(ConfigError, match="flow.turn"):  # as the world and the sim build it
        build_flow(load_spec("fig2", ["flow.turn={at=1.0}"]))


def test_the_turn_preset_records_its_truth_per_row_and_compares_at_the_end() -> None:
    spec = load_spec("fig2-turn", ["flow.turn={at=2.0,degrees=90.0}", "output.metrics_every=5"],
                     duration=4.0)
    result = run(spec)
    truth = result.series["true_coefficients"]
    rows = len(result.series["t"])
    assert truth.shape == (rows, spec.basis.size)
    flow = build_flow(spec)
    np.testing.assert_allclose(truth[0], flow.at(0.0).coefficients)
    np.testing.assert_allclose(truth[-1], 1j * flow.at(0.0).coefficients, rtol=1e-14)
    final = result.series["estimates"][-1]
    expected = np.sqrt(np.mean(np.abs(final - truth[-1]) ** 2, axis=1))
    np.testing.assert_allclose(result.summary["final"]["coef_rmse"], expected, rtol=1e-9)


def test_forgetting_keeps_finite_time_equal_to_the_centralized_filter() -> None:
    spec = load_spec("fig2-turn", ["consensus.method=finite_time", "output.metrics_every=10"],
                     duration=20.0)
    assert spec.discount == pytest.approx(2 ** (-0.1 / 5.0))
    summary = run(spec).summary
    assert summary["final"]["estimate_gap"] < 1e-9
    assert summary["ratios"]["flow_rmse_path_worst"] == pytest.approx(1.0, abs=1e-6)


def test_half_life_off_is_the_run_without_the_key_to_the_bit() -> None:
    plain = run(load_spec("fig2", ["output.metrics_every=10"], duration=5.0))
    off = run(load_spec("fig2", ["output.metrics_every=10", "estimator.half_life=0"],
                        duration=5.0))
    for name in ("estimates", "positions", "estimate_centralized"):
        np.testing.assert_array_equal(plain.series[name], off.series[name])


def test_forgetting_relearns_a_turned_flow_where_the_note_filter_does_not() -> None:
    overrides = ["flow.turn={at=10.0,degrees=90.0}", "output.metrics_every=10"]
    forgets = run(load_spec("fig2-turn", overrides, duration=30.0)).summary
    static = run(load_spec("fig2-turn", [*overrides, "estimator.half_life=0"],
                           duration=30.0)).summary
    forgetting = max(forgets["final"]["flow_rmse_path"])
    note = max(static["final"]["flow_rmse_path"])
    assert forgetting < note / 3, (forgetting, note)


def test_the_centralized_discount_keeps_the_prior_whole() -> None:
    spec = load_spec("fig2")
    central = CentralizedFilter.start(spec.layout, spec.prior_information)
    rows = np.random.default_rng(0).normal(size=(3, spec.layout.channels))
    grown = central.update(rows)
    assert central.discounted(1.0, spec.prior_information) is central
    half = grown.discounted(0.5, spec.prior_information)
    prior = spec.prior_information * np.eye(spec.basis.size)
    np.testing.assert_allclose(half.information - prior, 0.5 * (grown.information - prior))
    np.testing.assert_allclose(half.vector, 0.5 * grown.vector)
    forgotten = grown.discounted(0.0, spec.prior_information)
    np.testing.assert_allclose(forgotten.information, prior)


def test_a_half_life_is_refused_with_flooding_and_below_zero() -> None:
    with pytest.raises(ConfigError, match="half_life"):
        load_spec("fig2", ["consensus.method=flooding", "estimator.half_life=5"])
    with pytest.raises(ConfigError, match="half_life"):
        load_spec("fig2", ["estimator.half_life=-1"])


def test_a_refused_flow_leaves_the_earlier_run_where_it_was(tmp_path, capsys):
    """flowswarm sim refuses a malformed change before it touches OUT: the earlier run in
    it is not moved aside (twice over, it would be gone)."""
    from flowswarm.cli import main

    out = tmp_path / "run"
    assert main(["sim", "--scenario", "fig2", "--duration", "1", "--out", str(out),
                 "--quiet"]) == 0
    before = (out / "summary.json").read_bytes()
    for _ in range(2):
        assert main(["sim", "--scenario", "fig2", "--duration", "1", "--out", str(out),
                     "--quiet", "--set", "flow.turn={at=-3,degrees=90}"]) == 2
    assert "flow.turn" in capsys.readouterr().err
    assert (out / "summary.json").read_bytes() == before
    assert not (tmp_path / "run.previous").exists()




def test_the_observed_subspace_errors_use_the_subspace_of_the_end_on_every_row() -> None:
    """In the subspace observed at the end, the worst agent's curve has no jump where a
    direction crosses the threshold (each row's own subspace jumped 3.0x from one row
    to the next at t = 62.5 s on fig2 seed 1; now at most 1.04x after t = 20 s), and
    its last row is final's value."""
    result = run(load_spec("fig2", seed=1))
    series, final = result.series, result.summary["final"]
    np.testing.assert_allclose(series["coef_rmse_observable"][-1],
                               final["coef_rmse_observable"], rtol=1e-12)
    worst = series["coef_rmse_observable"].max(axis=1)
    later = series["t"] >= 20.0
    steps = worst[later][1:] / worst[later][:-1]
    assert 1 / 1.2 < steps.min() and steps.max() < 1.2
