"""Latency compensation: where a vehicle will be when its command takes effect.

A realtime agent that is behind the world computes its command from a fix
that is ``m`` ticks old. The world has meanwhile gone on with the commands
this agent sent before, and applies the new one only from its next tick.
Steering on the old fix puts a delay into the formation's feedback loop, and
delay costs formation. The agent knows its own model, the commands it sent
and when, and its flow estimate, so it predicts its state ``m`` steps ahead
and steers from there (a Smith predictor; Smith 1957).

The commands matter, not just the last one: the world applies, over each
step, the newest command it had at that step's end, so the ``m`` steps ahead
run on the commands still in flight (:func:`in_flight_turn_rates`), oldest
first. Measured in the engine (fig2, centre spread, median after t = 60 s,
commands arriving in order ``m`` steps late): without prediction, 0.052 at
``m = 1`` and flown apart (19) at ``m = 5``; predicting with the last command
held, 0.021 at ``m = 1`` but flown apart (16) at ``m = 4``; predicting with
the commands in flight, 0.021, 0.020, 0.022 and 0.029 at ``m`` = 1, 4, 6 and
4 to 8. With the command held at the step's middle (``docs/method.md`` (3.5);
finite_time, median after t = 40 s of a 60 s run): held, 0.025 at ``m = 4`` and
flown apart (6.1) at ``m = 5``; in flight, 0.017, 0.025, 0.025 and 0.093 at
``m`` = 4, 5, 6 and 8.

Over one step with the turn rate ``u`` held (``docs/method.md``, section 2)::

    theta(t + dt) = theta + u dt
    r(t + dt)     = r + dt e^{i theta} phi(u dt) + dt fhat(r + dt/2 e^{i theta}),
    phi(x) = (e^{i x} - 1) / (i x),

the heading integral exact and the flow taken at the half step.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from agent.arrays import ComplexArray, FloatArray
from agent.measurement import heading_integral_factor


def predict_motion(
    position: ComplexArray,
    heading: FloatArray,
    turn_rate: FloatArray,
    flow: Callable[[ComplexArray], ComplexArray],
    dt: float,
    steps: int,
) -> tuple[ComplexArray, FloatArray]:
    """``steps`` steps of the vehicle model in the estimated flow.

    Parameters
    ----------
    position, heading : arrays (A,)
    turn_rate : array (A,) or (steps, A)
        The turn rate held over every step, or the one of each step (the commands
        in flight, oldest first).
    flow : callable
        ``fhat(r)`` for positions ``(A,)`` (the agent's clipped estimate).
    dt : float
    steps : int
        ``>= 0``; 0 returns the inputs.
    """
    rates = np.asarray(turn_rate, dtype=float)
    if rates.ndim == np.ndim(heading):
        rates = np.broadcast_to(rates, (steps, *rates.shape))
    if rates.shape[0] < steps:
        raise ValueError(f"turn rates for {rates.shape[0]} steps, {steps} asked")
    for rate in rates[:steps]:
        unit = np.exp(1j * heading)
        midpoint = position + 0.5 * dt * unit
        position = position + dt * unit * heading_integral_factor(rate * dt) \
            + dt * flow(midpoint)
        heading = heading + rate * dt
    return position, heading


def in_flight_turn_rates(sent: Sequence[tuple[float, float]], since: float, tick: float,
                         steps: int, before: float = 0.0) -> FloatArray:
    """The turn rates the world applies over the ``steps`` steps after a fix.

    The world advances step ``s + j`` to ``s + j + 1`` at about
    ``since + (j + 1) tick`` (``since``: when the fix of step ``s`` came) with
    the newest command it has then, so that step runs on the newest command
    sent before that time.

    Parameters
    ----------
    sent : sequence of (time, turn rate)
        The commands this agent sent, oldest first (monotonic seconds; a copy
        delayed on purpose counts from when it leaves).
    since, tick : float
    steps : int
    before : float
        What the world holds before the first command in ``sent``.

    Returns
    -------
    float array (steps, 1)
    """
    rates = np.empty((max(steps, 0), 1))
    current, index = before, 0
    for j in range(max(steps, 0)):
        bound = since + (j + 1) * tick
        while index < len(sent) and sent[index][0] < bound:
            current = sent[index][1]
            index += 1
        rates[j, 0] = current
    return rates
