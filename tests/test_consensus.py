"""Tests for agent.consensus: the PI round as pure functions (docs/method.md, section 7) and the
consensus methods (pi, ratio, finite_time, centralized) as objects."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from agent.consensus import (
    MIN_WEIGHT,
    CentralizedConsensus,
    FiniteTimeConsensus,
    PIConsensus,
    PIGains,
    PIState,
    RatioConsensus,
    StepOperator,
    pi_round,
    spectral_radius,
)
from agent.errors import ConfigError, UnstableConsensusError
from agent.exchange import (
    CentralExchange,
    InMemoryExchange,
    NeighbourMemory,
    Outgoing,
    stamp_of,
)
from agent.slot_order import sum_in_slot_order
from agent.spec import load_spec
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


# ------------------------------------------------------------------ the method objects


def method_of(*overrides: str, **options):
    spec = load_spec("fig2", list(overrides), duration=1.0, **options)
    return spec, spec.method, InMemoryExchange(spec.graph, spec.faults, spec.rounds, spec.dt)


def one_step(method, state, exchange, step: int, target=None, fresh=None):
    """``begin`` (if a target is given), then the method's rounds over ``exchange``."""
    count = exchange.index.shape[0]
    if target is not None:
        fresh = np.zeros(count, bool) if fresh is None else fresh
        state = method.begin(state, target, fresh)
    for rnd in range(method.rounds):
        state, values = method.send(state, rnd, exchange.out_degree)
        received = exchange.exchange(step, rnd, Outgoing(
            values, method.stand_in(state, rnd), np.zeros(count, complex),
            method.memory_key(rnd)))
        state = method.take(state, rnd, received)
    return state


def test_build_method_per_name() -> None:
    spec, pi, _ = method_of()
    assert isinstance(pi, PIConsensus) and pi.rounds == 10
    assert (pi.gains.k_p, pi.gains.k_i, pi.gains.xi) == (5.0, 5.0, 1.0)
    assert pi.gains.h == pytest.approx(0.01) == spec.substep
    assert not pi.cumulative and not pi.needs_every_round
    assert pi.fields == {"tau": True, "eta": True}
    assert spectral_radius(spec.method, spec.graph) == pytest.approx(
        check_stability(spec.graph, 5.0, 5.0, 1.0, 0.01))
    spec, ratio, _ = method_of("consensus.method=ratio", "consensus.rounds=4")
    assert isinstance(ratio, RatioConsensus) and ratio.rounds == 4 and ratio.cumulative
    assert ratio.fields == {"sigma": True, "omega": False}
    assert spectral_radius(spec.method, spec.graph) is None
    spec, finite, _ = method_of("consensus.method=finite_time")
    assert isinstance(finite, FiniteTimeConsensus) and finite.rounds == 4
    assert finite.cumulative and finite.needs_every_round and finite.fields == {"x": True}
    assert [finite.memory_key(r) for r in range(4)] == [0, 1, 2, 3]
    assert [pi.memory_key(r) for r in range(4)] == [0, 0, 0, 0]
    spec, central, _ = method_of("consensus.method=centralized")
    assert isinstance(central, CentralizedConsensus) and central.rounds == 1
    assert central.messages_per_step(spec.graph) == 48 + 24  # centres, inputs up, mean down
    assert finite.messages_per_step(spec.graph) == 48 * 4


def test_build_method_refusals() -> None:
    with pytest.raises(ConfigError, match="finite_time"):
        method_of("consensus.method=finite_time", "consensus.rounds=3")
    with pytest.raises(UnstableConsensusError, match="K_P"):
        method_of("topology.kind=directed_ring", "formation.law=consensus")
    # ratio converges on any strongly connected digraph: no gains to check
    _, ratio, _ = method_of("topology.kind=directed_ring", "formation.law=consensus",
                            "consensus.method=ratio")
    assert ratio.rounds == 10


def test_pi_begin_initialises_fresh_agents_only() -> None:
    spec, pi, _ = method_of()
    rng = np.random.default_rng(20)
    state = pi.initial(12, 4, spec.channels)
    assert isinstance(state, PIState) and state.tau.shape == (12, spec.channels)
    first = rng.normal(size=(12, spec.channels))
    state = replace(pi.begin(state, first, np.ones(12, bool)), eta=np.ones((12, spec.channels)))
    np.testing.assert_array_equal(state.tau, first)
    second = rng.normal(size=(12, spec.channels))
    fresh = np.arange(12) < 3
    later = pi.begin(state, second, fresh)
    np.testing.assert_array_equal(later.tau0, second)
    np.testing.assert_array_equal(later.tau[:3], second[:3])
    np.testing.assert_array_equal(later.tau[3:], first[3:])
    np.testing.assert_array_equal(later.eta[:3], 0.0)
    np.testing.assert_array_equal(later.eta[3:], 1.0)
    # a neighbour never heard from stands in at our own value: no disagreement
    stand_in = pi.stand_in(later, 0)
    np.testing.assert_array_equal(stand_in["tau"][:, 0], later.tau)


