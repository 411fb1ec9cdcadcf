"""Tests for agent.basis: the cosine basis of docs/method.md, section 4."""

from __future__ import annotations

import numpy as np
import pytest

from agent.basis import CosineBasis, flow_from_coefficients
from agent.errors import ConfigError
from agent.spec import load_spec

X, Y = 10.0, 7.0


def random_points(rng: np.random.Generator, count: int) -> np.ndarray:
    return rng.uniform(0.0, X, count) + 1j * rng.uniform(0.0, Y, count)


@pytest.mark.parametrize("first", [0, 1])
def test_values_match_formula_and_order(first: int) -> None:
    basis = CosineBasis(3, 4, width=X, height=Y, first_index=first)
    rng = np.random.default_rng(1)
    r = random_points(rng, 6)
    psi = basis.evaluate(r)
    assert psi.shape == (6, 12)
    assert basis.size == 12
    for p, point in enumerate(r):
        j = 0
        # n varies fastest: j = (m - first) * nbar + (n - first)
        for m in range(first, first + 3):
            for n in range(first, first + 4):
                expected = np.cos(np.pi * m * point.imag / Y) * np.cos(np.pi * n * point.real / X)
                assert psi[p, j] == pytest.approx(expected, rel=1e-13, abs=1e-14)
                j += 1


def test_ordering_n_fastest_is_distinguishable() -> None:
    # a point where varying n changes the value but varying m does not would not
    # distinguish the orders; use x-only and y-only dependence explicitly
    basis = CosineBasis(2, 3, width=X, height=Y)
    r = np.array([3.3 + 0.0j])  # y = 0: psi depends on n only
    psi = basis.evaluate(r)[0]
    cx = np.cos(np.pi * np.arange(3) * 3.3 / X)
    np.testing.assert_allclose(psi, np.concatenate([cx, cx]), rtol=1e-14)
    r = np.array([0.0 + 2.1j])  # x = 0: psi depends on m only
    psi = basis.evaluate(r)[0]
    cy = np.cos(np.pi * np.arange(2) * 2.1 / Y)
    np.testing.assert_allclose(psi, np.repeat(cy, 3), rtol=1e-14)


def test_first_index_zero_has_constant_mode_and_one_does_not() -> None:
    r = random_points(np.random.default_rng(2), 5)
    np.testing.assert_array_equal(CosineBasis(2, 2).evaluate(r)[:, 0], 1.0)
    assert not np.allclose(CosineBasis(2, 2, first_index=1).evaluate(r)[:, 0], 1.0)


def test_shapes_scalar_and_2d() -> None:
    basis = CosineBasis(2, 5, width=X, height=Y)
    assert basis.evaluate(1 + 2j).shape == (10,)
    grid = random_points(np.random.default_rng(3), 12).reshape(3, 4)
    psi = basis.evaluate(grid)
    assert psi.shape == (3, 4, 10)
    np.testing.assert_array_equal(psi[1, 2], basis.evaluate(grid[1, 2]))


@pytest.mark.parametrize("first", [0, 1])
def test_gradient_matches_central_differences(first: int) -> None:
    basis = CosineBasis(3, 4, width=X, height=Y, first_index=first)
    rng = np.random.default_rng(4)
    r = random_points(rng, 20)
    dx, dy = basis.gradient(r)
    step = 1e-5
    fd_x = (basis.evaluate(r + step) - basis.evaluate(r - step)) / (2 * step)
    fd_y = (basis.evaluate(r + 1j * step) - basis.evaluate(r - 1j * step)) / (2 * step)
    # the constant mode has an exactly zero gradient; compare with an absolute floor
    np.testing.assert_allclose(dx, fd_x, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(dy, fd_y, rtol=1e-6, atol=1e-9)
    # the gradient is not trivially zero
    assert np.abs(dx).max() > 0.1 and np.abs(dy).max() > 0.1


@pytest.mark.parametrize("first", [0, 1])
def test_gradient_formula(first: int) -> None:
    basis = CosineBasis(2, 3, width=X, height=Y, first_index=first)
    point = 2.7 + 4.1j
    dx, dy = basis.gradient(point)
    j = 0
    for m in range(first, first + 2):
        for n in range(first, first + 3):
            ex = -(np.pi * n / X) * np.cos(np.pi * m * point.imag / Y) * np.sin(
                np.pi * n * point.real / X
            )
            ey = -(np.pi * m / Y) * np.sin(np.pi * m * point.imag / Y) * np.cos(
                np.pi * n * point.real / X
            )
            assert dx[j] == pytest.approx(ex, rel=1e-13, abs=1e-15)
            assert dy[j] == pytest.approx(ey, rel=1e-13, abs=1e-15)
            j += 1


def test_evaluate_with_gradient_equals_separate_calls() -> None:
    basis = CosineBasis(4, 3, width=X, height=Y, first_index=1)
    r = random_points(np.random.default_rng(5), 8).reshape(2, 4)
    psi, dx, dy = basis.evaluate_with_gradient(r)
    gx, gy = basis.gradient(r)
    np.testing.assert_array_equal(psi, basis.evaluate(r))
    np.testing.assert_array_equal(dx, gx)
    np.testing.assert_array_equal(dy, gy)


def test_flow_from_coefficients() -> None:
    basis = CosineBasis(2, 3)
    rng = np.random.default_rng(6)
    a = rng.standard_normal(6) + 1j * rng.standard_normal(6)
    r = random_points(rng, 4)
    psi = basis.evaluate(r)
    np.testing.assert_allclose(flow_from_coefficients(psi, a), psi @ a, rtol=1e-13)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"mbar": 0, "nbar": 3},
        {"mbar": 3, "nbar": 0},
        {"mbar": 2, "nbar": 2, "first_index": 2},
        {"mbar": 2, "nbar": 2, "first_index": -1},
        {"mbar": 2.0, "nbar": 2},
        {"mbar": True, "nbar": 2},
        {"mbar": 2, "nbar": 2, "width": 0.0},
        {"mbar": 2, "nbar": 2, "height": float("nan")},
    ],
)
def test_config_errors(kwargs: dict) -> None:
    with pytest.raises(ConfigError):
        CosineBasis(**kwargs)


def test_the_run_description_builds_its_basis() -> None:
    spec = load_spec("fig2", ["domain.width=12.0", "domain.height=8.0", "basis.first_index=1"])
    basis = spec.basis
    assert isinstance(basis, CosineBasis)
    assert (basis.mbar, basis.nbar, basis.width, basis.height, basis.first_index) == (
        2, 5, 12.0, 8.0, 1)
    assert spec.basis is basis  # built once
    assert spec.layout.size == basis.size == 10
    assert (load_spec("fig3").basis.mbar, load_spec("fig3").basis.nbar) == (10, 10)
    with pytest.raises(ConfigError, match=r"basis\.mbar must be >= 1"):
        load_spec("fig2", ["basis.mbar=0"])
    with pytest.raises(ConfigError, match=r"basis\.first_index must be <= 1"):
        load_spec("fig2", ["basis.first_index=2"])
