"""Tests for simworld.flowfields: Jacobians, span, vortices, checks and build_flow."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agent.basis import CosineBasis
from agent.errors import ConfigError, FlowTooStrongError
from agent.spec import load_spec
from simworld.flowfields import (
    LAMB_OSEEN_PEAK_RADIUS,
    BasisFlow,
    DoubleGyre,
    Flowfield,
    FourierFlow,
    LambOseenVortex,
    RankineVortex,
    UniformFlow,
    build_flow,
    check_flow,
    max_speed_on_domain,
    random_basis_flow,
    random_fourier_flow,
    scaled,
)
from simworld.truth import build_flow as flow_of_spec

X = Y = 10.0


def all_flows() -> list[Flowfield]:
    rng = np.random.default_rng(0)
    basis0 = CosineBasis(3, 4, X, Y, first_index=0)
    basis1 = CosineBasis(2, 5, X, Y, first_index=1)
    return [
        random_basis_flow(basis0, rng),
        random_basis_flow(basis1, rng),
        random_fourier_flow(X, Y, rng),
        UniformFlow(0.3 - 0.1j),
        DoubleGyre(0.3, X, Y),
        RankineVortex(5 + 5j, 2.0, 0.6),
        RankineVortex(4 + 6j, 1.5, 0.4, clockwise=True),
        LambOseenVortex(5 + 5j, 2.0, 0.6),
        LambOseenVortex(3 + 7j, 1.0, 0.4, clockwise=True),
    ]


@pytest.mark.parametrize("flow", all_flows(), ids=lambda f: f.name)
def test_jacobian_matches_central_differences(flow: Flowfield) -> None:
    rng = np.random.default_rng(1)
    r = rng.uniform(0, X, 50) + 1j * rng.uniform(0, Y, 50)
    if isinstance(flow, RankineVortex):
        # the Rankine Jacobian jumps on the core edge: stay clear of it
        rho = np.abs(r - flow.center)
        r = r[np.abs(rho - flow.core_radius) > 0.05]
    h = 1e-5
    f_x, f_y = flow.jacobian(r)
    fd_x = (flow.velocity(r + h) - flow.velocity(r - h)) / (2 * h)
    fd_y = (flow.velocity(r + 1j * h) - flow.velocity(r - 1j * h)) / (2 * h)
    scale = max(np.abs(fd_x).max(), np.abs(fd_y).max(), 1e-12)
    np.testing.assert_allclose(f_x, fd_x, rtol=1e-6, atol=1e-7 * scale)
    np.testing.assert_allclose(f_y, fd_y, rtol=1e-6, atol=1e-7 * scale)


@pytest.mark.parametrize("flow", all_flows(), ids=lambda f: f.name)
def test_vectorised_over_shapes_and_jsonable(flow: Flowfield) -> None:
    r = np.array([[1 + 2j, 3 + 4j, 5 + 5j], [9 + 1j, 0j, 10 + 10j]])
    v = flow.velocity(r)
    f_x, f_y = flow.jacobian(r)
    assert v.shape == f_x.shape == f_y.shape == r.shape
    assert np.iscomplexobj(v) and np.iscomplexobj(f_x) and np.iscomplexobj(f_y)
    np.testing.assert_array_equal(v[1, 2], flow.velocity(r[1, 2]))
    d = flow.describe()
    assert d["kind"] == flow.name
    json.dumps(d)
    assert flow.in_span == isinstance(flow, BasisFlow)
    assert (flow.coefficients is not None) == flow.in_span


def test_basis_flow_is_the_expansion() -> None:
    basis = CosineBasis(2, 5, X, Y)
    rng = np.random.default_rng(3)
    a = rng.standard_normal(10) + 1j * rng.standard_normal(10)
    flow = BasisFlow(basis, a)
    r = rng.uniform(0, X, 20) + 1j * rng.uniform(0, Y, 20)
    expected = np.zeros(20, dtype=complex)
    for j, (m, n) in enumerate((m, n) for m in range(2) for n in range(5)):
        expected += a[j] * np.cos(np.pi * m * r.imag / Y) * np.cos(np.pi * n * r.real / X)
    np.testing.assert_allclose(flow.velocity(r), expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(flow.coefficients, a)
    with pytest.raises(ValueError):
        flow.coefficients[0] = 0  # read-only
    with pytest.raises(ConfigError):
        BasisFlow(basis, a[:3])


@pytest.mark.parametrize("shape", [(2, 5), (10, 10)])
def test_random_basis_flow_max_speed(shape: tuple[int, int]) -> None:
    basis = CosineBasis(*shape, X, Y)
    flow = random_basis_flow(basis, np.random.default_rng(7), max_speed=0.5)
    xs = np.linspace(0, X, 601)
    fine = max(np.abs(flow.velocity(xs + 1j * y)).max() for y in np.linspace(0, Y, 601))
    assert abs(fine - 0.5) < 1e-3
    assert fine <= 0.5 + 1e-9
    # same seed, same flow
    again = random_basis_flow(basis, np.random.default_rng(7), max_speed=0.5)
    np.testing.assert_array_equal(again.coefficients, flow.coefficients)


def _relative_residual(flow: Flowfield, basis: CosineBasis) -> float:
    xs = np.linspace(0, X, 61)
    grid = (xs[None, :] + 1j * xs[:, None]).ravel()
    f = flow.velocity(grid)
    psi = basis.evaluate(grid)
    a, *_ = np.linalg.lstsq(psi, f, rcond=None)
    return float(np.linalg.norm(f - psi @ a) / np.linalg.norm(f))


@pytest.mark.parametrize("seed", range(3))
def test_fourier_flow_not_in_span(seed: int) -> None:
    flow = random_fourier_flow(X, Y, np.random.default_rng(seed), modes=8, max_speed=0.5)
    assert isinstance(flow, FourierFlow) and not flow.in_span
    assert abs(max_speed_on_domain(flow, X, Y) - 0.5) < 1e-6
    assert _relative_residual(flow, CosineBasis(2, 5, X, Y)) > 0.05
    assert _relative_residual(flow, CosineBasis(10, 10, X, Y)) > 0.01
    # sanity of the check itself: a basis flow is fitted exactly
    inside = random_basis_flow(CosineBasis(10, 10, X, Y), np.random.default_rng(seed))
    assert _relative_residual(inside, CosineBasis(10, 10, X, Y)) < 1e-10


@pytest.mark.parametrize("cls", [RankineVortex, LambOseenVortex])
def test_vortex_centre_peak_and_sense(cls: type) -> None:
    c, rc, vmax = 5 + 5j, 2.0, 0.6
    ccw = cls(c, rc, vmax)
    cw = cls(c, rc, vmax, clockwise=True)
    # finite (zero) at the centre, Jacobian finite there too
    assert ccw.velocity(c) == 0
    assert all(np.isfinite(j) for j in ccw.jacobian(c))
    # peak speed along a ray
    rho = np.linspace(0, 5, 20001)
    speed = np.abs(ccw.velocity(c + rho))
    assert abs(speed.max() - vmax) < 0.01 * vmax
    peak_at = rc if cls is RankineVortex else LAMB_OSEEN_PEAK_RADIUS * rc
    assert abs(rho[np.argmax(speed)] - peak_at) < 1e-3
    assert abs(max_speed_on_domain(ccw, X, Y) - vmax) < 0.01 * vmax
    # counter-clockwise by default: east of the centre the flow points north (+y)
    east = ccw.velocity(c + 1.0)
    assert east.imag > 0 and abs(east.real) < 1e-15
    # angular momentum Im(conj(z) f) > 0 everywhere for ccw, < 0 for cw
    rng = np.random.default_rng(2)
    r = rng.uniform(0, X, 100) + 1j * rng.uniform(0, Y, 100)
    assert np.all((np.conj(r - c) * ccw.velocity(r)).imag > 0)
    np.testing.assert_allclose(cw.velocity(r), -ccw.velocity(r))


def test_rankine_profile() -> None:
    v = RankineVortex(0j, 2.0, 0.6)
    np.testing.assert_allclose(np.abs(v.velocity(np.array([1.0, 2.0, 4.0]))), [0.3, 0.6, 0.3])


def test_lamb_oseen_near_centre_is_solid_body() -> None:
    v = LambOseenVortex(0j, 2.0, 0.6)
    z = np.array([1e-9, 1e-6j, 1e-3 + 1e-3j])
    omega = v.circulation / (2 * np.pi * v.core_radius**2)  # v_theta -> omega rho
    np.testing.assert_allclose(v.velocity(z), 1j * omega * z, rtol=1e-5)


def test_double_gyre_stream_function() -> None:
    g = DoubleGyre(0.3, X, Y)
    # no flow through the walls, divergence-free
    s = np.linspace(0, 10, 11)
    assert np.allclose(g.velocity(s + 0j).imag, 0) and np.allclose(g.velocity(s + 10j).imag, 0)
    assert np.allclose(g.velocity(0 + 1j * s).real, 0)
    assert np.allclose(g.velocity(10 + 1j * s).real, 0)
    f_x, f_y = g.jacobian(np.array([1.3 + 2.1j, 7.7 + 4.4j]))
    np.testing.assert_allclose(f_x.real + f_y.imag, 0, atol=1e-15)
    # u = -dpsi/dy at (X/4, 0): -A (pi/Y)
    np.testing.assert_allclose(g.velocity(2.5 + 0j), -0.3 * np.pi / Y)


def test_scaled_sets_max_speed() -> None:
    for flow in all_flows():
        assert abs(max_speed_on_domain(scaled(flow, 0.7, X, Y), X, Y) - 0.7) < 1e-9


def test_check_flow_refuses_strong_flows() -> None:
    assert check_flow(UniformFlow(0.5), X, Y) == pytest.approx(0.5)
    with pytest.raises(FlowTooStrongError, match=r"max \|f\| = 1\.03 at \(.*\) >= 1: the vehicles"):
        check_flow(UniformFlow(1.03j), X, Y)
    with pytest.raises(FlowTooStrongError, match="scale the flow below 1, e.g. max_speed = 0.5"):
        check_flow(RankineVortex(5 + 5j, 2.0, 1.0), X, Y)
    with pytest.raises(FlowTooStrongError):
        check_flow(UniformFlow(0.5), X, Y, limit=0.5)


def test_build_flow_kinds() -> None:
    basis = CosineBasis(2, 5, X, Y)
    specs = [
        {"kind": "basis", "max_speed": 0.5},
        {"kind": "fourier", "modes": 8, "max_speed": 0.5},
        {"kind": "uniform", "value": [0.3, -0.1]},
        {"kind": "double_gyre", "amplitude": 0.3},
        {"kind": "double_gyre", "max_speed": 0.4},
        {"kind": "rankine", "center": [5, 5], "core_radius": 2, "max_speed": 0.6},
        {"kind": "lamb_oseen", "center": [5, 5], "core_radius": 2, "max_speed": 0.6},
        {"kind": "lamb_oseen", "clockwise": True},
    ]
    for spec in specs:
        flow = build_flow(spec, basis, X, Y, np.random.default_rng(0))
        assert flow.name == spec["kind"]
        assert max_speed_on_domain(flow, X, Y) < 1
    uni = build_flow(specs[2], None, X, Y, np.random.default_rng(0))
    assert uni.velocity(1 + 1j) == 0.3 - 0.1j
    a = build_flow(specs[0], basis, X, Y, np.random.default_rng(5))
    b = build_flow(specs[0], basis, X, Y, np.random.default_rng(5))
    np.testing.assert_array_equal(a.coefficients, b.coefficients)
    assert a.in_span


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ({"kind": "vortex"}, "unknown flow kind 'vortex'; accepted kinds.*rankine"),
        ({"max_speed": 0.5}, "unknown flow kind None"),
        ({"kind": "basis", "maxspeed": 0.5}, r"does not take key\(s\) \['maxspeed'\].*max_speed"),
        ({"kind": "fourier", "modes": 2.5}, "fourier.modes must be a positive integer"),
        ({"kind": "uniform"}, "needs key 'value'"),
        ({"kind": "uniform", "value": [0.3]}, r"uniform.value must be a \[u, v\]"),
        ({"kind": "rankine", "max_speed": "fast"}, "rankine.max_speed must be a positive"),
        ({"kind": "rankine", "clockwise": 1}, "rankine.clockwise must be a bool"),
        ({"kind": "double_gyre", "amplitude": 0.3, "max_speed": 0.3}, "not both"),
    ],
)
def test_build_flow_refuses_bad_specs(spec: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        build_flow(spec, CosineBasis(2, 5, X, Y), X, Y, np.random.default_rng(0))


def test_build_flow_checks_strength() -> None:
    with pytest.raises(FlowTooStrongError):
        build_flow({"kind": "uniform", "value": [1.0, 0.2]}, None, X, Y, np.random.default_rng(0))
    with pytest.raises(FlowTooStrongError):
        build_flow({"kind": "fourier", "max_speed": 1.2}, None, X, Y, np.random.default_rng(0))
    with pytest.raises(ConfigError, match="needs a basis"):
        build_flow({"kind": "basis"}, None, X, Y, np.random.default_rng(0))


# ------------------------------------------------------------------ from a run description


def test_the_runs_flow_from_its_description() -> None:
    fig2 = load_spec("fig2")
    flow = flow_of_spec(fig2)
    assert isinstance(flow, BasisFlow) and flow.in_span
    assert flow.coefficients.shape == (fig2.basis.size,)
    assert abs(max_speed_on_domain(flow, X, Y) - 0.5) < 1e-3
    # the flow stream of the run seed: the same seed, the same flow
    np.testing.assert_array_equal(flow_of_spec(load_spec("fig2")).coefficients,
                                  flow.coefficients)
    other = flow_of_spec(load_spec("fig2", seed=1))
    assert not np.array_equal(other.coefficients, flow.coefficients)
    fig3 = flow_of_spec(load_spec("fig3"))
    assert isinstance(fig3, FourierFlow) and not fig3.in_span
    uniform = flow_of_spec(load_spec("fig2", ["flow.kind=uniform", "flow.value=[0.2, 0.1]"]))
    assert uniform.velocity(1 + 1j) == 0.2 + 0.1j
    # a domain of its own size
    wide = load_spec("fig2", ["domain.width=20.0", "flow.kind=double_gyre",
                              "flow.max_speed=0.4"])
    assert abs(max_speed_on_domain(flow_of_spec(wide), 20.0, Y) - 0.4) < 1e-3


def test_the_runs_flow_is_checked() -> None:
    with pytest.raises(FlowTooStrongError):
        flow_of_spec(load_spec("fig2", ["flow.max_speed=1.2"]))
    with pytest.raises(ConfigError, match="maxspeed"):
        flow_of_spec(load_spec("fig2", ["flow.maxspeed=0.5"]))
    with pytest.raises(ConfigError, match="unknown flow kind 'vortex'"):
        flow_of_spec(load_spec("fig2", ["flow.kind=vortex"]))
