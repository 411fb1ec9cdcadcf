"""Tests for simworld.dynamics: exactness, RK4 order, GPS noise and determinism."""

from __future__ import annotations

import numpy as np
import pytest

from agent.errors import ConfigError
from simworld.dynamics import (
    heading_displacement,
    inertial_velocity,
    initial_conditions,
    measure_positions,
    step_vehicles,
)
from simworld.flowfields import DoubleGyre, LambOseenVortex, UniformFlow, random_fourier_flow

ZERO = UniformFlow(0j)


def run(r, theta, u, dt, steps, flow):
    for _ in range(steps):
        r, theta = step_vehicles(r, theta, u, dt, flow)
    return r, theta


@pytest.mark.parametrize("omega0", [1.0, -0.5, 2.0])
def test_zero_flow_circle(omega0: float) -> None:
    r0 = np.array([5 + 5j, 2 + 1j, 7 + 3j])
    th0 = np.array([0.0, 1.0, 4.0])
    # centre c = r + (i / omega0) e^{i theta}; gamma = theta in zero flow (docs/method.md, 3)
    centre = r0 + 1j / omega0 * np.exp(1j * th0)
    r, theta = r0, th0
    for _ in range(100):
        r, theta = step_vehicles(r, theta, omega0, 0.1, ZERO)
        assert np.all(np.abs(np.abs(r - centre) - 1 / abs(omega0)) < 1e-8)
    np.testing.assert_allclose(theta, th0 + omega0 * 10.0, rtol=0, atol=1e-12)
    exact = centre - 1j / omega0 * np.exp(1j * theta)
    assert np.abs(r - exact).max() < 1e-8


def test_uniform_flow_displacement_exact() -> None:
    flow = UniformFlow(0.3 - 0.2j)
    r0 = np.array([1 + 1j, 4 + 2j])
    th0 = np.array([0.5, -1.0])
    u = np.array([0.7, 0.0])
    dt, steps = 0.1, 50
    r, _ = run(r0, th0, u, dt, steps, flow)
    T = dt * steps
    heading = np.where(
        u != 0,
        np.exp(1j * th0) * (np.exp(1j * u * T) - 1) / (1j * np.where(u != 0, u, 1)),
        T * np.exp(1j * th0),
    )
    np.testing.assert_allclose(r, r0 + heading + flow.value * T, rtol=0, atol=1e-12)


def test_heading_displacement_limit() -> None:
    np.testing.assert_allclose(heading_displacement(0.3, 0.0, 2.0), 2 * np.exp(0.3j))
    u = 1e-9
    np.testing.assert_allclose(
        heading_displacement(0.3, u, 2.0), 2 * np.exp(0.3j + 1j * u), rtol=1e-12
    )


@pytest.mark.parametrize(
    "flow",
    [
        DoubleGyre(1.0, 10.0, 10.0),
        LambOseenVortex(5 + 5j, 1.5, 0.6),
        random_fourier_flow(10.0, 10.0, np.random.default_rng(4), max_speed=0.6),
    ],
    ids=lambda f: f.name,
)
def test_rk4_fourth_order(flow) -> None:
    r0 = np.array([4.0 + 4.5j, 6.0 + 3.0j])
    th0 = np.array([0.3, 2.0])
    u = np.array([0.8, -1.2])
    T = 2.0
    ref, _ = run(r0, th0, u, T / 640, 640, flow)
    errs = [np.abs(run(r0, th0, u, T / n, n, flow)[0] - ref).max() for n in (10, 20, 40)]
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    assert errs[0] > 1e-9  # the flow really matters
    assert np.all((ratios > 12) & (ratios < 20)), ratios


def test_theta_exact_under_hold() -> None:
    flow = DoubleGyre(0.5, 10.0, 10.0)
    _, theta = step_vehicles(np.array([5 + 5j]), np.array([1.0]), np.array([0.4]), 0.25, flow)
    np.testing.assert_allclose(theta, [1.1])


def test_inertial_velocity() -> None:
    flow = UniformFlow(0.2 + 0.1j)
    v = inertial_velocity(np.array([1 + 1j, 2j]), np.array([0.0, np.pi / 2]), flow)
    np.testing.assert_allclose(v, [1.2 + 0.1j, 0.2 + 1.1j])


def test_gps_noise_statistics() -> None:
    sigma = 0.01
    r = np.full(20000, 5 + 5j)
    g = measure_positions(r, sigma, np.random.default_rng(11)) - r
    assert abs(g.real.std() / sigma - 1) < 0.05
    assert abs(g.imag.std() / sigma - 1) < 0.05
    assert abs(g.real.mean()) < 5 * sigma / np.sqrt(r.size)
    assert abs(g.imag.mean()) < 5 * sigma / np.sqrt(r.size)
    assert abs(np.corrcoef(g.real, g.imag)[0, 1]) < 0.05
    # E|g|^2 = 2 sigma^2
    assert abs(np.mean(np.abs(g) ** 2) / (2 * sigma**2) - 1) < 0.05
    with pytest.raises(ConfigError):
        measure_positions(r, -1.0, np.random.default_rng(0))


