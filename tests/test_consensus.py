"""Tests for agent.consensus: PI dynamic average consensus (SPEC section 7)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.consensus import PIGains, pi_round, sum_in_slot_order
from agent.errors import ConfigError
from topologies.graph import Digraph, from_edges, random_balanced, ring
from topologies.stability import check_stability, largest_stable_substep, round_matrix

CHANNELS = 7


def neighbour_sums(graph: Digraph, values: np.ndarray) -> np.ndarray:
    """``sum_{j in N_k} values_j`` for every k, added in slot (sorted) order."""
    return np.stack([sum_in_slot_order(values[list(nbrs)]) for nbrs in graph.in_neighbours])


def one_round(graph: Digraph, tau, eta, tau0, gains: PIGains):
    return pi_round(
        tau, eta, tau0, neighbour_sums(graph, tau), neighbour_sums(graph, eta),
        graph.in_degree, gains,
    )


def iterate(graph: Digraph, tau0: np.ndarray, gains: PIGains, rounds: int):
    tau, eta = tau0.copy(), np.zeros_like(tau0)
    for _ in range(rounds):
        tau, eta = one_round(graph, tau, eta, tau0, gains)
    return tau, eta


def stable_gains(graph: Digraph, k_i: float = 5.0, xi: float = 1.0) -> tuple[PIGains, float]:
    """The first ``K_P = K_I 2^j`` (j >= 2) and half its largest stable sub-step, checked."""
    for factor in (4, 8, 16, 32):
        k_p = factor * k_i
        h_max = largest_stable_substep(graph, k_p, k_i, xi)
        if h_max is not None:
            h = min(0.01, 0.5 * h_max)
            rho = check_stability(graph, k_p, k_i, xi, h)
            return PIGains(k_p=k_p, k_i=k_i, xi=xi, h=h), rho
    raise AssertionError("no stable K_P found")


def unbalanced_graph() -> Digraph:
    # 0 <- 1, 1 <- 2, 2 <- 0, 2 <- 1: in-degree (1, 1, 2), out-degree (1, 2, 1)
    return from_edges(3, [(1, 0), (2, 1), (0, 2), (1, 2)])


# ------------------------------------------------------------------ sums


def test_sum_in_slot_order_is_sequential() -> None:
    values = np.array([[1e16], [1.0], [-1e16]])
    # ((1e16 + 1) + -1e16) = 0 in floating point, whereas 1 + (1e16 - 1e16) = 1
    assert sum_in_slot_order(values)[0] == 0.0
    assert sum_in_slot_order(values[::-1])[0] == 0.0
    assert sum_in_slot_order(values[[0, 2, 1]])[0] == 1.0
    rng = np.random.default_rng(0)
    batch = rng.standard_normal((4, 3, 5))
    np.testing.assert_allclose(sum_in_slot_order(batch), batch.sum(axis=-2), rtol=1e-14)
    original = batch.copy()
    sum_in_slot_order(batch)
    np.testing.assert_array_equal(batch, original)  # input not modified


def test_round_matches_matrix_form() -> None:
    graph = random_balanced(12, 3, seed=1)
    gains = PIGains(k_p=3.0, k_i=2.0, xi=0.7, h=0.02)
    rng = np.random.default_rng(1)
    tau, eta, tau0 = (rng.standard_normal((12, CHANNELS)) for _ in range(3))
    new_tau, new_eta = one_round(graph, tau, eta, tau0, gains)
    M = round_matrix(graph, 3.0, 2.0, 0.7, 0.02)
    z = M @ np.vstack([tau, eta]) + 0.02 * 0.7 * np.vstack([tau0, np.zeros_like(tau0)])
    np.testing.assert_allclose(new_tau, z[:12], rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(new_eta, z[12:], rtol=1e-12, atol=1e-13)


# ------------------------------------------------------------------ convergence


def test_paper_ring_converges_to_exact_average() -> None:
    graph = ring(12)
    assert graph.is_symmetric()
    gains = PIGains(k_p=5.0, k_i=5.0, xi=1.0, h=0.01)
    tau0 = np.random.default_rng(2).standard_normal((12, CHANNELS))
    tau, _ = iterate(graph, tau0, gains, rounds=4000)
    target = tau0.mean(axis=0)
    np.testing.assert_allclose(tau, np.broadcast_to(target, tau.shape), rtol=0, atol=1e-8)
    # after few rounds it has not converged (the test can tell)
    early, _ = iterate(graph, tau0, gains, rounds=50)
    assert np.abs(early - target).max() > 1e-2


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_balanced_digraph_converges_to_exact_average(seed: int) -> None:
    graph = random_balanced(12, 3, seed)
    assert graph.is_balanced() and not graph.is_symmetric()
    gains, rho = stable_gains(graph)
    assert rho < 1.0
    tau0 = np.random.default_rng(10 + seed).standard_normal((12, CHANNELS))
    # enough rounds for rho^q < 1e-13, bounded by the slowest mode's time constant
    rounds = min(6000, int(math.ceil(math.log(1e-13) / math.log(rho))))
    tau, _ = iterate(graph, tau0, gains, rounds)
    np.testing.assert_allclose(
        tau, np.broadcast_to(tau0.mean(axis=0), tau.shape), rtol=0, atol=1e-8
    )


def test_directed_ring_with_equal_gains_diverges() -> None:
    # the combination the stability check refuses really diverges under pi_round
    graph = Digraph(tuple(((k - 1) % 12,) for k in range(12)), name="directed")
    gains = PIGains(k_p=5.0, k_i=5.0, xi=1.0, h=0.01)
    tau0 = np.random.default_rng(3).standard_normal((12, CHANNELS))
    tau, _ = iterate(graph, tau0, gains, rounds=3000)
    assert np.abs(tau - tau0.mean(axis=0)).max() > 1e3


# ------------------------------------------------------------------ invariants


def test_mean_follows_first_order_law_on_balanced_digraph() -> None:
    graph = random_balanced(12, 3, seed=4)
    gains = PIGains(k_p=4.0, k_i=1.0, xi=0.8, h=0.03)
    rng = np.random.default_rng(4)
    tau, eta, tau0 = (rng.standard_normal((12, CHANNELS)) for _ in range(3))
    target = tau0.mean(axis=0)
    for _ in range(200):
        mean = tau.mean(axis=0)
        tau, eta = one_round(graph, tau, eta, tau0, gains)
        expected = mean + gains.h * gains.xi * (target - mean)
        np.testing.assert_allclose(tau.mean(axis=0), expected, rtol=0, atol=1e-12)


def test_mean_law_fails_on_unbalanced_graph() -> None:
    graph = unbalanced_graph()
    gains = PIGains(k_p=4.0, k_i=1.0, xi=0.8, h=0.03)
    rng = np.random.default_rng(5)
    tau, eta, tau0 = (rng.standard_normal((3, CHANNELS)) for _ in range(3))
    mean = tau.mean(axis=0)
    tau, eta = one_round(graph, tau, eta, tau0, gains)
    expected = mean + gains.h * gains.xi * (tau0.mean(axis=0) - mean)
    assert np.abs(tau.mean(axis=0) - expected).max() > 1e-6


def test_sum_of_eta_is_invariant() -> None:
    graph = random_balanced(12, 3, seed=6)
    gains = PIGains(k_p=20.0, k_i=5.0, xi=1.0, h=0.01)
    rng = np.random.default_rng(6)
    tau, eta, tau0 = (rng.standard_normal((12, CHANNELS)) for _ in range(3))
    start, eta_start = eta.sum(axis=0), eta.copy()
    for _ in range(500):
        tau, eta = one_round(graph, tau, eta, tau0, gains)
        np.testing.assert_allclose(eta.sum(axis=0), start, rtol=0, atol=1e-11)
    assert np.abs(eta - eta_start).max() > 1e-2  # eta itself moved
    # on an unbalanced graph it is not invariant
    graph = unbalanced_graph()
    tau, eta, tau0 = (rng.standard_normal((3, CHANNELS)) for _ in range(3))
    start = eta.sum(axis=0)
    tau, eta = one_round(graph, tau, eta, tau0, gains)
    assert np.abs(eta.sum(axis=0) - start).max() > 1e-6


def test_batched_equals_single_agent_bit_for_bit() -> None:
    graph = ring(12)
    gains = PIGains(k_p=5.0, k_i=5.0, xi=1.0, h=0.01)
    rng = np.random.default_rng(7)
    tau, eta, tau0 = (rng.standard_normal((12, CHANNELS)) for _ in range(3))
    for _ in range(20):
        s_tau, s_eta = neighbour_sums(graph, tau), neighbour_sums(graph, eta)
        degree = graph.in_degree
        batch_tau, batch_eta = pi_round(tau, eta, tau0, s_tau, s_eta, degree, gains)
        for k in range(12):
            one_tau, one_eta = pi_round(
                tau[k : k + 1], eta[k : k + 1], tau0[k : k + 1],
                sum_in_slot_order(tau[list(graph.in_neighbours[k])])[None],
                sum_in_slot_order(eta[list(graph.in_neighbours[k])])[None],
                degree[k : k + 1], gains,
            )
            assert np.array_equal(one_tau[0], batch_tau[k])
            assert np.array_equal(one_eta[0], batch_eta[k])
        tau, eta = batch_tau, batch_eta


def test_pi_round_is_pure() -> None:
    graph = ring(12)
    gains = PIGains(k_p=5.0, k_i=5.0, xi=1.0, h=0.01)
    rng = np.random.default_rng(8)
    tau, eta, tau0 = (rng.standard_normal((12, CHANNELS)) for _ in range(3))
    copies = [a.copy() for a in (tau, eta, tau0)]
    new_tau, new_eta = one_round(graph, tau, eta, tau0, gains)
    for a, b in zip((tau, eta, tau0), copies, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(new_tau, tau)


# ------------------------------------------------------------------ gains


@pytest.mark.parametrize(
    "kwargs",
    [
        {"k_p": -1.0},
        {"k_i": -0.1},
        {"k_p": float("nan")},
        {"k_i": float("nan")},
        {"xi": float("nan")},
        {"h": float("inf")},
        {"xi": 0.0},
        {"h": 0.0},
        {"h": -0.01},
        {"k_p": "5"},
    ],
)
def test_gains_refuse_bad_values(kwargs: dict) -> None:
    values = {"k_p": 5.0, "k_i": 5.0, "xi": 1.0, "h": 0.01, **kwargs}
    with pytest.raises(ConfigError):
        PIGains(**values)


def test_gains_accept_zero_gains() -> None:
    gains = PIGains(k_p=0.0, k_i=0.0, xi=1.0, h=0.01)
    assert gains.k_p == 0.0 and gains.k_i == 0.0
