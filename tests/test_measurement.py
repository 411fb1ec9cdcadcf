"""Tests for agent.measurement: flow measurements from two fixes (docs/method.md, section 5)."""

from __future__ import annotations

import numpy as np
import pytest

from agent.basis import CosineBasis
from agent.errors import ConfigError
from agent.measurement import (
    flow_measurement,
    heading_integral_factor,
    measurement_variance,
    wrap_angle,
)
from simworld.dynamics import measure_positions, step_vehicles
from simworld.flowfields import UniformFlow, random_basis_flow

UNIFORM = UniformFlow(0.3 - 0.2j)
BASIS_FLOW = random_basis_flow(CosineBasis(2, 5), np.random.default_rng(11), max_speed=0.5)


def start(count: int = 40, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    r = rng.uniform(2, 8, count) + 1j * rng.uniform(2, 8, count)
    # unwrapped headings, some far from [-pi, pi)
    theta = rng.uniform(-20.0, 20.0, count)
    return r, theta


def measure(flow, u, dt, method, seed=0):
    r0, th0 = start(seed=seed)
    r1, th1 = step_vehicles(r0, th0, u, dt, flow)
    ftilde, where = flow_measurement(r0, r1, th0, th1, dt, method)
    return ftilde, where, (r0, th0, r1, th1)


# ------------------------------------------------------------------ exact method


@pytest.mark.parametrize("u", [1.0, -1.0, 0.3])
def test_exact_method_in_uniform_flow_is_exact(u: float) -> None:
    ftilde, where, (r0, _, r1, _) = measure(UNIFORM, u, 0.1, "exact")
    np.testing.assert_allclose(ftilde, UNIFORM.value, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(where, 0.5 * (r0 + r1))


@pytest.mark.parametrize("u", [1.0, -1.0])
def test_exact_method_recovers_varying_flow_at_midpoint(u: float) -> None:
    errors = []
    for dt in (0.02, 0.01):
        ftilde, where, _ = measure(BASIS_FLOW, u, dt, "exact")
        errors.append(np.abs(ftilde - BASIS_FLOW.velocity(where)).max())
    assert errors[1] < 5e-6
    # second order in dt: halving the step quarters the error (not a fluke of one step)
    assert 3.0 < errors[0] / errors[1] < 5.0
    # and at the run's dt = 0.1 still far below the paper method's bias
    ftilde, where, _ = measure(BASIS_FLOW, u, 0.1, "exact")
    assert np.abs(ftilde - BASIS_FLOW.velocity(where)).max() < 1e-3


# ------------------------------------------------------------------ paper method


@pytest.mark.parametrize("u", [1.0, -1.0, 2.0])
def test_paper_method_bias_is_half_turn_across_heading(u: float) -> None:
    dt = 0.1
    ftilde, where, (r0, th0, r1, th1) = measure(UNIFORM, u, dt, "paper")
    np.testing.assert_array_equal(where, r1)
    bias = ftilde - UNIFORM.value
    np.testing.assert_allclose(np.abs(bias), abs(u) * dt / 2, rtol=0.2)
    # across the heading (at mid-step), with the sign of the turn: bias ~ -i (u dt / 2) e^{i theta}
    across = 1j * np.exp(1j * 0.5 * (th0 + th1))
    across_part = (np.conj(across) * bias).real
    along_part = (np.conj(np.exp(1j * 0.5 * (th0 + th1))) * bias).real
    np.testing.assert_allclose(across_part, -u * dt / 2, rtol=0.2)
    assert np.abs(along_part).max() < 0.2 * abs(u) * dt / 2


def test_paper_method_bias_in_varying_flow() -> None:
    dt = 0.1
    ftilde, _, (r0, th0, r1, th1) = measure(BASIS_FLOW, 1.0, dt, "paper")
    bias = ftilde - BASIS_FLOW.velocity(0.5 * (r0 + r1))
    np.testing.assert_allclose(np.abs(bias), dt / 2, rtol=0.2)
    exact, where, _ = measure(BASIS_FLOW, 1.0, dt, "exact")
    assert np.abs(exact - BASIS_FLOW.velocity(where)).max() < 0.05 * np.abs(bias).min()


@pytest.mark.parametrize("flow", [UNIFORM, BASIS_FLOW], ids=["uniform", "basis"])
def test_methods_agree_without_turning(flow) -> None:
    ftilde_exact, where_exact, (r0, _, r1, _) = measure(flow, 0.0, 0.1, "exact")
    ftilde_paper, where_paper, _ = measure(flow, 0.0, 0.1, "paper")
    np.testing.assert_allclose(ftilde_exact, ftilde_paper, rtol=0, atol=1e-13)
    np.testing.assert_array_equal(where_paper, r1)
    np.testing.assert_array_equal(where_exact, 0.5 * (r0 + r1))
    if flow is UNIFORM:
        np.testing.assert_allclose(ftilde_paper, flow.value, rtol=0, atol=1e-12)


def test_unknown_method() -> None:
    with pytest.raises(ConfigError, match="measurement method"):
        flow_measurement(np.zeros(1, complex), np.ones(1, complex), np.zeros(1), np.zeros(1),
                         0.1, "midpoint")


# ------------------------------------------------------------------ helpers


def test_heading_integral_factor_across_switch() -> None:
    x = np.array([0.0, 1e-8, 1e-5, 5e-4, 9.99e-4, 9.9999e-4, 1e-3, 1.00001e-3, 1.01e-3, 1e-2,
                  0.1, 1.0, 3.0])
    x = np.concatenate([x, -x[1:]])
    # e^{ix/2} sin(x/2) / (x/2): the same function without cancellation
    reference = np.exp(0.5j * x) * np.sinc(x / (2 * np.pi))
    got = heading_integral_factor(x)
    np.testing.assert_allclose(got, reference, rtol=2e-13, atol=0)
    assert got[0] == 1.0
    # closed form on both sides of the switch
    for value in (9.99e-4, 1.01e-3, 0.5):
        closed = (np.exp(1j * value) - 1) / (1j * value)
        assert abs(heading_integral_factor(value) - closed) < 2e-13
    # continuity across the switch
    below, above = heading_integral_factor(np.array([np.nextafter(1e-3, 0), 1e-3]))
    assert abs(below - above) < 3e-14


def test_heading_integral_factor_series_accuracy_below_switch() -> None:
    # the series must carry enough terms: 1 + ix/2 - x^2/6 - ix^3/24 alone is off by
    # x^4/120 = 8.3e-15 at the switch
    x = np.array([9.99e-4, -9.99e-4, 8e-4])
    reference = np.exp(0.5j * x) * np.sinc(x / (2 * np.pi))
    error = np.abs(heading_integral_factor(x) - reference)
    assert error.max() < 1e-15


def test_heading_integral_factor_is_the_heading_integral() -> None:
    # (1/dt) int_0^dt e^{i u s} ds = phi(u dt), by fine trapezoidal quadrature
    u, dt = 1.3, 0.1
    s = np.linspace(0, dt, 20001)
    values = np.exp(1j * u * s)
    integral = np.sum(0.5 * (values[1:] + values[:-1]) * np.diff(s)) / dt
    assert abs(heading_integral_factor(u * dt) - integral) < 1e-10


def test_wrap_angle() -> None:
    angles = np.array([0.0, np.pi, -np.pi, 3 * np.pi / 2, -7.0, 40.0])
    wrapped = wrap_angle(angles)
    assert np.all(wrapped >= -np.pi) and np.all(wrapped < np.pi)
    np.testing.assert_allclose(np.exp(1j * wrapped), np.exp(1j * angles), atol=1e-13)


def test_measurement_variance_formula_and_monte_carlo() -> None:
    assert measurement_variance(0.01, 0.1) == pytest.approx(2e-2, rel=1e-14)
    assert measurement_variance(0.5, 2.0) == pytest.approx(0.125, rel=1e-14)
    sigma, dt, count = 0.01, 0.1, 200_000
    rng = np.random.default_rng(12)
    r0 = np.full(count, 5 + 5j)
    th0 = np.zeros(count)
    r1, th1 = step_vehicles(r0, th0, 0.5, dt, UNIFORM)
    noisy0 = measure_positions(r0, sigma, rng)
    noisy1 = measure_positions(r1, sigma, rng)
    ftilde, _ = flow_measurement(noisy0, noisy1, th0, th1, dt, "exact")
    error = ftilde - UNIFORM.value
    R = measurement_variance(sigma, dt)
    assert np.var(error.real) == pytest.approx(R, rel=0.03)
    assert np.var(error.imag) == pytest.approx(R, rel=0.03)
    assert abs(np.mean(error)) < 5 * np.sqrt(R / count)


def test_per_agent_elapsed_time_and_variance() -> None:
    """A step's measurements may span different times per agent (a missed fix), and
    each vehicle has its own GPS noise (``world.sigma`` per agent)."""
    r0, th0 = start(count=3, seed=2)
    elapsed = np.array([0.1, 0.2, 0.3])
    r1, th1 = np.empty(3, complex), np.empty(3)
    for k in range(3):
        r1[k], th1[k] = (v[0] for v in step_vehicles(r0[k:k + 1], th0[k:k + 1], 0.8,
                                                     float(elapsed[k]), UNIFORM))
    ftilde, where = flow_measurement(r0, r1, th0, th1, elapsed, "exact")
    np.testing.assert_allclose(ftilde, UNIFORM.value, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(where, 0.5 * (r0 + r1))
    sigma = np.array([0.01, 0.02, 0.04])
    np.testing.assert_allclose(measurement_variance(sigma, 0.1), 2 * sigma**2 / 0.01,
                               rtol=1e-14)
    for k in range(3):
        assert measurement_variance(sigma, 0.1)[k] == measurement_variance(float(sigma[k]), 0.1)
