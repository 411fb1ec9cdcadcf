"""Tests for agent.steering: circular formation in a known flow (docs/method.md, section 3)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agent import formation, steering
from agent import spec as spec_module
from agent.basis import CosineBasis
from agent.errors import ConfigError
from agent.measurement import heading_integral_factor
from agent.spec import load_spec
from agent.step import finish_step, initial_state
from simworld.dynamics import initial_conditions, step_vehicles
from simworld.flowfields import UniformFlow, random_basis_flow
from simworld.metrics import formation_metrics
from topologies.graph import ring

FLOW = random_basis_flow(CosineBasis(2, 5), np.random.default_rng(21), max_speed=0.5)


def course_angle_rate(r, theta, u, flow, delta):
    """d gamma / dt by one tiny step of the true dynamics (forward difference)."""
    _, e0 = steering.course(theta, flow.velocity(r))
    r1, theta1 = step_vehicles(r, theta, u, delta, flow)
    _, e1 = steering.course(theta1, flow.velocity(r1))
    return np.angle(e1 / e0) / delta


def states(count: int = 30, seed: int = 0):
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.5, 9.5, count) + 1j * rng.uniform(0.5, 9.5, count)
    theta = rng.uniform(0, 2 * np.pi, count)
    nu = rng.choice([-1.0, 1.0], count) * rng.uniform(0.3, 2.0, count)
    return r, theta, nu


# ------------------------------------------------------------------ basics


def test_inner_product() -> None:
    a = np.array([1 + 2j, -3 + 0.5j])
    b = np.array([0.5 - 1j, 2 + 4j])
    np.testing.assert_allclose(steering.inner(a, b), (np.conj(a) * b).real, rtol=1e-15)
    assert steering.inner(1j, 1.0) == 0.0


def test_course_and_denominator_is_cos_theta_minus_gamma() -> None:
    r, theta, _ = states()
    f = FLOW.velocity(r)
    speed, unit = steering.course(theta, f)
    np.testing.assert_allclose(speed * unit, np.exp(1j * theta) + f, rtol=1e-14)
    np.testing.assert_allclose(np.abs(unit), 1.0, rtol=1e-15)
    gamma = np.angle(unit)
    np.testing.assert_allclose(speed - steering.inner(unit, f), np.cos(theta - gamma),
                               rtol=1e-12)
    assert np.all(speed - steering.inner(unit, f) > 0)


@pytest.mark.parametrize("omega0", [1.0, -0.5, 2.0])
def test_circle_centre_fixed_in_zero_flow(omega0: float) -> None:
    zero = UniformFlow(0j)
    r, theta, _ = states(5)
    centre = steering.circle_centre(r, np.exp(1j * theta), omega0)
    np.testing.assert_allclose(np.abs(r - centre), 1 / abs(omega0), rtol=1e-14)
    for _ in range(7):
        r, theta = step_vehicles(r, theta, omega0, 0.3, zero)
        np.testing.assert_allclose(
            steering.circle_centre(r, np.exp(1j * theta), omega0), centre, atol=1e-12
        )


def test_course_rate_formula() -> None:
    speed = np.array([0.8, 1.3])
    unit = np.exp(1j * np.array([0.2, 2.5]))
    offset = np.array([0.3 - 0.1j, -0.4 + 0.7j])
    got = steering.course_rate(speed, unit, offset, 1.5, 0.5)
    expected = 1.5 * (speed + 0.5 * (np.conj(offset) * unit).real)
    np.testing.assert_allclose(got, expected, rtol=1e-14)


def test_laplacian_offset_matches_laplacian_matrix() -> None:
    graph = ring(12)
    rng = np.random.default_rng(3)
    c = rng.standard_normal(12) + 1j * rng.standard_normal(12)
    sums = np.array([c[list(n)].sum() for n in graph.in_neighbours])
    got = formation.laplacian_offset(c, sums, graph.in_degree)
    np.testing.assert_allclose(got, graph.laplacian() @ c, rtol=1e-13, atol=1e-14)


# ------------------------------------------------------------------ turn-rate law


def test_turn_rate_gives_asked_course_rate_in_known_flow() -> None:
    r, theta, nu = states()
    f = FLOW.velocity(r)
    fx, fy = FLOW.jacobian(r)
    speed, unit = steering.course(theta, f)
    u = steering.turn_rate(speed, unit, nu, f, fx, fy)
    rate = course_angle_rate(r, theta, u, FLOW, 1e-6)
    np.testing.assert_allclose(rate, nu, rtol=1e-4)
    # ignoring the flow gradient gives a measurably different course rate
    zero = np.zeros_like(fx)
    u_naive = steering.turn_rate(speed, unit, nu, f, zero, zero)
    rate_naive = course_angle_rate(r, theta, u_naive, FLOW, 1e-6)
    assert np.max(np.abs(rate_naive - nu) / np.abs(nu)) > 1e-2


def test_turn_rate_in_uniform_flow() -> None:
    flow = UniformFlow(0.6 + 0.3j)
    r, theta, nu = states(seed=4)
    speed, unit = steering.course(theta, flow.velocity(r))
    zero = np.zeros(r.shape, dtype=complex)
    u = steering.turn_rate(speed, unit, nu, flow.velocity(r), zero, zero)
    np.testing.assert_allclose(course_angle_rate(r, theta, u, flow, 1e-6), nu, rtol=1e-4)
    # and with no flow, u = nu exactly
    speed, unit = steering.course(theta, zero)
    np.testing.assert_allclose(steering.turn_rate(speed, unit, nu, zero, zero, zero), nu,
                               rtol=1e-15)


# ------------------------------------------------------------------ clip


def test_clip_flow() -> None:
    flow = np.array([0.0 + 0j, 0.5 + 0.2j, 3.0 - 4.0j, 0.9 + 0j, -2.0j])
    fx = np.array([1.0 + 1j, 2.0, 3.0 + 1j, 4.0, 5.0j])
    fy = np.array([-1.0, 0.5j, 6.0, 1.0 - 1j, 2.0])
    cf, cx, cy = steering.clip_flow(flow, fx, fy, 0.9)
    np.testing.assert_allclose(np.abs(cf), [0.0, abs(0.5 + 0.2j), 0.9, 0.9, 0.9], rtol=1e-14)
    # direction kept, gradient scaled by the same factor
    scale = np.array([1.0, 1.0, 0.9 / 5.0, 1.0, 0.45])
    np.testing.assert_allclose(cf, flow * scale, rtol=1e-14)
    np.testing.assert_allclose(cx, fx * scale, rtol=1e-14)
    np.testing.assert_allclose(cy, fy * scale, rtol=1e-14)
    # below the limit nothing changes, bit for bit
    for got, original in ((cf, flow), (cx, fx), (cy, fy)):
        np.testing.assert_array_equal(got[[0, 1, 3]], original[[0, 1, 3]])


def test_build_law() -> None:
    for name in ("laplacian", "all_to_all", "consensus"):
        assert formation.build_law(name).name == name
    with pytest.raises(ConfigError, match="unknown formation law 'ring'"):
        formation.build_law("ring")
    assert [law.carries_centre for law in formation.LAWS.values()] == [False, False, True]


# ------------------------------------------------------------------ formation


def formation_step(r, theta, flow, graph, omega0, gain):
    f = flow.velocity(r)
    fx, fy = flow.jacobian(r)
    speed, unit = steering.course(theta, f)
    centre = steering.circle_centre(r, unit, omega0)
    sums = np.array([centre[list(n)].sum() for n in graph.in_neighbours])
    offset = formation.laplacian_offset(centre, sums, graph.in_degree)
    nu = steering.course_rate(speed, unit, offset, omega0, gain)
    u = steering.turn_rate(speed, unit, nu, f, fx, fy)
    lyapunov = 0.5 * np.sum(steering.inner(centre, offset))
    rate = -gain * np.sum(steering.inner(offset, unit) ** 2)
    return u, lyapunov, rate


def test_lyapunov_rate_matches_theory() -> None:
    graph = ring(12)
    r, theta = initial_conditions(12, np.random.default_rng(5), 5 + 5j, 1.0)
    u, s0, rate = formation_step(r, theta, FLOW, graph, 1.0, 0.5)
    assert rate < -1e-3
    delta = 1e-5
    r1, theta1 = step_vehicles(r, theta, u, delta, FLOW)
    _, s1, _ = formation_step(r1, theta1, FLOW, graph, 1.0, 0.5)
    assert (s1 - s0) / delta == pytest.approx(rate, rel=1e-3)


def test_formation_converges_in_known_flow() -> None:
    # the command is held over each step (zero-order hold); the hold leaves a formation
    # error of order dt, so the loop runs at 100 Hz
    graph = ring(12)
    omega0, gain, dt = 1.0, 0.5, 0.01
    r, theta = initial_conditions(12, np.random.default_rng(6), 5 + 5j, 1.0)
    spread0, _ = formation_metrics(r, theta, FLOW, omega0)
    history = []
    for _ in range(int(round(60.0 / dt))):
        u, lyapunov, _ = formation_step(r, theta, FLOW, graph, omega0, gain)
        history.append(lyapunov)
        r, theta = step_vehicles(r, theta, u, dt, FLOW)
    spread, radius = formation_metrics(r, theta, FLOW, omega0)
    assert spread0 > 0.3
    assert spread < 0.01
    assert radius < 0.02
    history = np.array(history)
    assert history[0] > 1.0 and history[-1] < 1e-4
    assert np.diff(history).max() < 1e-6


def test_the_run_description_knows_the_same_laws() -> None:
    assert spec_module.LAWS == tuple(formation.LAWS)
    for law in formation.LAWS:
        topology = ["topology.kind=complete"] if law == "all_to_all" else []
        assert load_spec("fig2", [f"formation.law={law}", *topology]).formation.law == law
    with pytest.raises(ConfigError, match=r"formation\.law must be one of"):
        load_spec("fig2", ["formation.law=ring"])


def _law_at(r, theta, flow, sums, graph, omega0, gain):
    f = flow.velocity(r)
    fx, fy = flow.jacobian(r)
    speed, unit = steering.course(theta, f)
    centre = steering.circle_centre(r, unit, omega0)
    offset = formation.laplacian_offset(centre, sums, graph.in_degree)
    nu = steering.course_rate(speed, unit, offset, omega0, gain)
    return steering.turn_rate(speed, unit, nu, f, fx, fy)


def test_the_agents_command_is_the_turn_rate_law_at_the_steps_middle() -> None:
    """With the true coefficients as its estimate, an agent's command is the Laplacian
    law of this module taken at the step's middle (docs/method.md (3.5)): the state half
    a step on under the command itself, the neighbours' centres of the step's start."""
    spec = load_spec("fig2", duration=1.0)
    flow = random_basis_flow(spec.basis, np.random.default_rng(30), max_speed=0.5)
    graph = spec.graph
    r, theta = initial_conditions(12, np.random.default_rng(31), 5 + 5j, 1.0)
    u, _, _ = formation_step(r, theta, flow, graph, spec.omega0, spec.formation.gain)
    state = initial_state(spec, np.arange(12), 4)
    state = replace(state, position=r, heading=theta,
                    estimate=np.broadcast_to(flow.coefficients, (12, 10)).copy())
    f = flow.velocity(r)
    _, unit = steering.course(theta, f)
    centre = steering.circle_centre(r, unit, spec.omega0)
    sums = np.array([centre[list(n)].sum() for n in graph.in_neighbours])
    state = replace(state, centre=centre)
    # complete=False: the estimate is kept as it is, and the command computed from it
    _, command = finish_step(spec, state, sums, graph.in_degree, complete=False)
    omega0, gain, half = spec.omega0, spec.formation.gain, 0.5 * spec.dt

    def middle(rate):
        return (r + half * (np.exp(1j * theta) * heading_integral_factor(rate * half) + f),
                theta + rate * half)

    rate = u  # the law at the step's start
    for _ in range(3):
        rate = _law_at(*middle(rate), flow, sums, graph, omega0, gain)
    np.testing.assert_allclose(command, rate, rtol=1e-10, atol=1e-12)
    # a fixed point: the command is the law where it puts the vehicle half a step on,
    # and not the law at the step's start
    at_middle = _law_at(*middle(command), flow, sums, graph, omega0, gain)
    assert np.abs(at_middle - command).max() < 1e-4 * np.abs(command).max()
    assert np.abs(u - command).max() > 1e-3 * np.abs(command).max()