def test_initial_conditions() -> None:
    r, theta = initial_conditions(5000, np.random.default_rng(3), 5 + 5j, spread=1.5)
    assert r.shape == theta.shape == (5000,)
    assert np.all(np.abs(r - (5 + 5j)) <= 1.5)
    assert np.all((theta >= 0) & (theta < 2 * np.pi))
    # uniform over the area: half of the points inside radius 1.5 / sqrt(2)
    inner = np.mean(np.abs(r - (5 + 5j)) < 1.5 / np.sqrt(2))
    assert abs(inner - 0.5) < 0.03
    assert abs(theta.mean() - np.pi) < 0.1


def test_determinism() -> None:
    def world(seed: int) -> tuple[np.ndarray, np.ndarray]:
        rng = np.random.default_rng(seed)
        flow = random_fourier_flow(10.0, 10.0, rng)
        r, theta = initial_conditions(12, rng, 5 + 5j)
        fixes = []
        for _ in range(10):
            r, theta = step_vehicles(r, theta, 1.0, 0.1, flow)
            fixes.append(measure_positions(r, 0.01, rng))
        return np.array(fixes), theta

    a, ta = world(42)
    b, tb = world(42)
    c, _ = world(43)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ta, tb)
    assert not np.allclose(a, c)


def test_bad_dt() -> None:
    with pytest.raises(ConfigError):
        step_vehicles(np.array([0j]), np.array([0.0]), 0.0, 0.0, ZERO)


def test_initial_conditions_draw_order() -> None:
    # disc: one rng.random((3, n)) call
    w = np.random.default_rng(8).random((3, 6))
    r, theta = initial_conditions(6, np.random.default_rng(8), 5 + 5j, 2.0, shape="disc")
    np.testing.assert_allclose(r, 5 + 5j + 2.0 * np.sqrt(w[0]) * np.exp(2j * np.pi * w[1]),
                               rtol=1e-15)
    np.testing.assert_allclose(theta, 2 * np.pi * w[2], rtol=1e-15)
    # gaussian: one standard_normal((2, n)) call, then one random(n) call
    rng = np.random.default_rng(9)
    offsets, w = rng.standard_normal((2, 6)), rng.random(6)
    r, theta = initial_conditions(6, np.random.default_rng(9), 5 + 5j, 0.5, shape="gaussian")
    np.testing.assert_allclose(r, 5 + 5j + 0.5 * (offsets[0] + 1j * offsets[1]), rtol=1e-15)
    np.testing.assert_allclose(theta, 2 * np.pi * w, rtol=1e-15)


def test_gaussian_start_statistics_and_bounds() -> None:
    r, theta = initial_conditions(20000, np.random.default_rng(10), 5 + 4j, spread=1.5,
                                  shape="gaussian")
    assert abs(r.real.mean() - 5) < 0.05 and abs(r.imag.mean() - 4) < 0.05
    assert abs(r.real.std() / 1.5 - 1) < 0.03 and abs(r.imag.std() / 1.5 - 1) < 0.03
    assert np.all((theta >= 0) & (theta < 2 * np.pi))
    # clipped into the domain [0, X] x [0, Y]: the points outside land on its edges
    wide, _ = initial_conditions(2000, np.random.default_rng(10), 5 + 4j, spread=6.0,
                                 shape="gaussian", bounds=(10.0, 8.0))
    assert wide.real.min() == 0.0 and wide.real.max() == 10.0
    assert wide.imag.min() == 0.0 and wide.imag.max() == 8.0
    inside, _ = initial_conditions(2000, np.random.default_rng(10), 5 + 4j, spread=6.0,
                                   shape="gaussian")
    assert inside.real.min() < 0  # without bounds nothing is clipped
    np.testing.assert_array_equal(np.clip(inside.real, 0, 10), wide.real)


def test_initial_conditions_refusals() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ConfigError, match="'gaussian' or 'disc'"):
        initial_conditions(3, rng, 5 + 5j, 1.0, shape="ring")
    for n in (0, -1, 2.0, True):
        with pytest.raises(ConfigError, match="number of agents"):
            initial_conditions(n, rng, 5 + 5j)
    for spread in (-1.0, float("nan"), "wide"):
        with pytest.raises(ConfigError, match="spread"):
            initial_conditions(3, rng, 5 + 5j, spread)


def test_gps_noise_per_vehicle() -> None:
    sigma = np.array([0.0, 0.01, 0.1])
    r = np.full((4000, 3), 5 + 5j)
    g = measure_positions(r, sigma, np.random.default_rng(12)) - r
    assert np.all(g[:, 0] == 0)  # a perfect GPS
    for k in (1, 2):
        assert abs(g[:, k].real.std() / sigma[k] - 1) < 0.05
        assert abs(g[:, k].imag.std() / sigma[k] - 1) < 0.05
    # one draw for all, whatever sigma: the stream does not depend on it
    one = measure_positions(r, 0.01, np.random.default_rng(12)) - r
    np.testing.assert_allclose(g[:, 1], one[:, 1], rtol=1e-14)
    for bad in (np.array([0.01, -0.01, 0.0]), np.array([np.nan, 0, 0]), "0.01", None):
        with pytest.raises(ConfigError):
            measure_positions(r, bad, np.random.default_rng(0))
