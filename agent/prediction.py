"""Latency compensation: where a vehicle will be when its command takes effect.

A realtime agent that is behind the world computes its command from a fix
that is ``m`` ticks old; the world has meanwhile applied the agent's previous
command, held, and applies the new one only from its next tick. Steering on
the old fix is a delay in the formation's feedback loop, and delay costs
formation: measured in the engine with commands applied 1, 2 and 3 steps
late, the centre spread grew from 0.016 to 0.037, 0.065 and 0.118 (median
after t = 60 s, fig2). The agent knows its own model, its held command and
its flow estimate, so it predicts its state ``m`` steps ahead and steers from
there (a Smith predictor; Smith 1957).

Over one step with the turn rate ``u`` held (``docs/method.md``, section 2)::

    theta(t + dt) = theta + u dt
    r(t + dt)     = r + dt e^{i theta} phi(u dt) + dt fhat(r + dt/2 e^{i theta}),
    phi(x) = (e^{i x} - 1) / (i x),

the heading integral exact and the flow taken at the half step.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from agent.measurement import heading_integral_factor


def predict_motion(
    position: np.ndarray,
    heading: np.ndarray,
    turn_rate: np.ndarray,
    flow: Callable[[np.ndarray], np.ndarray],
    dt: float,
    steps: int,
) -> tuple[np.ndarray, np.ndarray]:
    """``steps`` steps of the vehicle model with ``turn_rate`` held, in the estimated flow.

    Parameters
    ----------
    position, heading, turn_rate : arrays (A,)
    flow : callable
        ``fhat(r)`` for positions ``(A,)`` (the agent's clipped estimate).
    dt : float
    steps : int
        ``>= 0``; 0 returns the inputs.
    """
    for _ in range(steps):
        unit = np.exp(1j * heading)
        midpoint = position + 0.5 * dt * unit
        position = position + dt * unit * heading_integral_factor(turn_rate * dt) \
            + dt * flow(midpoint)
        heading = heading + turn_rate * dt
    return position, heading
