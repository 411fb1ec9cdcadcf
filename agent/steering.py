"""Circular-formation steering in a (known or estimated) flow (docs/method.md, section 3).

Vehicle: ``dr/dt = e^{i theta} + f(r)``, ``dtheta/dt = u``. Inertial speed and
course: ``s e^{i gamma} = e^{i theta} + f``. Circle centre (Peterson and
Paley, after Sepulchre, Paley and Leonard 2008)::

    c_k = r_k + (i / omega0) e^{i gamma_k}

Course-rate laws ``nu_k`` (``dgamma_k/dt = nu_k``), ``K > 0``:

- all-to-all (the note's eq. 2): ``nu_k = omega0 (s_k + K <P_k c, e^{i gamma_k}>)``,
  ``P_k c = c_k - mean_j c_j``. With ``S = 1/2 <c, P c>``,
  ``dS/dt = -K sum_k <P_k c, e^{i gamma_k}>^2 <= 0``.
- Laplacian: ``P_k c`` replaced by ``(L c)_k = sum_{j in N_k} (c_k - c_j)`` over
  a symmetric graph (Sepulchre, Paley and Leonard 2008).
- consensus: ``P_k c`` replaced by ``c_k - cbar_k``, ``cbar_k`` a dynamic-consensus
  estimate of the mean centre.

From the course rate to the turn rate: differentiating
``s e^{i gamma} = e^{i theta} + f`` and taking the part across the course,
``s nu = u cos(theta - gamma) + <i e^{i gamma}, fdot>``, so::

    u_k = (s_k nu_k - <i e^{i gamma_k}, fdot_k>) / (s_k - <e^{i gamma_k}, f_k>),
    fdot_k = f_x Re(rdot_k) + f_y Im(rdot_k),   rdot_k = s_k e^{i gamma_k},

where ``<a, b> = Re(conj(a) b)`` and the denominator is ``cos(theta - gamma)``,
positive while ``|f| < 1``.
"""

from __future__ import annotations

import numpy as np

from agent.arrays import ComplexArray, FloatArray


def inner(a: ComplexArray, b: ComplexArray) -> FloatArray:
    """``<a, b> = Re(conj(a) b)``: the real inner product of complex numbers as vectors."""
    return a.real * b.real + a.imag * b.imag


def clip_flow(
    flow: ComplexArray, flow_x: ComplexArray, flow_y: ComplexArray, limit: float
) -> tuple[ComplexArray, ComplexArray, ComplexArray]:
    """Scale an estimated flow (and its gradient) down to ``|fhat| <= limit``.

    Early estimates can be wild; ``|fhat| >= 1`` makes the turn-rate law
    singular. The gradient is scaled by the same factor, as if the whole local
    field were scaled.
    """
    speed = np.abs(flow)
    scale = np.where(speed > limit, limit / np.maximum(speed, 1e-300), 1.0)
    return flow * scale, flow_x * scale, flow_y * scale


def course(theta: FloatArray, flow: ComplexArray) -> tuple[FloatArray, ComplexArray]:
    """Inertial speed ``s`` and unit course ``e^{i gamma}`` from ``e^{i theta} + f``."""
    velocity = np.exp(1j * theta) + flow
    speed = np.abs(velocity)
    return speed, velocity / speed


def circle_centre(r: ComplexArray, course_unit: ComplexArray, omega0: float) -> ComplexArray:
    """``c = r + (i / omega0) e^{i gamma}``."""
    return r + (1j / omega0) * course_unit


def course_rate(
    speed: FloatArray,
    course_unit: ComplexArray,
    centre_offset: ComplexArray,
    omega0: float,
    gain: float,
) -> FloatArray:
    """``nu = omega0 (s + K <Pc, e^{i gamma}>)``, with ``Pc`` the centre offset of the law."""
    return omega0 * (speed + gain * inner(centre_offset, course_unit))


def turn_rate(
    speed: FloatArray,
    course_unit: ComplexArray,
    desired_course_rate: FloatArray,
    flow: ComplexArray,
    flow_x: ComplexArray,
    flow_y: ComplexArray,
) -> FloatArray:
    """``u = (s nu - <i e^{i gamma}, fdot>) / (s - <e^{i gamma}, f>)``."""
    rdot = speed * course_unit
    flow_rate = flow_x * rdot.real + flow_y * rdot.imag
    numerator = speed * desired_course_rate - inner(1j * course_unit, flow_rate)
    return numerator / (speed - inner(course_unit, flow))


