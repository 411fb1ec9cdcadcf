"""Vehicle dynamics, GPS and initial conditions of the simulated world (docs/method.md, section 2).

Each vehicle obeys (Peterson and Paley, eq. 1)

    dr/dt = e^{i theta} + f(r),        dtheta/dt = u,

with the turn-rate command ``u`` held constant over a step (zero-order hold).

Integration scheme (derived here; docs/method.md, section 2 asks for "RK4 or better").
Under the hold the heading is exact, ``theta(s) = theta0 + u s``, and so is its
contribution to the position,

    E(s) = int_0^s e^{i theta(sigma)} d sigma = e^{i theta0} (e^{i u s} - 1) / (i u)
         = s e^{i (theta0 + u s / 2)} sinc(u s / 2),                      (sinc x = sin x / x)

(``E(s) = s e^{i theta0}`` when ``u = 0``). Writing ``r(s) = E(s) + w(s)`` leaves
``dw/ds = f(E(s) + w)``, ``w(0) = r0``, which is integrated by classical RK4
with stages at ``s = 0, dt/2, dt/2, dt``:

    k1 = f(r0 + E(0)),               k2 = f(r0 + E(dt/2) + dt/2 k1),
    k3 = f(r0 + E(dt/2) + dt/2 k2),   k4 = f(r0 + E(dt) + dt k3),
    r1 = r0 + E(dt) + dt/6 (k1 + 2 k2 + 2 k3 + k4).

This is fourth-order RK4 using the exact ``theta(s)`` at the stage times, and
it is exact in zero flow (a circle of radius ``1/|u|``) and in a uniform flow.
Plain RK4 on ``dr/dt`` would instead integrate ``e^{i theta(s)}`` by Simpson's
rule, whose relative chord error ``(u dt)^4 / 2880`` (3.5e-8 at ``u dt = 0.1``)
would bias the formation radius.
"""

from __future__ import annotations

import numpy as np

from agent.errors import ConfigError
from simworld.flowfields import Flowfield

__all__ = [
    "heading_displacement",
    "inertial_velocity",
    "initial_conditions",
    "measure_positions",
    "step_vehicles",
]


def inertial_velocity(
    r: np.ndarray | complex, theta: np.ndarray | float, flow: Flowfield
) -> np.ndarray:
    """Inertial velocity ``rdot = s e^{i gamma} = e^{i theta} + f(r)`` (docs/method.md,
    section 2)."""
    return np.exp(1j * np.asarray(theta, dtype=float)) + flow.velocity(r)


def heading_displacement(theta0: np.ndarray | float, u: np.ndarray | float, s: float) -> np.ndarray:
    """``E(s) = int_0^s e^{i (theta0 + u sigma)} d sigma``, exact and stable at ``u = 0``.

    ``E(s) = s e^{i (theta0 + u s / 2)} sin(u s / 2) / (u s / 2)``; numpy's
    ``sinc(x) = sin(pi x) / (pi x)`` is evaluated at ``u s / (2 pi)``.
    """
    theta0 = np.asarray(theta0, dtype=float)
    u = np.asarray(u, dtype=float)
    return s * np.exp(1j * (theta0 + 0.5 * u * s)) * np.sinc(u * s / (2 * np.pi))


