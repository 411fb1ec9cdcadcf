"""Tests for agent.information: the information filter of docs/method.md, section 6."""

from __future__ import annotations

import numpy as np
import pytest

from agent.basis import CosineBasis
from agent.errors import EstimateError, ShapeError
from agent.information import (
    CentralizedFilter,
    ChannelLayout,
    accumulate,
    floor_eigenvalues,
    measurement_channels,
    pack_upper,
    prior,
    solve,
    split_channels,
    unpack_upper,
)
from agent.spec import load_spec

BASIS = CosineBasis(2, 5)


def random_symmetric(rng: np.random.Generator, size: int, leading=()) -> np.ndarray:
    a = rng.standard_normal((*leading, size, size))
    return a + np.swapaxes(a, -1, -2)


def random_spd(rng: np.random.Generator, size: int, leading=()) -> np.ndarray:
    a = rng.standard_normal((*leading, size, size))
    return a @ np.swapaxes(a, -1, -2) + size * np.eye(size)


def measurements(rng: np.random.Generator, count: int, leading=()):
    r = rng.uniform(0, 10, (*leading, count)) + 1j * rng.uniform(0, 10, (*leading, count))
    psi = BASIS.evaluate(r)
    truth = rng.standard_normal(BASIS.size) + 1j * rng.standard_normal(BASIS.size)
    noise = 0.3 * (rng.standard_normal(r.shape) + 1j * rng.standard_normal(r.shape))
    ftilde = psi @ truth + noise
    return psi, ftilde, truth


# ------------------------------------------------------------------ packing


