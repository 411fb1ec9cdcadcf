"""Tests for agent.step: one step of the agents (Table 1) driven over an exchange, and the
engine that runs it for the whole swarm."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agent import information
from agent.consensus import PIState
from agent.errors import ShapeError
from agent.exchange import CentralExchange, InMemoryExchange, Outgoing
from agent.faults import COMMAND, FIX, LinkSet
from agent.information import CentralizedFilter
from agent.measurement import flow_measurement, measurement_variance
from agent.spec import load_spec
from agent.step import (
    AgentState,
    Fix,
    begin_step,
    estimated_flow,
    initial_state,
    interval_information,
    keep_where,
    run_step,
)
from simworld.engine import run
from simworld.summary_text import figures_text
from simworld.truth import Truth, build_flow

#: Every step recorded, every round run as the processes run them.
EVERY_STEP = ["output.metrics_every=1", "engine.kernel=messages"]


def exchange_of(spec) -> InMemoryExchange:
    kind = CentralExchange if spec.method.name == "centralized" else InMemoryExchange
    return kind(spec.graph, spec.faults, spec.rounds, spec.dt)


def drive(spec, steps: int, exchange=None):
    """Run ``steps`` steps of the whole swarm with run_step; yield (step, before, result,
    centralized filter fed the same tau0)."""
    truth = Truth(spec, build_flow(spec))
    exchange = exchange_of(spec) if exchange is None else exchange
    state = initial_state(spec, np.arange(spec.agents), exchange.index.shape[1])
    central = CentralizedFilter.start(spec.layout, spec.prior_information)
    for step in range(steps):
        before = state
        result = run_step(spec, state, step, truth.fixes(), exchange)
        state = result.state
        central = central.update(state.tau0)
        yield step, before, result, central
        truth.advance(result.command)


def relative(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


# ------------------------------------------------------------------ exact methods


@pytest.mark.parametrize("method", ["finite_time", "centralized"])
def test_exact_methods_give_every_agent_the_centralized_filter(method: str) -> None:
    spec = load_spec("fig2", [*EVERY_STEP, f"consensus.method={method}"], duration=1.0)
    for step, _, result, central in drive(spec, 6):
        state = result.state
        assert result.rounds == spec.rounds and result.missing == 0
        for k in range(spec.agents):
            assert relative(state.information[k], central.information) < 1e-9, (step, k)
            if step > 0:
                assert relative(state.vector[k], central.vector) < 1e-9, (step, k)
                assert relative(state.estimate[k], central.estimate) < 1e-9, (step, k)
    # the information really grew (the comparison is not of two priors)
    prior = spec.prior_information * np.eye(spec.basis.size)
    assert np.abs(central.information - prior).max() > 10 * spec.prior_information


def test_step_zero_measures_nothing() -> None:
    spec = load_spec("fig2", EVERY_STEP, duration=1.0)
    _, before, result, central = next(drive(spec, 1))
    np.testing.assert_array_equal(result.state.tau0, 0.0)
    np.testing.assert_array_equal(before.information, result.state.information)
    np.testing.assert_array_equal(central.estimate, 0.0)
    assert result.state.started.all() and (result.state.step == 0).all()


def test_ratio_with_many_rounds_approaches_the_centralized_filter() -> None:
    spec = load_spec("fig2", [*EVERY_STEP, "consensus.method=ratio", "consensus.rounds=200"],
                     duration=1.0)
    for step, _, result, central in drive(spec, 4):
        if step > 0:
            for k in range(spec.agents):
                assert relative(result.state.information[k], central.information) < 1e-8


# ------------------------------------------------------------------ PI


def test_pi_mean_follows_the_first_order_law_through_run_step() -> None:
    """On a balanced graph ``mean(tau)`` moves by ``h xi (mean(tau0) - mean(tau))`` per
    round, whatever the disagreement: after ``p`` rounds the gap shrinks by
    ``(1 - h xi)^p``."""
    spec = load_spec("fig2", EVERY_STEP, duration=1.0)
    gains, rounds = spec.method.gains, spec.rounds
    factor = (1.0 - gains.h * gains.xi) ** rounds
    for step, before, result, _ in drive(spec, 8):
        target = result.state.tau0.mean(axis=0)
        mean = before.consensus.tau.mean(axis=0) if step else target
        expected = target + factor * (mean - target)
        got = result.state.consensus.tau.mean(axis=0)
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-11 * np.abs(target).max())


def test_pi_average_tracks_a_constant_input() -> None:
    spec = load_spec("fig2", EVERY_STEP, duration=1.0)
    method = spec.method
    exchange = exchange_of(spec)
    rng = np.random.default_rng(0)
    target = rng.normal(size=(12, spec.channels))
    state = method.begin(method.initial(12, 4, spec.channels), target, np.ones(12, bool))
    centre = np.zeros(12, complex)

    def one_step(state, step):
        state = method.begin(state, target, np.zeros(12, bool))
        for rnd in range(method.rounds):
            state, values = method.send(state, rnd, exchange.out_degree)
            received = exchange.exchange(step, rnd, Outgoing(
                values, method.stand_in(state, rnd), centre, method.memory_key(rnd)))
            state = method.take(state, rnd, received)
        return state

    errors = []
    for step in range(200):
        state = one_step(state, step)
        errors.append(np.abs(method.average(state) - target.mean(axis=0)).max())
    assert errors[10] > 1e-2  # not converged early: the test can tell
    assert errors[-1] < 1e-7
    assert errors[-1] < errors[50] < errors[10]


# ------------------------------------------------------------------ begin_step


def test_begin_step_refuses_wrong_shapes() -> None:
    spec = load_spec("fig2", EVERY_STEP, duration=1.0)
    state = initial_state(spec, np.arange(12), 4)
    with pytest.raises(ShapeError, match="fix position"):
        begin_step(spec, state, 0, Fix(np.zeros(11, complex), np.zeros(12)))
    with pytest.raises(ShapeError, match="fix heading"):
        begin_step(spec, state, 0, Fix(np.zeros(12, complex), np.zeros((12, 1))))
    with pytest.raises(ShapeError, match="extra information"):
        begin_step(spec, state, 0, Fix(np.zeros(12, complex), np.zeros(12)),
                   extra=np.zeros((12, 3)))


def one_agent(spec):
    return initial_state(spec, np.array([0]), slots=4)


def test_a_gap_between_fixes_is_measured_over_its_length() -> None:
    spec = load_spec("fig2", EVERY_STEP, duration=1.0)
    r0, r1 = np.array([4.0 + 4.0j]), np.array([4.3 + 4.1j])
    th0, th1 = np.array([0.2]), np.array([0.35])
    state = begin_step(spec, one_agent(spec), 2, Fix(r0, th0))
    # the fixes of steps 3 and 4 were missed, and the world does not name the one before
    later = begin_step(spec, state, 5, Fix(r1, th1))
    ftilde, where = flow_measurement(r0, r1, th0, th1, 3 * spec.dt, "exact")
    expected = information.measurement_channels(spec.basis.evaluate(where), ftilde,
                                                 state.variance) * 9.0
    np.testing.assert_allclose(later.tau0, expected, rtol=1e-12)
    # with the world's copy of the fix before, the measurement spans one step only
    r4, th4 = np.array([4.2 + 4.05j]), np.array([0.3])
    named = begin_step(spec, state, 5, Fix(r1, th1, r4, th4))
    ftilde, where = flow_measurement(r4, r1, th4, th1, spec.dt, "exact")
    expected = information.measurement_channels(spec.basis.evaluate(where), ftilde,
                                                 state.variance)
    np.testing.assert_allclose(named.tau0, expected, rtol=1e-12)


def test_extra_information_is_added_to_the_step() -> None:
    spec = load_spec("fig2", EVERY_STEP, duration=1.0)
    state = begin_step(spec, one_agent(spec), 0, Fix(np.array([4 + 4j]), np.array([0.1])))
    fix = Fix(np.array([4.1 + 4.0j]), np.array([0.2]))
    plain = begin_step(spec, state, 1, fix)
    extra = np.random.default_rng(0).normal(size=(1, spec.layout.channels))
    more = begin_step(spec, state, 1, fix, extra=extra)
    np.testing.assert_allclose(more.tau0, plain.tau0 + extra, rtol=1e-15)


def test_a_fresh_pi_state_carries_folded_intervals_in_once() -> None:
    """An agent that starts afresh with skipped intervals folded into its step (a realtime
    agent back from a stall) adds their information once: over the steps that follow the
    network mean of ``tau`` carries ``E`` in, not ``E / (1 - (1 - h xi)^p)`` (ten times
    over on fig2), as a tracker started at the impulse would."""
    spec = load_spec("fig2", EVERY_STEP, duration=1.0)
    extra = np.random.default_rng(4).uniform(0.5, 1.0, size=(12, spec.layout.channels))

    def carried(folded: np.ndarray | None) -> np.ndarray:
        truth, exchange = Truth(spec, build_flow(spec)), exchange_of(spec)
        state = initial_state(spec, np.arange(12), exchange.index.shape[1])
        total = np.zeros(spec.layout.channels)
        for step in range(150):
            result = run_step(spec, state, step, truth.fixes(), exchange,
                              folded if step == 0 else None)
            state = result.state
            total += state.consensus.tau.mean(axis=0)
            truth.advance(np.zeros(12))  # the same path (and measurements) either way
        return total

    difference = carried(extra) - carried(None)
    np.testing.assert_allclose(difference, extra.mean(axis=0), rtol=1e-5)


def test_interval_information_sums_the_intervals() -> None:
    spec = load_spec("fig2", EVERY_STEP, duration=1.0)
    rng = np.random.default_rng(3)
    r = 5 + rng.normal(size=4) + 1j * rng.normal(size=4)
    th = rng.uniform(0, 6, 4)
    variance = 0.02
    got = interval_information(spec, r[:-1], r[1:], th[:-1], th[1:], variance)
    assert got.shape == (spec.layout.channels,)
    expected = np.zeros(spec.layout.channels)
    for j in range(3):
        ftilde, where = flow_measurement(r[j:j + 1], r[j + 1:j + 2], th[j:j + 1],
                                         th[j + 1:j + 2], spec.dt, "exact")
        expected += information.measurement_channels(spec.basis.evaluate(where), ftilde,
                                                      variance)[0]
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    np.testing.assert_array_equal(
        interval_information(spec, r[:0], r[:0], th[:0], th[:0], variance), 0.0)
    with pytest.raises(ShapeError, match="interval heading"):
        interval_information(spec, r[:-1], r[1:], th[:-1], th[1:2], variance)


def test_initial_state_per_agent() -> None:
    spec = load_spec("fig2", [*EVERY_STEP, "world.sigma=[0.01, 0.02, 0.03]"], agents=3)
    state = initial_state(spec, np.array([2, 0]), slots=2)
    assert state.count == 2
    np.testing.assert_allclose(state.variance, measurement_variance(np.array([0.03, 0.01]),
                                                                    spec.dt))
    np.testing.assert_allclose(state.information[1], spec.prior_information * np.eye(10))
    np.testing.assert_array_equal(state.step, -1)
    assert not state.started.any()
    assert state.consensus.tau.shape == (2, spec.channels)


def test_estimated_flow_is_clipped() -> None:
    spec = load_spec("fig2", [*EVERY_STEP, "estimator.clip=0.8"], duration=1.0)
    estimate = np.zeros((2, 10), complex)
    estimate[0, 0] = 3.0 + 4.0j  # |fhat| = 5 everywhere
    estimate[1, 0] = 0.3
    flow, _, _ = estimated_flow(spec, estimate, np.array([4 + 4j, 4 + 4j]))
    np.testing.assert_allclose(np.abs(flow), [0.8, 0.3], rtol=1e-14)
    np.testing.assert_allclose(flow[0] / abs(flow[0]), 0.6 + 0.8j, rtol=1e-14)


# ------------------------------------------------------------------ cut short


class CutExchange:
    """An in-memory exchange that gives up after ``keep`` rounds (a realtime agent out of
    its share of the tick)."""

    def __init__(self, inner: InMemoryExchange, keep: int) -> None:
        self.inner, self.keep = inner, keep
        self.in_degree, self.out_degree = inner.in_degree, inner.out_degree
        self.index, self.drain_rounds = inner.index, inner.drain_rounds

    def round_allowed(self, step, rnd):
        return rnd < self.keep

    def exchange(self, step, rnd, outgoing):
        assert rnd < self.keep, "a round was held after the exchange said it could not be"
        return self.inner.exchange(step, rnd, outgoing)

    def newest_centre_sum(self, own):
        return self.inner.newest_centre_sum(own)


def test_ratio_consensus_cut_short_creates_no_mass() -> None:
    """A realtime agent out of time stops before a round, never between giving its share
    and sending it: a share given but never sent would be mass created from nothing (it
    once made a 12-agent ratio run at speed 10 fly apart: spread 14.6, estimate gap 70).
    Every step of this swarm is cut after 3 of its 10 rounds; the weight it holds stays N."""
    spec = load_spec("fig2", [*EVERY_STEP, "consensus.method=ratio"], duration=1.0)
    cut = CutExchange(exchange_of(spec), keep=3)
    for _, _, result, _ in drive(spec, 8, exchange=cut):
        assert result.rounds == 3
        # every share sent in a round was taken in that round: nothing is in flight
        assert result.state.consensus.z.sum() == pytest.approx(spec.agents, rel=1e-12)


def test_a_method_that_needs_every_round_keeps_its_estimate_when_cut_short() -> None:
    spec = load_spec("fig2", [*EVERY_STEP, "consensus.method=finite_time"], duration=1.0)
    steps = list(drive(spec, 3))
    state = steps[-1][2].state
    fix = Truth(spec, build_flow(spec)).fixes()
    result = run_step(spec, state, 3, replace(fix, previous_position=None),
                      CutExchange(exchange_of(spec), keep=2))
    assert result.rounds == 2
    np.testing.assert_array_equal(result.state.estimate, state.estimate)
    np.testing.assert_array_equal(result.state.held, state.held + 1)
    # the PI consensus goes on with what it has
    spec = load_spec("fig2", EVERY_STEP, duration=1.0)
    state = list(drive(spec, 3))[-1][2].state
    result = run_step(spec, state, 3, fix, CutExchange(exchange_of(spec), keep=2))
    assert result.rounds == 2
    assert not np.array_equal(result.state.estimate, state.estimate)
    np.testing.assert_array_equal(result.state.held, 0)


# ------------------------------------------------------------------ keep_where


def test_keep_where_merges_nested_states() -> None:
    spec = load_spec("fig2", EVERY_STEP, agents=4, duration=1.0)
    old = initial_state(spec, np.arange(4), 3)
    new = replace(
        old,
        step=np.full(4, 7),
        estimate=old.estimate + 1.0,
        information=old.information * 2.0,
        consensus=PIState(tau=old.consensus.tau + 1.0, eta=old.consensus.eta - 1.0,
                          tau0=old.consensus.tau0 + 3.0),
    )
    active = np.array([True, False, True, False])
    merged = keep_where(active, new, old)
    assert isinstance(merged, AgentState) and isinstance(merged.consensus, PIState)
    np.testing.assert_array_equal(merged.step, [7, -1, 7, -1])
    for name in ("estimate", "information"):
        np.testing.assert_array_equal(getattr(merged, name)[active], getattr(new, name)[active])
        np.testing.assert_array_equal(getattr(merged, name)[~active],
                                      getattr(old, name)[~active])
    for name in ("tau", "eta", "tau0"):
        got = getattr(merged.consensus, name)
        np.testing.assert_array_equal(got[active], getattr(new.consensus, name)[active])
        np.testing.assert_array_equal(got[~active], getattr(old.consensus, name)[~active])
    # arrays without the agent axis and other values are taken from the new state
    assert keep_where(active, 5, 4) == 5
    small = np.arange(3)
    assert keep_where(active, small, small + 1) is small


# ------------------------------------------------------------------ in the engine


@pytest.mark.parametrize("method", ["pi", "ratio", "finite_time", "centralized"])
def test_engine_runs_every_method(method: str) -> None:
    spec = load_spec("fig2", [*EVERY_STEP, f"consensus.method={method}"], duration=2.0)
    result = run(spec)
    summary = result.summary
    assert summary["complete"] and summary["consensus"] == method
    assert summary["consensus_rounds"] == spec.rounds
    assert summary["steps_done"] == 20
    assert result.series["estimates"].shape == (21, 12, 10)
    assert np.all(np.isfinite(result.series["estimates"]))
    assert np.all(np.isfinite(result.series["commands"]))
    if method in ("finite_time", "centralized"):
        assert summary["final"]["estimate_gap"] < 1e-9
    # the centralized architecture: neighbours' centres, and every input to the centre and back
    assert summary["edge_messages_delivered"] == (48 * spec.rounds * 21 if method != "centralized"
                                                  else (48 + 2 * 12) * 21)
    assert summary["edge_messages_per_step"] == summary["messages_per_step"]
    printed = figures_text(summary)
    assert (f"consensus {method} (1 round/step)" in printed if spec.rounds == 1
            else f"consensus {method} ({spec.rounds} rounds/step)" in printed)
    # the operator kernel counts the messages its map stands for, as the messages kernel does
    fast = run(load_spec("fig2", [*EVERY_STEP, f"consensus.method={method}",
                                  "engine.kernel=operator"], duration=2.0)).summary
    assert fast["edge_messages_delivered"] == summary["edge_messages_delivered"]


@pytest.mark.parametrize(
    "faults",
    [["faults.loss=0.3"], ["faults.loss=0.3", "faults.fixes={loss=0.2}"],
     ["faults.reorder=0.3", "faults.duplicate=0.3"]],
    ids=["loss", "loss-and-lost-fixes", "reorder-duplicate"],
)
def test_ratio_under_loss_conserves_mass_in_the_engine(faults) -> None:
    """What the agents hold plus what is in flight (given, not yet taken) is what was put
    in: ``sum_k y_k + sum_edges (sigma_src - rho_slot) = sum_k total_k``, and likewise the
    weights sum to the number of agents that have started."""
    spec = load_spec("fig2", [*EVERY_STEP, "consensus.method=ratio", *faults], duration=3.0)
    neighbours = spec.graph.in_neighbours
    checks = []

    def observer(step, t, truth, agents, centralized, latest):
        c = agents.consensus
        flight = np.zeros(c.y.shape[1])
        flight_weight = 0.0
        for k, slots in enumerate(neighbours):
            for s, j in enumerate(slots):
                flight += c.sent[j] - c.received[k, s]
                flight_weight += c.sent_weight[j] - c.received_weight[k, s]
        total = agents.total.sum(axis=0)
        scale = max(np.abs(total).max(), 1e-300)
        checks.append((np.abs(c.y.sum(axis=0) + flight - total).max() / scale,
                       abs(c.z.sum() + flight_weight - agents.started.sum()),
                       np.abs(flight).max() / scale))

    result = run(spec, observer=observer)
    assert sum(result.summary["injected"].values()) > 0
    checks = np.array(checks[1:])  # at step 0 nothing is in
    assert checks[:, 0].max() < 1e-9
    assert checks[:, 1].max() < 1e-9
    assert checks[:, 2].max() > 0.01  # a real share of the mass was in flight


def test_engine_with_lost_fixes_sits_those_agents_out() -> None:
    spec = load_spec("fig2", [*EVERY_STEP, "faults.fixes={loss=0.2}"], duration=2.0)
    links = LinkSet(spec.faults, FIX, [(-1, k) for k in range(12)])
    seen = []
    result = run(spec, observer=lambda step, t, truth, agents, c, latest:
                 seen.append(agents.step.copy()))
    last = np.full(12, -1)
    for step, steps in enumerate(seen):
        active = links.decide(step, count=False).sent > 0
        last = np.where(active, step, last)
        np.testing.assert_array_equal(steps, last)
    assert (np.array(seen) < np.arange(len(seen))[:, None]).any()
    assert result.summary["injected"]["injected_loss"] > 0
    assert np.all(np.isfinite(result.series["estimates"]))


def test_engine_with_lost_commands_holds_the_last_one() -> None:
    spec = load_spec("fig2", [*EVERY_STEP, "faults.commands={loss=0.2}"], duration=2.0)
    links = LinkSet(spec.faults, COMMAND, [(k, -1) for k in range(12)])
    result = run(spec)
    commands = result.series["commands"]
    held = 0
    for step in range(1, len(commands)):
        lost = links.decide(step, count=False).sent == 0
        np.testing.assert_array_equal(commands[step][lost], commands[step - 1][lost])
        held += int(lost.sum())
    assert held > 0
    assert result.summary["injected"]["injected_loss"] >= held
    assert np.all(np.isfinite(result.series["positions"]))
