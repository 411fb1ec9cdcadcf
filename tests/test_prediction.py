"""Latency compensation: a realtime agent behind the world steers from where its vehicle
will be when the command takes effect."""

from __future__ import annotations

import numpy as np
import pytest

from agent.prediction import in_flight_turn_rates, predict_motion
from simworld.dynamics import step_vehicles
from simworld.flowfields import UniformFlow


def test_prediction_follows_the_vehicle_model_in_a_known_flow():
    """With the true (uniform) flow as the estimate, the prediction is the world's own
    integration to rounding: the heading integral is exact, the flow constant."""
    flow = UniformFlow(0.3 - 0.1j)
    position = np.array([2 + 3j, 5 + 5j, 7 + 1j])
    heading = np.array([0.1, 2.0, -1.0])
    turn = np.array([1.0, 0.0, -0.7])
    predicted = predict_motion(position, heading, turn, flow.velocity, 0.1, 3)
    r, theta = position, heading
    for _ in range(3):
        r, theta = step_vehicles(r, theta, turn, 0.1, flow)
    np.testing.assert_allclose(predicted[0], r, atol=1e-12)
    np.testing.assert_allclose(predicted[1], theta, atol=1e-12)


def test_no_lead_is_no_prediction():
    position, heading = np.array([1 + 1j]), np.array([0.5])
    same = predict_motion(position, heading, np.array([1.0]), lambda r: 0 * r, 0.1, 0)
    assert same[0] is position and same[1] is heading


def test_the_commands_in_flight_are_the_newest_sent_before_each_step_ends():
    """The world advances step s + j at about since + (j + 1) tick with the newest command
    it has; a command sent later applies from the next step on."""
    sent = [(0.0, 1.0), (0.95, 2.0), (1.05, 3.0), (2.5, 4.0)]
    rates = in_flight_turn_rates(sent, since=1.0, tick=1.0, steps=3)
    assert rates.shape == (3, 1)
    assert rates[:, 0].tolist() == [3.0, 4.0, 4.0]
    assert in_flight_turn_rates([], 1.0, 1.0, 2, before=0.5)[:, 0].tolist() == [0.5, 0.5]
    assert in_flight_turn_rates(sent, 1.0, 1.0, 0).shape == (0, 1)


def test_a_turn_rate_per_step_is_each_step_held_in_turn():
    flow = UniformFlow(0.2 + 0.1j)
    position, heading = np.array([2 + 3j]), np.array([0.4])
    rates = np.array([[0.5], [-1.0], [0.2]])
    predicted = predict_motion(position, heading, rates, flow.velocity, 0.1, 3)
    r, theta = position, heading
    for rate in rates:
        r, theta = step_vehicles(r, theta, rate, 0.1, flow)
    np.testing.assert_allclose(predicted[0], r, atol=1e-12)
    np.testing.assert_allclose(predicted[1], theta, atol=1e-12)
    with pytest.raises(ValueError, match="turn rates for 3 steps, 4 asked"):
        predict_motion(position, heading, rates, flow.velocity, 0.1, 4)


def _delayed_swarm_spread(lead: int, predict: str) -> float:
    """The engine's swarm (fig2, 60 s) with every command taking effect ``lead`` steps
    late, in order (what a realtime agent behind the world sees); the median centre
    spread after t = 40 s. ``predict``: ``none``, ``held`` (the last command held over
    the lead) or ``in_flight`` (the commands the world will apply, in turn)."""
    from collections import deque

    from agent.exchange import InMemoryExchange
    from agent.spec import load_spec
    from agent.step import initial_state, run_realtime_step
    from simworld.metrics import formation_metrics
    from simworld.truth import Truth, build_flow

    spec = load_spec("fig2", ["engine.kernel=messages", "consensus.method=finite_time"],
                     duration=60.0)
    flow = build_flow(spec)
    truth = Truth(spec, flow)
    exchange = InMemoryExchange(spec.graph, spec.faults, spec.rounds, spec.dt)
    agents = initial_state(spec, np.arange(spec.agents), exchange.index.shape[1])
    queue = deque([np.zeros(spec.agents)] * lead)  # applied over steps s .. s + lead - 1
    spreads = []
    for step in range(spec.steps + 1):
        sent: list = []
        held = np.array(queue) if predict == "in_flight" else queue[-1]
        result = run_realtime_step(spec, agents, step, truth.fixes(), exchange, sent.append,
                                   lead=0 if predict == "none" else lead, held=held)
        agents = result.state
        queue.append(sent[0])
        applied = queue.popleft()
        if step * spec.dt > 40:
            spreads.append(formation_metrics(truth.position, truth.heading, flow,
                                             spec.omega0)[0])
        if step < spec.steps:
            truth.advance(applied)
    return float(np.median(spreads))


@pytest.mark.parametrize("lead", [1, 2])
def test_a_delayed_command_loop_holds_the_formation_only_with_prediction(lead):
    """Steering on the old fix loses the formation's precision (measured: spread 0.04
    and 0.07 against 0.014 without delay); predicting the vehicle ahead recovers it."""
    assert _delayed_swarm_spread(lead, "in_flight") < 0.6 * _delayed_swarm_spread(lead, "none")


def test_a_long_delay_needs_the_commands_in_flight_not_the_last_one_held():
    """Five steps late, assuming the last command held over the lead mispredicts the
    vehicle enough to lose the formation; the commands in flight keep it (measured:
    6.1 against 0.025)."""
    in_flight = _delayed_swarm_spread(5, "in_flight")
    assert in_flight < 0.05
    assert _delayed_swarm_spread(5, "held") > 3 * in_flight