def test_pi_take_is_pi_round_with_the_slot_sums() -> None:
    spec, pi, exchange = method_of()
    rng = np.random.default_rng(21)
    state = PIState(*(rng.normal(size=(12, spec.channels)) for _ in range(3)))
    new = one_step(pi, state, exchange, 0)
    tau, eta = state.tau, state.eta
    for _ in range(pi.rounds):
        tau, eta = one_round(spec.graph, tau, eta, state.tau0, pi.gains)
    np.testing.assert_array_equal(new.tau, tau)
    np.testing.assert_array_equal(new.eta, eta)


@pytest.mark.parametrize("method", ["ratio", "finite_time", "centralized"])
def test_cumulative_methods_reach_the_average(method: str) -> None:
    overrides = [f"consensus.method={method}"]
    if method == "ratio":
        overrides.append("consensus.rounds=300")
    spec, consensus, exchange = method_of(*overrides)
    if method == "centralized":
        exchange = CentralExchange(spec.graph, spec.faults, spec.rounds, spec.dt)
    rng = np.random.default_rng(22)
    target = rng.normal(size=(12, spec.channels))
    state = consensus.initial(12, exchange.index.shape[1], spec.channels)
    state = one_step(consensus, state, exchange, 0, target, np.ones(12, bool))
    np.testing.assert_allclose(consensus.average(state),
                               np.broadcast_to(target.mean(axis=0), target.shape),
                               rtol=0, atol=1e-11)
    # the next step's input: ratio adds the change, the others start from it
    moved = target + rng.normal(size=target.shape)
    state = one_step(consensus, state, exchange, 1, moved)
    np.testing.assert_allclose(consensus.average(state),
                               np.broadcast_to(moved.mean(axis=0), moved.shape),
                               rtol=0, atol=1e-11)


def test_ratio_begin_adds_the_change_of_the_input() -> None:
    spec, ratio, _ = method_of("consensus.method=ratio")
    state = ratio.initial(12, 4, spec.channels)
    first = np.full((12, spec.channels), 2.0)
    state = ratio.begin(state, first, np.ones(12, bool))
    np.testing.assert_array_equal(state.y, first)
    np.testing.assert_array_equal(state.z, 1.0)
    np.testing.assert_array_equal(state.tau, first)
    state = replace(state, y=state.y * 0.5, z=state.z * 0.5)  # as if mixed
    later = ratio.begin(state, first + 3.0, np.zeros(12, bool))
    np.testing.assert_array_equal(later.y, first * 0.5 + 3.0)
    np.testing.assert_array_equal(later.z, 0.5)
    np.testing.assert_array_equal(later.last_input, first + 3.0)
    # a slot never heard from stands in as "nothing new": what was already taken
    np.testing.assert_array_equal(ratio.stand_in(later, 0)["sigma"], later.received)


def test_ratio_keeps_the_estimate_of_an_agent_without_weight() -> None:
    spec, ratio, _ = method_of("consensus.method=ratio")
    state = ratio.begin(ratio.initial(12, 4, spec.channels), np.ones((12, spec.channels)),
                        np.ones(12, bool))
    z = np.full(12, 1.0)
    z[0] = MIN_WEIGHT / 2
    starved = replace(state, z=z, y=np.full((12, spec.channels), 50.0))
    again = ratio.begin(starved, np.ones((12, spec.channels)), np.zeros(12, bool))
    np.testing.assert_array_equal(again.tau[0], state.tau[0])
    np.testing.assert_array_equal(again.tau[1], 50.0)


def test_finite_time_is_exact_after_its_rounds_and_not_before() -> None:
    spec, finite, exchange = method_of("consensus.method=finite_time")
    rng = np.random.default_rng(23)
    target = rng.normal(size=(12, spec.channels))
    state = finite.begin(finite.initial(12, 4, spec.channels), target, np.ones(12, bool))
    for rnd in range(finite.rounds):
        error = np.abs(finite.average(state) - target.mean(axis=0)).max()
        assert error > 1e-3, rnd
        state, values = finite.send(state, rnd, exchange.out_degree)
        received = exchange.exchange(0, rnd, Outgoing(values, finite.stand_in(state, rnd),
                                                      np.zeros(12, complex),
                                                      finite.memory_key(rnd)))
        state = finite.take(state, rnd, received)
    assert np.abs(finite.average(state) - target.mean(axis=0)).max() < 1e-12


