"""Latency compensation: a realtime agent behind the world steers from where its vehicle
will be when the command takes effect."""

from __future__ import annotations

import numpy as np
import pytest

from agent.prediction import predict_motion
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


@pytest.mark.parametrize("lead", [1, 2])
def test_a_delayed_command_loop_holds_the_formation_only_with_prediction(lead):
    """The engine's swarm with every command taking effect ``lead`` steps late (what a
    realtime agent behind the world sees): steering on the old fix loses the formation's
    precision (measured: spread 0.04 and 0.07 against 0.014 without delay); predicting
    the vehicle ``lead`` steps ahead with the held command recovers it."""
    from collections import deque

    from agent.exchange import InMemoryExchange
    from agent.spec import load_spec
    from agent.step import initial_state, run_step
    from simworld.metrics import formation_metrics
    from simworld.truth import Truth, build_flow

    def run(predict: bool) -> float:
        spec = load_spec("fig2", ["engine.kernel=messages", "consensus.method=finite_time"],
                         duration=60.0)
        flow = build_flow(spec)
        truth = Truth(spec, flow)
        exchange = InMemoryExchange(spec.graph, spec.faults, spec.rounds, spec.dt)
        agents = initial_state(spec, np.arange(spec.agents), exchange.index.shape[1])
        queue, applied, spreads = deque([np.zeros(spec.agents)] * lead), np.zeros(12), []
        for step in range(spec.steps + 1):
            sent: list = []
            result = run_step(spec, agents, step, truth.fixes(), exchange,
                              steer_first=sent.append, lead=lead if predict else 0,
                              held=applied)
            agents = result.state
            queue.append(sent[0])
            applied = queue.popleft()
            if step * spec.dt > 40:
                spreads.append(formation_metrics(truth.position, truth.heading, flow,
                                                 spec.omega0)[0])
            if step < spec.steps:
                truth.advance(applied)
        return float(np.median(spreads))

    late, predicted = run(False), run(True)
    assert predicted < 0.6 * late
