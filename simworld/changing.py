"""Flows that change while the swarm flies (docs/method.md, section 4b).

The note's flow is steady. A real current turns at a front or weakens with the
tide, so a run may give any steady flow a change in time:

    f(r, t) = s(t) e^{i phi(t)} f0(r, t)

- a **turn**: ``phi(t) = degrees * pi / 180`` from ``t >= at`` on, 0 before (a
  front). A flow in the span of the basis stays in it: its coefficients turn
  with it, ``a -> e^{i phi} a``;
- a **drift** of the strength: ``s(t)`` goes linearly from ``a`` at ``t = 0``
  to ``b`` at the end of the run, and holds there;
- ``f0`` may change by itself: the periodic double gyre
  (:class:`simworld.flowfields.DoubleGyre` with ``epsilon``).

:meth:`ChangingFlow.at` gives the steady flow of an instant; the world's RK4
step asks for it at the sub-step times ``t``, ``t + dt/2`` and ``t + dt``
(:func:`simworld.dynamics.step_vehicles`), and every metric compares with the
truth of its own time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np

from agent.errors import ConfigError, FlowTooStrongError
from simworld.flowfields import Flowfield, Jacobian, check_flow, max_speed_on_domain

__all__ = ["CHANGE_KEYS", "ChangingFlow", "Rotated", "with_changes"]

#: keys any ``[flow]`` kind takes for a change in time, with what they mean (``flowswarm keys``)
CHANGE_KEYS = {
    "turn": ("{ at = <s>, degrees = <number> }",
             "a front: from t >= at the flow is turned by degrees"),
    "strength": ("[a, b], both >= 0",
                 "a drift: the flow scaled by a at t = 0, linearly to b at the run's end"),
}


@dataclass(frozen=True)
class Rotated(Flowfield):
    """``e^{i phase} f(r)``: a steady flow turned by ``phase`` radians.

    Multiplying by a constant complex number turns every velocity (and both
    columns of the Jacobian) by the same angle; coefficients in a basis turn
    alike, so a flow in the span stays in it.
    """

    base: Flowfield
    phase: float

    name: ClassVar[str] = "rotated"

    @property
    def in_span(self) -> bool:  # type: ignore[override]
        return self.base.in_span

    @property
    def _turn(self) -> complex:
        return complex(np.exp(1j * self.phase))

    @property
    def coefficients(self) -> np.ndarray | None:
        base = self.base.coefficients
        return None if base is None else base * self._turn

    def velocity(self, r: np.ndarray | complex) -> np.ndarray:
        return self._turn * self.base.velocity(r)

    def jacobian(self, r: np.ndarray | complex) -> Jacobian:
        f_x, f_y = self.base.jacobian(r)
        return self._turn * f_x, self._turn * f_y

    def describe(self) -> dict:
        return {"kind": self.name, "degrees": math.degrees(self.phase),
                "base": self.base.describe()}

    def scaled_by(self, factor: float) -> Rotated:
        return Rotated(self.base.scaled_by(factor), self.phase)


@dataclass(frozen=True)
class ChangingFlow(Flowfield):
    """A steady (or periodic) flow ``base`` with a turn and a drift of its strength.

    Parameters
    ----------
    base : Flowfield
        ``f0``; its own :meth:`~Flowfield.at` is asked too (the periodic gyre).
    duration : float
        The run's length ``T`` (s): the drift ends there.
    turn_at, turn_degrees : float or None, float
        The front: from ``t >= turn_at`` the flow is turned by ``turn_degrees``.
    strength : (float, float)
        ``(a, b)``: ``s(t) = a + (b - a) min(t / T, 1)``.

    ``velocity`` and ``jacobian`` are the flow at ``t = 0``; use :meth:`at`.
    """

    base: Flowfield
    duration: float
    turn_at: float | None = None
    turn_degrees: float = 0.0
    strength: tuple[float, float] = (1.0, 1.0)

    name: ClassVar[str] = "changing"
    changes: ClassVar[bool] = True

    @property
    def in_span(self) -> bool:  # type: ignore[override]
        return self.base.in_span

    @property
    def coefficients(self) -> np.ndarray | None:
        return self.at(0.0).coefficients

    def scale(self, t: float) -> float:
        """``s(t)``."""
        a, b = self.strength
        return a + (b - a) * min(max(t / self.duration, 0.0), 1.0)

    def phase(self, t: float) -> float:
        """``phi(t)`` in radians."""
        if self.turn_at is None or t < self.turn_at:
            return 0.0
        return math.radians(self.turn_degrees)

    def at(self, t: float) -> Flowfield:
        flow = self.base.at(t)
        scale, phase = self.scale(t), self.phase(t)
        if scale != 1.0:
            flow = flow.scaled_by(scale)
        return Rotated(flow, phase) if phase else flow

    def velocity(self, r: np.ndarray | complex) -> np.ndarray:
        return self.at(0.0).velocity(r)

    def jacobian(self, r: np.ndarray | complex) -> Jacobian:
        return self.at(0.0).jacobian(r)

    def describe(self) -> dict:
        described = self.base.describe()
        if self.turn_at is not None:
            described["turn"] = {"at": float(self.turn_at), "degrees": float(self.turn_degrees)}
        if self.strength != (1.0, 1.0):
            described["strength"] = [float(v) for v in self.strength]
        return described

    def scaled_by(self, factor: float) -> ChangingFlow:
        return replace(self, base=self.base.scaled_by(factor))

    def extremes(self) -> list[tuple[float, Flowfield]]:
        """``(t, flow at t)`` whose speeds bound the run's: the strength is linear in time
        and a turn keeps every speed, so the two ends (and the periodic base over a
        period)."""
        times = [0.0, self.duration]
        if self.base.changes:
            period = float(getattr(self.base, "period", self.duration))
            samples = min(400, int(np.ceil(16 * self.duration / period)) + 1)
            times += list(np.linspace(0.0, self.duration, samples))
        return [(t, self.at(t)) for t in times]


def _number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and \
        math.isfinite(value)


def with_changes(flow: Flowfield, section: dict, duration: float, width: float,
                 height: float) -> Flowfield:
    """``flow`` with the ``turn`` and ``strength`` of a ``[flow]`` section, checked.

    ``turn = { at = 75.0, degrees = 90.0 }`` (``at`` >= 0 s; one past the run's end never
    comes);
    ``strength = [a, b]``, both >= 0. A flow that changes is refused if it is too
    strong at any time (:func:`simworld.flowfields.check_flow` at every extreme).

    Raises
    ------
    ConfigError
        A malformed ``turn`` or ``strength``, naming the key and what it takes.
    """
    turn, strength = section.get("turn"), section.get("strength")
    if turn is not None:
        if not isinstance(turn, dict) or set(turn) != {"at", "degrees"} or \
                not all(_number(turn[k]) for k in ("at", "degrees")) or \
                turn["at"] < 0:
            raise ConfigError(f"flow.turn must be {{at = <s >= 0>, degrees = <number>}}, got "
                              f"{turn!r}")
    if strength is not None:
        if not isinstance(strength, list | tuple) or len(strength) != 2 or \
                not all(_number(v) and v >= 0 for v in strength):
            raise ConfigError(f"flow.strength must be [a, b], two numbers >= 0 (the strength "
                              f"at the start and at the end of the run), got {strength!r}")
    if turn is None and strength is None and not flow.changes:
        return flow
    changing = ChangingFlow(
        flow, float(duration),
        None if turn is None else float(turn["at"]),
        0.0 if turn is None else float(turn["degrees"]),
        (1.0, 1.0) if strength is None else (float(strength[0]), float(strength[1])))
    for time, instant in changing.extremes():
        try:
            check_flow(instant, width, height)
        except FlowTooStrongError:
            if strength is None:
                raise
            scale = changing.scale(time)
            speed = max_speed_on_domain(instant, width, height)
            raise FlowTooStrongError(
                f"flow.strength = {list(strength)}: at t = {time:g} s (strength {scale:g}) "
                f"max |f| = {speed:.3g} >= 1, which the unit-speed vehicles cannot beat; keep "
                f"both strengths below {scale / speed:.3g}") from None
    return changing
