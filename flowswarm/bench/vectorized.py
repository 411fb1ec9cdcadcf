"""A straightforward vectorized implementation of the agents: the yardstick of the engine.

The agent side of the method written from ``docs/method.md`` alone, in plain
numpy, every array with a leading agent axis ``N``: information matrices
``I`` (N, l, l), vectors ``i`` (N, l) complex, estimates ``ahat`` (N, l), and
the PI consensus state ``tau``, ``eta`` (N, d). One function per item of the
step (docs/method.md, section 8); neighbour sums are products with the
in-neighbour Laplacian ``L = D_in - A`` (docs/method.md, section 1), the filter is solved
with ``np.linalg.solve``. It imports nothing of the core's agent side (no
:mod:`agent.step`, :mod:`agent.consensus`, :mod:`agent.information`,
:mod:`agent.steering`), so it is also an independent check of the engine:
on a fault-free run both give the same numbers up to rounding. Only the world
(:class:`simworld.truth.Truth`: the same flow, motion and noisy fixes) and
the run description's parameters are shared.

What the presets fig2 and fig3 run by default, and nothing else: PI
consensus, the Laplacian formation law, the ``exact`` measurement, no faults
(:func:`check_supported` refuses the rest). Unlike the engine it does not
catch an indefinite ``I`` (the engine keeps the previous estimate and counts
a solve failure; with the default prior it never happens on either preset).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np

from agent.errors import ConfigError
from agent.spec import RunSpec
from simworld.truth import Truth, build_flow


class Model(NamedTuple):
    """The constants of a run: sizes, basis wavenumbers, Laplacian, gains, weights."""

    n: int
    ky: np.ndarray  # pi m / Y, (mbar,)
    kx: np.ndarray  # pi n / X, (nbar,)
    laplacian: np.ndarray  # (N, N), L = D_in - A
    weight: np.ndarray  # 1 / R_k = dt^2 / (2 sigma_k^2), (N,)
    rows: np.ndarray  # upper triangle (row-major) of an l x l matrix
    cols: np.ndarray
    k_p: float
    k_i: float
    xi: float
    h: float
    rounds: int
    dt: float
    omega0: float
    gain: float
    clip: float
    prior: float


def check_supported(spec: RunSpec) -> None:
    """Refuse what this implementation does not run (anything but the presets' defaults)."""
    wrong = [f"{key} = {value!r}" for key, value, wanted in (
        ("consensus.method", spec.consensus.method, "pi"),
        ("formation.law", spec.formation.law, "laplacian"),
        ("estimator.measurement", spec.estimator.measurement, "exact"),
    ) if value != wanted]
    if spec.faults.active:
        wrong.append("injected faults")
    if wrong:
        raise ConfigError("the vectorized implementation runs consensus.method = pi, "
                          "formation.law = laplacian, estimator.measurement = exact and no "
                          f"faults only; this run has {', '.join(wrong)}")


def build_model(spec: RunSpec) -> Model:
    """The constants of ``spec`` (checked by :func:`check_supported`)."""
    check_supported(spec)
    b, n, rounds = spec.basis, spec.agents, spec.rounds
    adjacency = np.zeros((n, n))
    for k, neighbours in enumerate(spec.graph.in_neighbours):
        adjacency[k, list(neighbours)] = 1.0
    rows, cols = np.triu_indices(b.size)
    return Model(
        n=n, ky=np.pi * np.arange(b.first_index, b.first_index + b.mbar) / b.height,
        kx=np.pi * np.arange(b.first_index, b.first_index + b.nbar) / b.width,
        laplacian=np.diag(adjacency.sum(axis=1)) - adjacency,
        weight=spec.dt**2 / (2.0 * spec.sigma**2), rows=rows, cols=cols,
        k_p=float(spec.consensus.k_p), k_i=float(spec.consensus.k_i),
        xi=float(spec.consensus.xi), h=spec.dt / rounds, rounds=rounds, dt=spec.dt,
        omega0=spec.omega0, gain=float(spec.formation.gain),
        clip=float(spec.estimator.clip), prior=spec.prior_information)


def basis(m: Model, r: np.ndarray, gradient: bool = False):
    """``psi`` at ``r`` (N,), and with ``gradient`` ``d psi/dx``, ``d psi/dy``, each (N, l).

    docs/method.md, section 4, (4.1), (4.2): ``psi_j(r) = cos(pi m y / Y) cos(pi n x / X)``,
    ``j = (m - first) nbar + (n - first)``.
    """
    cy, cx = np.cos(np.outer(r.imag, m.ky)), np.cos(np.outer(r.real, m.kx))
    psi = (cy[:, :, None] * cx[:, None, :]).reshape(len(r), -1)
    if not gradient:
        return psi
    sy, sx = np.sin(np.outer(r.imag, m.ky)), np.sin(np.outer(r.real, m.kx))
    dpsi_dx = -(cy[:, :, None] * (m.kx * sx)[:, None, :]).reshape(len(r), -1)
    dpsi_dy = -((m.ky * sy)[:, :, None] * cx[:, None, :]).reshape(len(r), -1)
    return psi, dpsi_dx, dpsi_dy


def measure(m: Model, r0, r1, theta0, theta1) -> np.ndarray:
    """This step's consensus input ``tau0 = [triu(C), Re y, Im y]`` (N, d) from two fixes.

    docs/method.md, section 5 (5.2), (5.3); section 6 (6.1), (6.2); section 7 (7.1)::

        ftilde = (r1 - r0 - dt e^{i theta0} phi(u dt)) / dt,   u dt = wrap(theta1 - theta0),
        phi(x) = e^{i x/2} sin(x/2) / (x/2),     applied at (r0 + r1) / 2,
        C = psi psi^T / R,   y = psi ftilde / R.
    """
    turn = (theta1 - theta0 + np.pi) % (2.0 * np.pi) - np.pi
    phi = np.exp(0.5j * turn) * np.sinc(turn / (2.0 * np.pi))
    ftilde = (r1 - r0 - m.dt * np.exp(1j * theta0) * phi) / m.dt
    psi = basis(m, 0.5 * (r0 + r1))
    C = psi[:, :, None] * psi[:, None, :] * m.weight[:, None, None]
    y = psi * (ftilde * m.weight)[:, None]
    return np.concatenate([C[:, m.rows, m.cols], y.real, y.imag], axis=1)


def estimated_flow(m: Model, ahat: np.ndarray, r: np.ndarray, gradient: bool = False):
    """``fhat = psi^T ahat`` (and its gradient) at ``r``, clipped (docs/method.md, section 3).

    Where ``|fhat| > clip``, ``fhat`` and its gradient are scaled by ``clip / |fhat|``.
    """
    values = basis(m, r, gradient)
    f, *grad = (np.einsum("kj,kj->k", g, ahat) for g in (values if gradient else [values]))
    speed = np.abs(f)
    scale = np.where(speed > m.clip, m.clip / np.maximum(speed, 1e-300), 1.0)
    return (f * scale, *(g * scale for g in grad)) if gradient else f * scale


def centres(m: Model, r, theta, f) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Speed ``s``, course ``e^{i gamma}`` (2.2) and centre ``c`` (3.1); docs/method.md, section 3::

        s e^{i gamma} = e^{i theta} + fhat,     c = r + (i / omega0) e^{i gamma}.
    """
    velocity = np.exp(1j * theta) + f
    speed = np.abs(velocity)
    course = velocity / speed
    return speed, course, r + (1j / m.omega0) * course


def pi_rounds(m: Model, tau, eta, tau0) -> tuple[np.ndarray, np.ndarray]:
    """``p`` Euler rounds of the PI consensus, ``tau0`` held (docs/method.md, section 7, (7.4))::

        tau' = tau + h (xi (tau0 - tau) - K_P L tau + K_I L eta),   eta' = eta - h K_I L tau.
    """
    for _ in range(m.rounds):
        l_tau, l_eta = m.laplacian @ tau, m.laplacian @ eta
        tau, eta = (tau + m.h * (m.xi * (tau0 - tau) - m.k_p * l_tau + m.k_i * l_eta),
                    eta - (m.h * m.k_i) * l_tau)
    return tau, eta


def filter_update(m: Model, I, i, tau) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``I += N Cbar``, ``i += N ybar`` (6.4), ``ahat = I^{-1} i`` (docs/method.md, section 6)."""
    size = I.shape[-1]
    packed = m.rows.size
    Cbar = np.empty_like(I)
    Cbar[:, m.rows, m.cols] = tau[:, :packed]
    Cbar[:, m.cols, m.rows] = tau[:, :packed]
    I = I + m.n * Cbar
    i = i + m.n * (tau[:, packed:packed + size] + 1j * tau[:, packed + size:])
    solution = np.linalg.solve(I, np.stack([i.real, i.imag], axis=-1))
    return I, i, solution[..., 0] + 1j * solution[..., 1]


def command(m: Model, r, theta, ahat, c) -> np.ndarray:
    """The turn rate held over the step: the law at the step's middle (docs/method.md,
    (3.5)), ``u = law(r_m, theta_m)`` with, three times over from ``u = law(r, theta)``,

        theta_m = theta + u dt/2,
        r_m = r + (dt/2) (e^{i theta} (e^{i u dt/2} - 1) / (i u dt/2) + fhat(r)),

    the neighbours' centres those of this step's round 0 and the agent's own its centre
    at ``(r_m, theta_m)``.
    """
    f_start = estimated_flow(m, ahat, r)
    u = law(m, r, theta, ahat, c, c)
    half = 0.5 * m.dt
    for _ in range(3):
        x = u * half
        factor = np.where(x == 0, 1.0 + 0j, (np.exp(1j * x) - 1) / (1j * np.where(x == 0, 1, x)))
        r_m = r + half * (np.exp(1j * theta) * factor + f_start)
        theta_m = theta + x
        _, _, own = centres(m, r_m, theta_m, estimated_flow(m, ahat, r_m))
        u = law(m, r_m, theta_m, ahat, c, own)
    return u


def law(m: Model, r, theta, ahat, c, own) -> np.ndarray:
    """Turn rate of the Laplacian law on the estimated flow (docs/method.md, section 3)::

        nu = omega0 (s + K <(L c)_k, e^{i gamma}>),
        u = (s nu - <i e^{i gamma}, fdot>) / (s - <e^{i gamma}, f>),
        fdot = f_x Re(rdot) + f_y Im(rdot),     rdot = s e^{i gamma},

    with ``<a, b> = Re(conj(a) b)`` (1.1), ``c`` the centres of this step's round 0 and
    ``own`` the agent's own centre in ``(L c)_k = deg_k own_k - sum_j c_j``.
    """
    f, f_x, f_y = estimated_flow(m, ahat, r, gradient=True)
    speed, course, _ = centres(m, r, theta, f)
    offset = m.laplacian @ c + np.diag(m.laplacian) * (own - c)
    nu = m.omega0 * (speed + m.gain * (offset.real * course.real + offset.imag * course.imag))
    rdot = speed * course
    fdot = f_x * rdot.real + f_y * rdot.imag
    across = -course.imag * fdot.real + course.real * fdot.imag  # <i e^{i gamma}, fdot>
    along = course.real * f.real + course.imag * f.imag  # <e^{i gamma}, f>
    return (speed * nu - across) / (speed - along)


def run_vectorized(spec: RunSpec, steps: int | None = None, every: int | None = None) -> dict:
    """Run ``steps`` world steps (default: the whole run), all agents at once.

    Step ``s``: the fixes; ``tau0`` from the fixes of ``s - 1`` and ``s`` (none at
    step 0); the centres from the previous estimate; the PI rounds
    (``tau = tau0``, ``eta = 0`` at step 0); the filter; the commands, which the
    world holds over the next step (docs/method.md, section 8).

    Returns
    -------
    dict
        ``estimates`` (records, N, l) and ``commands`` (records, N) at the steps
        ``recorded`` (every ``every`` steps, default ``output.metrics_every``, and
        the last, as the engine records them); ``wall_s`` and ``cpu_s`` of the
        step loop (set-up excluded) and ``steps`` (``steps + 1`` ran, step 0 included).
    """
    m = build_model(spec)
    steps = spec.steps if steps is None else int(steps)
    every = int(spec.output.metrics_every) if every is None else int(every)
    n, size = m.n, spec.basis.size
    truth = Truth(spec, build_flow(spec))
    I = np.broadcast_to(m.prior * np.eye(size), (n, size, size)).copy()
    i = np.zeros((n, size), dtype=complex)
    ahat = np.zeros((n, size), dtype=complex)
    channels = m.rows.size + 2 * size
    tau, eta = np.zeros((n, channels)), np.zeros((n, channels))
    r0 = theta0 = None
    estimates, commands, recorded = [], [], []
    wall, cpu = time.perf_counter(), time.process_time()
    for step in range(steps + 1):
        fix = truth.fixes()
        r, theta = fix.position, fix.heading
        tau0 = np.zeros((n, channels)) if r0 is None else measure(m, r0, r, theta0, theta)
        f = estimated_flow(m, ahat, r)  # the previous estimate's flow, clipped
        c = centres(m, r, theta, f)[2]
        if step == 0:
            tau, eta = tau0.copy(), np.zeros((n, channels))
        tau, eta = pi_rounds(m, tau, eta, tau0)
        I, i, ahat = filter_update(m, I, i, tau)
        u = command(m, r, theta, ahat, c)
        if step % every == 0 or step == steps:
            estimates.append(ahat)
            commands.append(u)
            recorded.append(step)
        if step < steps:
            truth.advance(u)
        r0, theta0 = r, theta
    return {
        "estimates": np.array(estimates),
        "commands": np.array(commands),
        "recorded": recorded,
        "wall_s": time.perf_counter() - wall,
        "cpu_s": time.process_time() - cpu,
        "steps": steps,
    }
