"""Local flow measurement from two position fixes (docs/method.md, section 5).

A vehicle moves as ``dr/dt = e^{i theta} + f(r)``. Over one step of length
``dt`` its displacement is ``r(t) - r(t - dt) = int e^{i theta} dt + int f dt``,
so subtracting the self-propelled part leaves a measurement of the flow.

``paper`` (Peterson and Paley, eq. 11) takes the heading as constant over the
step::

    ftilde = (rtilde(t) - rtilde(t - dt)) / dt - e^{i theta(t)},

evaluated at ``rtilde(t)``. In a circular formation the heading turns at about
``omega0 s`` rad/s, which biases this by about ``omega0 dt / 2`` across the
course; the bias does not average out.

``exact`` (the default) subtracts the exact heading integral. The heading
turns at the constant rate ``u`` over the step (zero-order hold), so::

    int_{t-dt}^{t} e^{i theta} ds = (e^{i theta(t)} - e^{i theta(t-dt)}) / (i u)
                                  = dt e^{i theta(t-dt)} phi(u dt),
    phi(x) = (e^{i x} - 1) / (i x)      (phi(0) = 1),

and the measurement is evaluated at the midpoint of the two fixes, where the
flow average over the step is best represented. The turn rate is taken from the
two reported headings, ``u = wrap(theta(t) - theta(t-dt)) / dt``: the world
integrates the heading exactly, so this equals the command that was applied,
even when a command was lost and the world held an older one.

Noise: ``rtilde = r + g`` with ``g ~ CN(0, 2 sigma^2)``, so ``ftilde`` carries
``(g(t) - g(t-dt)) / dt`` with variance ``R = 2 sigma^2 / dt^2`` per axis.
"""

from __future__ import annotations

from typing import overload

import numpy as np

from agent.arrays import ComplexArray, FloatArray
from agent.errors import ConfigError

METHODS = ("exact", "paper")


def wrap_angle(angle: FloatArray) -> FloatArray:
    """Angle wrapped to ``[-pi, pi)``."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def heading_integral_factor(x: FloatArray) -> ComplexArray:
    """``phi(x) = (e^{i x} - 1) / (i x) = e^{i x / 2} sin(x / 2) / (x / 2)``  (``phi(0) = 1``).

    The second form has no cancellation near ``x = 0``: numpy's
    ``sinc(y) = sin(pi y) / (pi y)`` is exact at 0 and accurate to rounding
    for small ``y`` (``sin`` of a small argument loses nothing).
    """
    x = np.asarray(x, dtype=float)
    factor: ComplexArray = np.exp(0.5j * x) * np.sinc(x * (0.5 / np.pi))
    return factor


def flow_measurement(
    r_prev: ComplexArray,
    r_now: ComplexArray,
    theta_prev: FloatArray,
    theta_now: FloatArray,
    dt: float | FloatArray,
    method: str = "exact",
) -> tuple[ComplexArray, ComplexArray]:
    """Flow measurement ``ftilde`` and where it applies.

    Parameters
    ----------
    r_prev, r_now : complex arrays
        Measured positions ``rtilde(t - dt)`` and ``rtilde(t)``.
    theta_prev, theta_now : float arrays
        Headings (relative to the flow) at the two fixes.
    dt : float or float array
        Time between the fixes (of each agent's, after a gap).
    method : {"exact", "paper"}
        See the module docstring.

    Returns
    -------
    ftilde : complex array
        Measured flow.
    r_eval : complex array
        Position at which ``ftilde`` samples the flow.
    """
    if method == "paper":
        return (r_now - r_prev) / dt - np.exp(1j * theta_now), r_now
    if method == "exact":
        turn = wrap_angle(theta_now - theta_prev)
        self_motion = dt * np.exp(1j * theta_prev) * heading_integral_factor(turn)
        return (r_now - r_prev - self_motion) / dt, 0.5 * (r_prev + r_now)
    raise ConfigError(f"unknown measurement method {method!r}; expected one of {METHODS}")


@overload
def measurement_variance(sigma: float, dt: float) -> float: ...
@overload
def measurement_variance(sigma: FloatArray, dt: float) -> FloatArray: ...
def measurement_variance(sigma: float | FloatArray, dt: float) -> float | FloatArray:
    """Per-axis variance of ``ftilde``: ``R = 2 sigma^2 / dt^2`` (of every agent, for an
    array of ``sigma``)."""
    return 2.0 * sigma * sigma / (dt * dt)