def test_pack_unpack_round_trip() -> None:
    rng = np.random.default_rng(0)
    for size in (1, 4, 10):
        m = random_symmetric(rng, size, (3, 2))
        packed = pack_upper(m)
        assert packed.shape == (3, 2, size * (size + 1) // 2)
        np.testing.assert_array_equal(unpack_upper(packed, size), m)
        # and the other way: any packed vector survives unpack -> pack
        vec = rng.standard_normal(size * (size + 1) // 2)
        np.testing.assert_array_equal(pack_upper(unpack_upper(vec, size)), vec)


def test_pack_is_row_major_upper_triangle() -> None:
    m = np.arange(9.0).reshape(3, 3)
    m = m + m.T
    np.testing.assert_array_equal(pack_upper(m), [m[0, 0], m[0, 1], m[0, 2], m[1, 1], m[1, 2],
                                                  m[2, 2]])


def test_pack_unpack_shape_errors() -> None:
    with pytest.raises(ShapeError):
        pack_upper(np.zeros((3, 4)))
    with pytest.raises(ShapeError):
        unpack_upper(np.zeros(5), 3)


def test_layout_and_split_channels() -> None:
    layout = ChannelLayout(10)
    assert layout.packed == 55
    assert layout.channels == 75
    rng = np.random.default_rng(1)
    matrix = random_symmetric(rng, 10, (2,))
    y = rng.standard_normal((2, 10)) + 1j * rng.standard_normal((2, 10))
    tau = np.concatenate([pack_upper(matrix), y.real, y.imag], axis=-1)
    got_matrix, got_y = split_channels(tau, layout)
    np.testing.assert_array_equal(got_matrix, matrix)
    np.testing.assert_array_equal(got_y, y)
    with pytest.raises(ShapeError):
        split_channels(tau[..., :-1], layout)


# ------------------------------------------------------------------ channels


def test_measurement_channels_equal_outer_product_over_r() -> None:
    rng = np.random.default_rng(2)
    psi, ftilde, _ = measurements(rng, 7)
    variance = 0.37
    tau0 = measurement_channels(psi, ftilde, variance)
    layout = ChannelLayout(BASIS.size)
    assert tau0.shape == (7, layout.channels)
    for k in range(7):
        full = np.outer(psi[k], psi[k]) / variance
        rows, cols = np.triu_indices(BASIS.size)
        np.testing.assert_allclose(tau0[k, : layout.packed], full[rows, cols], rtol=1e-14)
        y = psi[k] * ftilde[k] / variance
        np.testing.assert_allclose(tau0[k, layout.packed : layout.packed + 10], y.real,
                                   rtol=1e-14)
        np.testing.assert_allclose(tau0[k, layout.packed + 10 :], y.imag, rtol=1e-14)
        matrix, vector = split_channels(tau0[k], layout)
        np.testing.assert_allclose(matrix, full, rtol=1e-14)
        np.testing.assert_allclose(vector, y, rtol=1e-14)


def test_prior() -> None:
    # the information of a coefficient of prior standard deviation 0.1 is 1 / 0.1^2
    info, vec = prior(4, 100.0, (3,))
    assert info.shape == (3, 4, 4) and vec.shape == (3, 4)
    np.testing.assert_array_equal(info[2], 100.0 * np.eye(4))
    np.testing.assert_array_equal(vec, 0)
    assert np.iscomplexobj(vec)
    info[0, 0, 0] = 5.0  # a writable copy, not a broadcast view
    assert info[1, 0, 0] == 100.0
    # no leading axes: one filter
    single, vector = prior(2, 4.0)
    assert single.shape == (2, 2) and vector.shape == (2,)


def test_prior_information_of_a_run_is_one_over_prior_sd_squared() -> None:
    spec = load_spec("fig2", ["estimator.prior_sd=0.5"])
    assert spec.prior_information == pytest.approx(4.0, rel=1e-15)
    info, _ = prior(spec.basis.size, spec.prior_information)
    # the prior covariance of every coefficient is prior_sd^2
    np.testing.assert_allclose(np.linalg.inv(info), 0.25 * np.eye(10), rtol=1e-14)


# ------------------------------------------------------------------ filter


def run_filter(psi: np.ndarray, ftilde: np.ndarray, variance: float,
               prior_information: float) -> np.ndarray:
    layout = ChannelLayout(psi.shape[-1])
    info, vec = prior(layout.size, prior_information)
    for k in range(len(ftilde)):
        matrix, y = split_channels(measurement_channels(psi[k], ftilde[k], variance), layout)
        info, vec = accumulate(info, vec, matrix, y)
    return solve(info, vec)


@pytest.mark.parametrize("count", [3, 40])
def test_filter_equals_regularized_least_squares(count: int) -> None:
    rng = np.random.default_rng(3)
    psi, ftilde, _ = measurements(rng, count)
    variance, prior_information = 0.25, 1e-3
    estimate = run_filter(psi, ftilde, variance, prior_information)
    size = BASIS.size
    a_matrix = np.vstack([psi / np.sqrt(variance), np.sqrt(prior_information) * np.eye(size)])
    for part, observed in ((estimate.real, ftilde.real), (estimate.imag, ftilde.imag)):
        rhs = np.concatenate([observed / np.sqrt(variance), np.zeros(size)])
        expected, *_ = np.linalg.lstsq(a_matrix, rhs, rcond=None)
        np.testing.assert_allclose(part, expected, rtol=1e-8, atol=1e-10 * np.abs(expected).max())


def test_filter_recovers_truth_without_noise() -> None:
    rng = np.random.default_rng(4)
    r = rng.uniform(0, 10, 200) + 1j * rng.uniform(0, 10, 200)
    psi = BASIS.evaluate(r)
    truth = rng.standard_normal(10) + 1j * rng.standard_normal(10)
    estimate = run_filter(psi, psi @ truth, 1e-4, 1e-9)
    np.testing.assert_allclose(estimate, truth, rtol=1e-6)


def test_information_form_equals_sequential_kalman() -> None:
    """Covariance-form Kalman filter (x, P, K) for a constant state, measured once per step.

    Predict is the identity (F = I, Q = 0); update per scalar measurement z = H x + v,
    v ~ N(0, R): S = H P H^T + R, K = P H^T / S, x += K (z - H x), P = (I - K H) P.
    After every step the information form must agree: I^{-1} = P and I^{-1} i = x.
    """
    rng = np.random.default_rng(5)
    psi, ftilde, _ = measurements(rng, 25)
    variance, prior_information = 0.5, 1e-2
    size = BASIS.size
    layout = ChannelLayout(size)
    x = np.zeros(size, dtype=complex)
    P = np.eye(size) / prior_information  # prior covariance prior_sd^2 Id
    info, vec = prior(size, prior_information)
    for k in range(len(ftilde)):
        H = psi[k][None, :]
        S = (H @ P @ H.T)[0, 0] + variance
        K = (P @ H.T)[:, 0] / S
        x = x + K * (ftilde[k] - (H @ x)[0])
        joseph = np.eye(size) - np.outer(K, H[0])
        P = joseph @ P @ joseph.T + variance * np.outer(K, K)  # Joseph form, stays symmetric

        matrix, y = split_channels(measurement_channels(psi[k], ftilde[k], variance), layout)
        info, vec = accumulate(info, vec, matrix, y)
        np.testing.assert_allclose(np.linalg.inv(info), P, rtol=1e-7, atol=1e-9 * np.abs(P).max())
        np.testing.assert_allclose(solve(info, vec), x, rtol=1e-7, atol=1e-9 * np.abs(x).max())
        # the Kalman gain in information form: K = I^{-1} H^T / R
        np.testing.assert_allclose(np.linalg.solve(info, H[0]) / variance, K, rtol=1e-7,
                                   atol=1e-9 * np.abs(K).max())


def test_accumulate_is_pure() -> None:
    info, vec = prior(3, 1.0)
    before = info.copy()
    new_info, new_vec = accumulate(info, vec, np.eye(3), np.ones(3, dtype=complex))
    np.testing.assert_array_equal(info, before)
    np.testing.assert_array_equal(new_info, 2 * np.eye(3))
    np.testing.assert_array_equal(new_vec, np.ones(3))


def test_solve_matches_numpy_solve() -> None:
    rng = np.random.default_rng(6)
    info = random_spd(rng, 6)
    vec = rng.standard_normal(6) + 1j * rng.standard_normal(6)
    np.testing.assert_allclose(solve(info, vec), np.linalg.solve(info, vec), rtol=1e-10)


def test_solve_raises_on_non_positive_definite() -> None:
    info = np.diag([1.0, -1.0, 2.0])
    with pytest.raises(EstimateError):
        solve(info, np.ones(3, dtype=complex))
    assert issubclass(EstimateError, ArithmeticError)
    batch = np.stack([np.eye(3), info])
    with pytest.raises(EstimateError):
        solve(batch, np.ones((2, 3), dtype=complex))


def test_batched_solve_equals_per_agent_bit_for_bit() -> None:
    rng = np.random.default_rng(7)
    agents = 12
    info = random_spd(rng, 10, (agents,))
    vec = rng.standard_normal((agents, 10)) + 1j * rng.standard_normal((agents, 10))
    batched = solve(info, vec)
    for k in range(agents):
        np.testing.assert_array_equal(batched[k], solve(info[k], vec[k]))
        np.testing.assert_array_equal(batched[k], solve(info[k : k + 1], vec[k : k + 1])[0])


def test_batched_channels_equal_per_agent_bit_for_bit() -> None:
    rng = np.random.default_rng(8)
    psi, ftilde, _ = measurements(rng, 12)
    batched = measurement_channels(psi, ftilde, 0.2)
    for k in range(12):
        np.testing.assert_array_equal(batched[k], measurement_channels(psi[k], ftilde[k], 0.2))



def test_per_agent_variance_weighs_each_measurement() -> None:
    rng = np.random.default_rng(9)
    psi, ftilde, _ = measurements(rng, 5)
    variance = np.array([0.1, 0.2, 0.4, 0.8, 1.6])
    batched = measurement_channels(psi, ftilde, variance)
    for k in range(5):
        np.testing.assert_array_equal(batched[k],
                                      measurement_channels(psi[k], ftilde[k], variance[k]))
    # twice the variance, half the information
    np.testing.assert_allclose(batched[1], 0.5 * measurement_channels(psi[1], ftilde[1], 0.1),
                               rtol=1e-14)


# ------------------------------------------------------------------ centralized filter


def test_centralized_filter_sums_every_agents_input() -> None:
    rng = np.random.default_rng(10)
    layout = ChannelLayout(BASIS.size)
    start = CentralizedFilter.start(layout, 100.0)
    np.testing.assert_array_equal(start.information, 100.0 * np.eye(10))
    np.testing.assert_array_equal(start.estimate, 0)
    info, vec = prior(10, 100.0)
    current = start
    for _ in range(4):
        psi, ftilde, _ = measurements(rng, 6)
        inputs = measurement_channels(psi, ftilde, 0.3)
        before = current
        current = current.update(inputs)
        for k in range(6):
            matrix, y = split_channels(inputs[k], layout)
            info, vec = accumulate(info, vec, matrix, y)
        np.testing.assert_allclose(current.information, info, rtol=1e-13)
        np.testing.assert_allclose(current.vector, vec, rtol=1e-13)
        np.testing.assert_allclose(current.estimate, solve(info, vec), rtol=1e-10)
        assert before is not current and not np.array_equal(before.information, info)
    # pure: the start is untouched
    np.testing.assert_array_equal(start.information, 100.0 * np.eye(10))


def test_centralized_filter_ignores_channels_past_the_filters() -> None:
    """With the consensus formation law the inputs carry the circle centre too."""
    rng = np.random.default_rng(11)
    layout = ChannelLayout(BASIS.size)
    psi, ftilde, _ = measurements(rng, 3)
    inputs = measurement_channels(psi, ftilde, 0.3)
    wider = np.concatenate([inputs, rng.normal(size=(3, 2))], axis=1)
    a = CentralizedFilter.start(layout, 1.0).update(inputs)
    b = CentralizedFilter.start(layout, 1.0).update(wider)
    np.testing.assert_array_equal(a.information, b.information)
    np.testing.assert_array_equal(a.estimate, b.estimate)


def test_floor_eigenvalues_projects_onto_the_set_above_the_prior() -> None:
    """The result is >= floor Id, leaves a matrix already there alone, and is never
    farther (Frobenius) from any true information matrix I_0 + sum C than its input."""
    rng = np.random.default_rng(3)
    floor, size = 100.0, 6
    for _ in range(20):
        factor = rng.standard_normal((size, 3))
        truth = floor * np.eye(size) + 50.0 * factor @ factor.T
        corrupted = truth + 80.0 * random_symmetric(rng, size)
        assert np.linalg.eigvalsh(corrupted).min() < floor  # the case worth testing
        projected = floor_eigenvalues(corrupted, floor)
        assert np.linalg.eigvalsh(projected).min() >= floor * (1 - 1e-12)
        assert np.linalg.norm(projected - truth) <= np.linalg.norm(corrupted - truth)
        np.testing.assert_allclose(floor_eigenvalues(truth, floor), truth, rtol=1e-12)


def test_a_slowly_mixing_pi_swarm_solves_every_step() -> None:
    """48 agents on the ring: the PI's first steps leave I_k indefinite (719 times on
    seed 7, 10 s); each such solve is projected, and no agent keeps a stale estimate."""
    from simworld.engine import run

    spec = load_spec("fig2", agents=48, duration=10.0, seed=7)
    summary = run(spec).summary
    assert summary["information_projected"] > 100
    assert summary["solve_failures"] == 0