@pytest.mark.parametrize("method", ["pi", "ratio", "finite_time"])
def test_step_operator_equals_the_rounds(method: str) -> None:
    spec, consensus, exchange = method_of(f"consensus.method={method}")
    rng = np.random.default_rng(24)
    target = rng.normal(size=(12, spec.channels))
    state = consensus.begin(consensus.initial(12, 4, spec.channels), target, np.ones(12, bool))
    if method == "pi":
        state = replace(state, tau=state.tau + rng.normal(size=state.tau.shape),
                        eta=rng.normal(size=state.tau.shape))
    operator = consensus.operator(spec.graph)
    assert isinstance(operator, StepOperator)
    by_rounds = one_step(consensus, state, exchange, 0)
    at_once = operator(state)
    np.testing.assert_allclose(consensus.average(at_once), consensus.average(by_rounds),
                               rtol=0, atol=1e-12 * np.abs(target).max())


def test_a_restarted_agent_takes_all_of_a_restarted_neighbours_sums() -> None:
    """An agent that is itself a new life takes its neighbours' sums so far as a baseline
    the first time it hears each of them (they were given to its previous life). A
    neighbour that restarts *afterwards* sums from zero again, and everything it gives
    from then on is given to this life: the baseline is zero, all of it is taken.
    Otherwise the mass (and weight) of that neighbour's first message is lost and the
    ratio no longer tends to the exact average."""
    ratio = RatioConsensus(rounds=1)
    memory = NeighbourMemory(np.ones((1, 1), bool))
    degree = np.array([1.0])

    def take(state, step, sigma, omega, restarted=False):
        if restarted:
            memory.forget(np.ones((1, 1), bool))
        memory.offer(0, {"sigma": np.full((1, 1, 2), sigma), "omega": np.full((1, 1), omega)},
                     np.ones((1, 1), bool), stamp_of(step, 0))
        state, _ = ratio.send(state, 0, degree)
        received = memory.received(Outgoing({}, ratio.stand_in(state, 0),
                                            np.zeros(1, complex), 0), step, 0, degree, degree)
        return ratio.take(state, 0, received), received

    state = ratio.begin(ratio.initial(1, 1, 2), np.full((1, 2), 4.0), np.ones(1, bool))
    state = replace(state, new_life=np.ones(1, bool))  # this process is a restarted one
    # first hearing: the neighbour's sums so far went to the previous life
    state, received = take(state, 5, 10.0, 2.0)
    assert received.first.all()
    np.testing.assert_array_equal(state.y, 2.0)  # kept half, took nothing
    np.testing.assert_array_equal(state.z, 0.5)
    # the neighbour restarts; its new life's first message gives 3.0 (weight 0.5)
    state, received = take(state, 6, 3.0, 0.5, restarted=True)
    assert received.restarted.all() and received.first.all()
    np.testing.assert_array_equal(state.y, 1.0 + 3.0)
    np.testing.assert_array_equal(state.z, 0.25 + 0.5)


@pytest.mark.parametrize("name", ["pi", "ratio", "finite_time", "flooding", "centralized"])
def test_every_method_states_its_capabilities(name: str) -> None:
    """What the drivers ask of a method is on the method: no caller looks for attributes
    or compares names (the issue "A house that is easy to extend")."""
    method = load_spec("fig2", [f"consensus.method={name}"]).method
    for attribute, kind in (("cumulative", bool), ("needs_every_round", bool),
                            ("shares_measurements", bool), ("linear", bool),
                            ("rebase_all", bool), ("in_processes", bool), ("central", bool),
                            ("drain_rounds", int)):
        assert isinstance(getattr(method, attribute), kind), attribute
    assert method.fallback is None
    assert method.in_processes == (name != "centralized") and method.central == (
        name == "centralized")
    state = method.initial(2, 4, 75, agents=np.arange(2))
    restarted = method.restarted(state)
    if name == "ratio":  # the neighbours' sums so far are a baseline to a restarted process
        assert restarted.new_life.all() and not state.new_life.any()
    else:
        assert restarted is state


def test_a_method_that_fell_back_says_why() -> None:
    method = load_spec("fig2", ["consensus.method=finite_time", "faults.loss=0.1"]).method
    assert method.name == "ratio" and "finite_time" in method.fallback