def step_vehicles(
    r: np.ndarray | complex,
    theta: np.ndarray | float,
    u: np.ndarray | float,
    dt: float,
    flow: Flowfield,
    t: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Advance all vehicles by ``dt`` with the commands ``u`` held (see the module docstring).

    Parameters
    ----------
    r : complex array (N,)
        Positions at the start of the step.
    theta : float array (N,)
        Headings relative to the flow. They are not wrapped, so ``theta`` stays
        a continuous function of time.
    u : float array (N,) or float
        Turn-rate commands, held constant over the step.
    dt : float
        Step length, ``> 0``.
    flow : Flowfield
        The true flow; one that changes is taken at the RK4 stage times ``t``,
        ``t + dt/2`` and ``t + dt`` (docs/method.md, section 4b).
    t : float
        Time at the start of the step (s).

    Returns
    -------
    r_next : complex array (N,)
    theta_next : float array (N,)
        ``theta + u dt``, exact under the hold.
    """
    if not (isinstance(dt, int | float | np.integer | np.floating) and np.isfinite(dt) and dt > 0):
        raise ConfigError(f"dt must be a positive finite number, got {dt!r}")
    r, theta, u = np.broadcast_arrays(
        np.asarray(r, dtype=complex), np.asarray(theta, dtype=float), np.asarray(u, dtype=float)
    )
    half = 0.5 * dt
    e_half = heading_displacement(theta, u, half)
    # the second half-step turns the first one by u dt / 2: E(dt) = E(dt/2) (1 + e^{i u dt/2})
    e_full = e_half * (1.0 + np.exp(1j * (u * half)))
    start, middle, end = flow.at(t), flow.at(t + half), flow.at(t + dt)
    k1 = start.velocity(r)
    k2 = middle.velocity(r + e_half + half * k1)
    k3 = middle.velocity(r + e_half + half * k2)
    k4 = end.velocity(r + e_full + dt * k3)
    r_next = r + e_full + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return r_next, theta + u * dt


def measure_positions(
    r: np.ndarray | complex, sigma: float | np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """GPS fix ``r + g`` with ``g ~ CN(0, 2 sigma^2)`` (``docs/method.md``, section 2).

    That is independent ``N(0, sigma^2)`` noise on ``x`` and on ``y``; ``sigma``
    is one number or one per vehicle. Draw order (fixed): one
    ``rng.standard_normal((2,) + r.shape)`` call, row 0 for ``x`` and row 1 for
    ``y``. The draw happens even when ``sigma = 0`` so the generator's stream
    does not depend on ``sigma``.
    """
    values = np.asarray(sigma, dtype=float) if isinstance(
        sigma, int | float | np.integer | np.floating | np.ndarray) else None
    if values is None or not np.all(np.isfinite(values)) or not np.all(values >= 0):
        raise ConfigError(f"GPS sigma must be non-negative finite numbers, got {sigma!r}")
    r = np.asarray(r, dtype=complex)
    z = rng.standard_normal((2, *r.shape))
    return r + values * (z[0] + 1j * z[1])


def initial_conditions(
    n: int,
    rng: np.random.Generator,
    center: complex,
    spread: float = 1.0,
    shape: str = "disc",
    bounds: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Random start: positions about ``center``, headings uniform (``docs/method.md``, section 9).

    ``shape = "gaussian"``: independent ``N(0, spread^2)`` per axis, clipped into
    the domain ``[0, X] x [0, Y]`` given by ``bounds``, so that the paths into
    formation cross the domain and sample the flow. ``shape = "disc"``: uniform
    over a disc of radius ``spread``.

    Draw order (fixed): one ``w = rng.random((3, n))`` call (disc), or one
    ``rng.standard_normal((2, n))`` and one ``rng.random(n)`` call (gaussian).
    Disc: ``r = center + spread sqrt(w_0) e^{2 pi i w_1}`` (the square root makes
    the density uniform over the area) and ``theta = 2 pi w_2``.

    Returns
    -------
    r : complex array (n,)
    theta : float array (n,)
    """
    if not isinstance(n, int | np.integer) or isinstance(n, bool) or n < 1:
        raise ConfigError(f"number of agents must be a positive integer, got {n!r}")
    if not (
        isinstance(spread, int | float | np.integer | np.floating)
        and np.isfinite(spread)
        and spread >= 0
    ):
        raise ConfigError(f"spread must be a non-negative finite number, got {spread!r}")
    if shape == "disc":
        w = rng.random((3, n))
        r = complex(center) + spread * np.sqrt(w[0]) * np.exp(2j * np.pi * w[1])
        return r, 2 * np.pi * w[2]
    if shape != "gaussian":
        raise ConfigError(f"start shape must be 'gaussian' or 'disc', got {shape!r}")
    offsets = rng.standard_normal((2, n))
    theta = 2 * np.pi * rng.random(n)
    x = center.real + spread * offsets[0]
    y = center.imag + spread * offsets[1]
    if bounds is not None:
        x, y = np.clip(x, 0.0, bounds[0]), np.clip(y, 0.0, bounds[1])
    return x + 1j * y, theta
