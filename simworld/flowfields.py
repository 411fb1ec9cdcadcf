"""True flowfields of the simulated world (docs/method.md, sections 2, 4 and 9).

Complex notation throughout: a position is ``r = x + i y`` and a flow velocity
is ``f = u + i v``. Every flow offers

* ``velocity(r)``: ``f(r)``, a complex array of the shape of ``r``;
* ``jacobian(r)``: ``(f_x, f_y) = (df/dx, df/dy) = (u_x + i v_x, u_y + i v_y)``,
  analytic, complex arrays of the shape of ``r`` (the control law of
  docs/method.md, section 3, needs ``fdot = f_x Re(rdot) + f_y Im(rdot)``);
* ``name``, ``describe()`` (json-able parameters), ``in_span`` and
  ``coefficients`` (only a :class:`BasisFlow` lies in the span of a basis, so
  only it has true coefficients to compare estimates with, docs/method.md, section 10).

All flows are immutable and linear in one amplitude, so :func:`scaled` can set
the maximum speed over the domain. A world refuses flows with ``|f| >= 1``
(docs/method.md, section 2); :func:`check_flow` enforces this and :func:`build_flow`
always calls it.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

import numpy as np

from agent.basis import CosineBasis, flow_from_coefficients
from agent.errors import ConfigError, FlowTooStrongError
from topologies.sections import check_kind

__all__ = [
    "BasisFlow",
    "DoubleGyre",
    "Flowfield",
    "FourierFlow",
    "LambOseenVortex",
    "RankineVortex",
    "UniformFlow",
    "build_flow",
    "check_flow",
    "max_speed_location",
    "max_speed_on_domain",
    "random_basis_flow",
    "random_fourier_flow",
    "scaled",
]

Jacobian = tuple[np.ndarray, np.ndarray]


def _frozen_array(values: Any, dtype: type) -> np.ndarray:
    # a private read-only copy keeps the dataclass immutable even though
    # numpy arrays themselves are mutable
    out = np.array(values, dtype=dtype)
    out.flags.writeable = False
    return out


def _pair(z: complex) -> list[float]:
    """A complex number as a json-able ``[re, im]``."""
    return [float(np.real(z)), float(np.imag(z))]


class Flowfield(ABC):
    """Common interface of all flowfields.

    Attributes
    ----------
    name : str
        Kind of the flow; equals the ``"kind"`` accepted by :func:`build_flow`.
    in_span : bool
        True only when the flow is an exact expansion in a basis.
    coefficients : complex array (l,) or None
        The expansion coefficients when ``in_span``, else None.
    """

    name: ClassVar[str] = "flow"
    in_span: ClassVar[bool] = False
    #: whether the flow changes in time (:meth:`at` gives it at a time)
    changes: ClassVar[bool] = False

    @property
    def coefficients(self) -> np.ndarray | None:
        """Basis coefficients; None for flows outside any basis span."""
        return None

    def at(self, t: float) -> Flowfield:
        """The flow at time ``t`` (s), a steady flow; a steady flow is its own."""
        return self

    @abstractmethod
    def velocity(self, r: np.ndarray | complex) -> np.ndarray:
        """Flow ``f(r) = u + i v`` for complex positions ``r`` of any shape."""

    @abstractmethod
    def jacobian(self, r: np.ndarray | complex) -> Jacobian:
        """``(df/dx, df/dy)`` at ``r``, complex arrays of the shape of ``r``."""

    @abstractmethod
    def describe(self) -> dict:
        """Json-able parameters, including ``"kind"``."""

    @abstractmethod
    def scaled_by(self, factor: float) -> Flowfield:
        """The same flow with every velocity multiplied by ``factor > 0``."""


# --------------------------------------------------------------------------- basis


@dataclass(frozen=True, eq=False)
class BasisFlow(Flowfield):
    """A flow in the span of a cosine basis (docs/method.md, section 4).

    ``f(r) = sum_j a_j psi_j(r)`` with ``psi_{m,n}(r) = cos(pi m y / Y) cos(pi n x / X)``
    (Peterson and Paley, eq. 5). Because ``psi`` is real,
    ``df/dx = sum_j a_j dpsi_j/dx`` and likewise for ``y``.

    Parameters
    ----------
    basis : CosineBasis
    coefficients : complex array (l,)
    """

    basis: CosineBasis
    _coefficients: np.ndarray = field(repr=False)

    name: ClassVar[str] = "basis"
    in_span: ClassVar[bool] = True

    def __init__(self, basis: CosineBasis, coefficients: Any) -> None:
        a = _frozen_array(coefficients, complex)
        if a.shape != (basis.size,):
            raise ConfigError(
                f"basis flow needs {basis.size} coefficients for a "
                f"{basis.mbar} x {basis.nbar} basis, got shape {a.shape}"
            )
        if not np.all(np.isfinite(a)):
            raise ConfigError("basis flow coefficients must be finite")
        object.__setattr__(self, "basis", basis)
        object.__setattr__(self, "_coefficients", a)

    @property
    def coefficients(self) -> np.ndarray:
        """The complex coefficients ``a`` (read-only)."""
        return self._coefficients

    def velocity(self, r: np.ndarray | complex) -> np.ndarray:
        return flow_from_coefficients(self.basis.evaluate(r), self._coefficients)

    def jacobian(self, r: np.ndarray | complex) -> Jacobian:
        dpsi_dx, dpsi_dy = self.basis.gradient(r)
        return (
            flow_from_coefficients(dpsi_dx, self._coefficients),
            flow_from_coefficients(dpsi_dy, self._coefficients),
        )

    def describe(self) -> dict:
        b = self.basis
        return {
            "kind": self.name,
            "basis": {
                "mbar": int(b.mbar),
                "nbar": int(b.nbar),
                "width": float(b.width),
                "height": float(b.height),
                "first_index": int(b.first_index),
            },
            "coefficients": [_pair(a) for a in self._coefficients],
        }

    def scaled_by(self, factor: float) -> BasisFlow:
        return BasisFlow(self.basis, self._coefficients * factor)


def random_basis_flow(
    basis: CosineBasis, rng: np.random.Generator, max_speed: float = 0.5
) -> BasisFlow:
    """A random flow in the span of ``basis`` (docs/method.md, section 9, ``fig2``).

    Coefficients ``a_j = z_{0j} + i z_{1j}`` with ``z ~ N(0, 1)`` drawn as one
    ``rng.standard_normal((2, l))`` call (row 0 real parts, row 1 imaginary
    parts), then scaled so that ``max |f|`` over the domain equals ``max_speed``
    (see :func:`max_speed_on_domain`).
    """
    _check_positive("max_speed", max_speed)
    z = rng.standard_normal((2, basis.size))
    flow = BasisFlow(basis, z[0] + 1j * z[1])
    return scaled(flow, max_speed, basis.width, basis.height)


# ------------------------------------------------------------------------- fourier


@dataclass(frozen=True, eq=False)
class FourierFlow(Flowfield):
    """A smooth flow of ``K`` separable Fourier modes, NOT in a cosine basis span.

    ``f(r) = sum_k c_k cos(kx_k x + phx_k) cos(ky_k y + phy_k)`` with complex
    ``c_k``. With wavenumbers that are not integer multiples of ``pi / X`` (or
    ``pi / Y``) and generic phases, no mode is a finite sum of the basis
    functions ``cos(pi n x / X)``: its cosine series on ``[0, X]`` has
    coefficients decaying only like ``1 / n^2`` (non-zero end slope), so any
    truncated basis leaves a residual (docs/method.md, section 9, ``fig3``).

    Jacobian: ``df/dx = -sum_k c_k kx_k sin(kx_k x + phx_k) cos(ky_k y + phy_k)``,
    ``df/dy = -sum_k c_k ky_k cos(kx_k x + phx_k) sin(ky_k y + phy_k)``.
    """

    kx: np.ndarray
    ky: np.ndarray
    phase_x: np.ndarray
    phase_y: np.ndarray
    amplitudes: np.ndarray

    name: ClassVar[str] = "fourier"

    def __post_init__(self) -> None:
        for key in ("kx", "ky", "phase_x", "phase_y"):
            object.__setattr__(self, key, _frozen_array(getattr(self, key), float))
        object.__setattr__(self, "amplitudes", _frozen_array(self.amplitudes, complex))
        shapes = {getattr(self, k).shape for k in ("kx", "ky", "phase_x", "phase_y", "amplitudes")}
        if len(shapes) != 1 or len(next(iter(shapes))) != 1:
            raise ConfigError(f"fourier flow needs five equal 1-d arrays, got shapes {shapes}")

    def _parts(self, r: np.ndarray | complex) -> tuple[np.ndarray, ...]:
        r = np.asarray(r)
        ax = r.real[..., None] * self.kx + self.phase_x
        ay = r.imag[..., None] * self.ky + self.phase_y
        return np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay)

    def velocity(self, r: np.ndarray | complex) -> np.ndarray:
        cx, _, cy, _ = self._parts(r)
        return (self.amplitudes * cx * cy).sum(axis=-1)

    def jacobian(self, r: np.ndarray | complex) -> Jacobian:
        cx, sx, cy, sy = self._parts(r)
        f_x = -(self.amplitudes * self.kx * sx * cy).sum(axis=-1)
        f_y = -(self.amplitudes * self.ky * cx * sy).sum(axis=-1)
        return f_x, f_y

    def describe(self) -> dict:
        return {
            "kind": self.name,
            "kx": self.kx.tolist(),
            "ky": self.ky.tolist(),
            "phase_x": self.phase_x.tolist(),
            "phase_y": self.phase_y.tolist(),
            "amplitudes": [_pair(c) for c in self.amplitudes],
        }

    def scaled_by(self, factor: float) -> FourierFlow:
        return FourierFlow(self.kx, self.ky, self.phase_x, self.phase_y, self.amplitudes * factor)


def random_fourier_flow(
    width: float,
    height: float,
    rng: np.random.Generator,
    modes: int = 8,
    max_speed: float = 0.5,
) -> FourierFlow:
    """A random smooth flow outside every cosine-basis span (docs/method.md, section 9, ``fig3``).

    Draw order (fixed): ``w = rng.random((4, K))`` gives
    ``kx = (0.3 + 2.7 w_0) pi / X``, ``ky = (0.3 + 2.7 w_1) pi / Y`` (so the
    wavenumbers are non-integer multiples of ``pi / X``, ``pi / Y`` with
    probability one) and phases ``2 pi w_2``, ``2 pi w_3``; then
    ``z = rng.standard_normal((2, K))`` gives ``c_k = (z_0 + i z_1) / (1 + kappa_k)``
    with ``kappa = |(kx X, ky Y)| / pi``, so longer waves dominate (smooth flow).
    The result is scaled so that ``max |f|`` over the domain equals ``max_speed``.
    """
    if not isinstance(modes, int | np.integer) or isinstance(modes, bool) or modes < 1:
        raise ConfigError(f"fourier modes must be a positive integer, got {modes!r}")
    _check_positive("max_speed", max_speed)
    w = rng.random((4, modes))
    kx = (0.3 + 2.7 * w[0]) * np.pi / width
    ky = (0.3 + 2.7 * w[1]) * np.pi / height
    z = rng.standard_normal((2, modes))
    kappa = np.hypot(kx * width, ky * height) / np.pi
    flow = FourierFlow(kx, ky, 2 * np.pi * w[2], 2 * np.pi * w[3], (z[0] + 1j * z[1]) / (1 + kappa))
    return scaled(flow, max_speed, width, height)


# ------------------------------------------------------------------------- uniform


@dataclass(frozen=True)
class UniformFlow(Flowfield):
    """A uniform current ``f(r) = value``; its Jacobian is zero."""

    value: complex

    name: ClassVar[str] = "uniform"

    def __post_init__(self) -> None:
        object.__setattr__(self, "value", complex(self.value))

    def velocity(self, r: np.ndarray | complex) -> np.ndarray:
        return np.full(np.shape(r), self.value, dtype=complex)

    def jacobian(self, r: np.ndarray | complex) -> Jacobian:
        zero = np.zeros(np.shape(r), dtype=complex)
        return zero, zero.copy()

    def describe(self) -> dict:
        return {"kind": self.name, "value": _pair(self.value)}

    def scaled_by(self, factor: float) -> UniformFlow:
        return UniformFlow(self.value * factor)


# --------------------------------------------------------------------- double gyre


@dataclass(frozen=True)
class DoubleGyre(Flowfield):
    """The double gyre on ``[0, X] x [0, Y]``, steady or periodic.

    Stream function ``psi = A sin(2 pi x / X) sin(pi y / Y)`` (the classic
    ``A sin(pi x) sin(pi y)`` on ``[0, 2] x [0, 1]`` of Shadden, Lekien and
    Marsden, Physica D 212, 2005, stretched to the domain), with
    ``u = -dpsi/dy``, ``v = dpsi/dx``:

        u = -A (pi/Y) sin(2 pi x/X) cos(pi y/Y),   v = A (2 pi/X) cos(2 pi x/X) sin(pi y/Y).

    The left gyre turns clockwise for ``A > 0``; the flow is divergence-free
    and has no normal component on the boundary.

    With ``epsilon != 0`` it is the classic periodic gyre: ``psi = A sin(pi g(s, t))
    sin(pi y / Y)`` with ``s = 2 x / X`` and ``g = e(t) s^2 + (1 - 2 e(t)) s``,
    ``e(t) = epsilon sin(2 pi t / period)``: the boundary between the gyres sways
    about ``x = X / 2``, and the flow is not in the span of any cosine basis.
    ``time`` is the instant of this (steady) copy; :meth:`at` gives another.
    """

    amplitude: float
    width: float = 10.0
    height: float = 10.0
    epsilon: float = 0.0
    period: float = 10.0
    time: float = 0.0

    name: ClassVar[str] = "double_gyre"

    @property
    def changes(self) -> bool:  # type: ignore[override]
        return self.epsilon != 0.0

    def at(self, t: float) -> DoubleGyre:
        return self if not self.changes else replace(self, time=float(t))

    def _sway(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """``g``, ``dg/dx`` and ``d2g/dx2`` in the domain's ``x``."""
        e = self.epsilon * math.sin(2 * math.pi * self.time / self.period)
        s, ds = 2 * x / self.width, 2 / self.width
        return e * s**2 + (1 - 2 * e) * s, (2 * e * s + 1 - 2 * e) * ds, 2 * e * ds**2

    def velocity(self, r: np.ndarray | complex) -> np.ndarray:
        r = np.asarray(r)
        if self.changes:
            g, dg, _ = self._sway(r.real)
            ky, a = np.pi / self.height, self.amplitude
            sy, cy = np.sin(ky * r.imag), np.cos(ky * r.imag)
            return -a * ky * np.sin(np.pi * g) * cy + 1j * (a * np.pi * np.cos(np.pi * g) * dg * sy)
        kx, ky = 2 * np.pi / self.width, np.pi / self.height
        sx, cx = np.sin(kx * r.real), np.cos(kx * r.real)
        sy, cy = np.sin(ky * r.imag), np.cos(ky * r.imag)
        a = self.amplitude
        return -a * ky * sx * cy + 1j * (a * kx * cx * sy)

    def jacobian(self, r: np.ndarray | complex) -> Jacobian:
        r = np.asarray(r)
        if self.changes:
            g, dg, d2g = self._sway(r.real)
            ky, a = np.pi / self.height, self.amplitude
            sy, cy = np.sin(ky * r.imag), np.cos(ky * r.imag)
            sg, cg = np.sin(np.pi * g), np.cos(np.pi * g)
            u_x, u_y = -a * ky * np.pi * cg * dg * cy, a * ky**2 * sg * sy
            v_x = a * np.pi * (cg * d2g - np.pi * sg * dg**2) * sy
            v_y = a * np.pi * cg * dg * ky * cy
            return u_x + 1j * v_x, u_y + 1j * v_y
        kx, ky = 2 * np.pi / self.width, np.pi / self.height
        sx, cx = np.sin(kx * r.real), np.cos(kx * r.real)
        sy, cy = np.sin(ky * r.imag), np.cos(ky * r.imag)
        a = self.amplitude
        # u_x = -A ky kx cx cy, v_x = -A kx^2 sx sy; u_y = A ky^2 sx sy, v_y = A kx ky cx cy
        f_x = -a * kx * ky * cx * cy - 1j * (a * kx**2 * sx * sy)
        f_y = a * ky**2 * sx * sy + 1j * (a * kx * ky * cx * cy)
        return f_x, f_y

    def describe(self) -> dict:
        return {
            "kind": self.name,
            "amplitude": float(self.amplitude),
            "width": float(self.width),
            "height": float(self.height),
            **({"epsilon": float(self.epsilon), "period": float(self.period)}
               if self.changes else {}),
        }

    def scaled_by(self, factor: float) -> DoubleGyre:
        return replace(self, amplitude=self.amplitude * factor)


# ------------------------------------------------------------------------ vortices


@dataclass(frozen=True)
class _Vortex(Flowfield):
    """Shared fields of the axisymmetric vortices.

    With ``z = r - center``, ``rho = |z|``, the flow is ``f = i s v_theta(rho) z / rho``,
    ``s = +1`` counter-clockwise (the default, cyclonic in the northern
    hemisphere, like a hurricane) and ``s = -1`` clockwise.
    """

    center: complex
    core_radius: float
    max_speed: float
    clockwise: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", complex(self.center))
        _check_positive("core_radius", self.core_radius)
        _check_positive("max_speed", self.max_speed)

    @property
    def _sense(self) -> float:
        return -1.0 if self.clockwise else 1.0

    def describe(self) -> dict:
        return {
            "kind": self.name,
            "center": _pair(self.center),
            "core_radius": float(self.core_radius),
            "max_speed": float(self.max_speed),
            "clockwise": bool(self.clockwise),
        }

    def scaled_by(self, factor: float) -> _Vortex:
        return type(self)(self.center, self.core_radius, self.max_speed * factor, self.clockwise)


@dataclass(frozen=True)
class RankineVortex(_Vortex):
    """Rankine vortex: solid-body rotation in the core, irrotational outside.

    ``v_theta = V rho / rc`` for ``rho < rc`` and ``V rc / rho`` outside
    (Rankine 1858; the textbook hurricane model), peak ``V = max_speed`` on
    ``rho = rc``. In complex form, with ``z = r - center`` and sense ``s``:

    * inside:  ``f = i s (V/rc) z``, so ``f_x = i s V/rc`` and ``f_y = -s V/rc``;
    * outside: ``f = i s V rc / conj(z)``, a function of ``conj(z)`` only, so
      ``f_x = -i s V rc / conj(z)^2`` and ``f_y = -i f_x = -s V rc / conj(z)^2``.

    On ``rho = rc`` the inside branch is used (the Jacobian jumps there).
    """

    name: ClassVar[str] = "rankine"

    def _split(self, r: np.ndarray | complex) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        z = np.asarray(r) - self.center
        inside = np.abs(z) <= self.core_radius
        # a harmless denominator where the outer branch is not used (z may be 0)
        zbar = np.where(inside, self.core_radius, np.conj(z))
        return z, inside, zbar

    def velocity(self, r: np.ndarray | complex) -> np.ndarray:
        z, inside, zbar = self._split(r)
        s, v, rc = self._sense, self.max_speed, self.core_radius
        return np.where(inside, 1j * s * (v / rc) * z, 1j * s * v * rc / zbar)

    def jacobian(self, r: np.ndarray | complex) -> Jacobian:
        z, inside, zbar = self._split(r)
        s, v, rc = self._sense, self.max_speed, self.core_radius
        out_x = -1j * s * v * rc / zbar**2
        f_x = np.where(inside, 1j * s * v / rc, out_x)
        f_y = np.where(inside, -s * v / rc + 0j, -1j * out_x)
        return f_x, f_y


def _lamb_oseen_peak() -> tuple[float, float]:
    """Peak of ``g(x) = (1 - exp(-x^2)) / x``: returns ``(x*, g(x*))``.

    ``g'(x) = 0`` gives ``(1 + 2 x^2) exp(-x^2) = 1``; Newton on
    ``h(x) = (1 + 2 x^2) exp(-x^2) - 1`` with ``h'(x) = 2 x (1 - 2 x^2) exp(-x^2)``.
    """
    x = 1.12
    for _ in range(50):
        e = math.exp(-x * x)
        step = ((1 + 2 * x * x) * e - 1) / (2 * x * (1 - 2 * x * x) * e)
        x -= step
        if abs(step) < 1e-15:
            break
    return x, -math.expm1(-x * x) / x


LAMB_OSEEN_PEAK_RADIUS, LAMB_OSEEN_PEAK_FACTOR = _lamb_oseen_peak()  # 1.12091..., 0.63817...


@dataclass(frozen=True)
class LambOseenVortex(_Vortex):
    """Lamb-Oseen vortex (a viscous, smooth vortex; Lamb 1932, Oseen 1912).

    ``v_theta = Gamma / (2 pi rho) (1 - exp(-rho^2 / rc^2))``, with
    ``Gamma = 2 pi rc V / g*`` so the peak speed, reached at
    ``rho = x* rc`` (``x* = 1.1209``, ``g* = 0.6382``, see :func:`_lamb_oseen_peak`),
    equals ``V = max_speed``.

    Complex form, smooth through the centre: with ``z = r - center``,
    ``q = |z|^2``, ``t = q / rc^2``, ``h(t) = (1 - e^{-t}) / t`` (``h(0) = 1``),

        f = i s (Gamma / (2 pi rc^2)) h(t) z,
        f_x = i s G (h(t) + 2 x_z h'(t) z / rc^2),  f_y = i s G (i h(t) + 2 y_z h'(t) z / rc^2),

    ``G = Gamma / (2 pi rc^2)``, ``x_z + i y_z = z``, by the chain rule with
    ``dt/dx = 2 x_z / rc^2``. Small ``t`` uses the series of ``h'`` to avoid
    cancellation; nothing divides by ``|z|``, so the centre is finite.
    """

    name: ClassVar[str] = "lamb_oseen"

    @property
    def circulation(self) -> float:
        """``Gamma``, chosen so that the peak speed equals ``max_speed``."""
        return 2 * np.pi * self.core_radius * self.max_speed / LAMB_OSEEN_PEAK_FACTOR

    def _gain(self) -> float:
        return self._sense * self.circulation / (2 * np.pi * self.core_radius**2)

    def _h(self, t: np.ndarray) -> np.ndarray:
        safe = np.where(t > 0, t, 1.0)
        return np.where(t > 0, -np.expm1(-safe) / safe, 1.0)

    def _dh(self, t: np.ndarray) -> np.ndarray:
        # h'(t) = (t e^{-t} + expm1(-t)) / t^2 cancels badly for small t; there use
        # the series h'(t) = -1/2 + t/3 - t^2/8 + t^3/30 - ... (truncation < 1e-14)
        small = t < 1e-3
        safe = np.where(small, 1.0, t)
        exact = (safe * np.exp(-safe) + np.expm1(-safe)) / safe**2
        series = -0.5 + t / 3 - t**2 / 8 + t**3 / 30
        return np.where(small, series, exact)

    def velocity(self, r: np.ndarray | complex) -> np.ndarray:
        z = np.asarray(r) - self.center
        t = (z.real**2 + z.imag**2) / self.core_radius**2
        return 1j * self._gain() * self._h(t) * z

    def jacobian(self, r: np.ndarray | complex) -> Jacobian:
        z = np.asarray(r) - self.center
        rc2 = self.core_radius**2
        t = (z.real**2 + z.imag**2) / rc2
        h, dh = self._h(t), self._dh(t)
        g = 1j * self._gain()
        f_x = g * (h + 2 * z.real * dh * z / rc2)
        f_y = g * (1j * h + 2 * z.imag * dh * z / rc2)
        return f_x, f_y


# --------------------------------------------------------------- speed and checks


def max_speed_location(
    flow: Flowfield,
    width: float,
    height: float,
    samples: int = 201,
    refine: bool = True,
) -> tuple[float, complex]:
    """``max |f|`` over ``[0, X] x [0, Y]`` and where it is reached.

    A ``samples x samples`` grid including the edges, then (``refine``) the
    eight best grid-local maxima are each refined by three rounds of an 11 x 11
    grid over the neighbouring cells, shrinking five-fold per round and clipped
    to the domain. Refinement makes the value accurate to far better than the
    grid's ``O(h^2)`` (``1e-3`` of a strong 10 x 10 basis flow on a 201 grid),
    which :func:`scaled` relies on. A non-finite speed anywhere returns ``nan``
    and its location.
    """
    if not isinstance(samples, int | np.integer) or samples < 2:
        raise ConfigError(f"samples must be an integer >= 2, got {samples!r}")
    xs = np.linspace(0.0, width, samples)
    ys = np.linspace(0.0, height, samples)
    grid = xs[None, :] + 1j * ys[:, None]
    speed = np.abs(flow.velocity(grid))
    bad = ~np.isfinite(speed)
    if bad.any():
        return float("nan"), complex(grid[bad][0])
    if not refine:
        k = int(np.argmax(speed))
        return float(speed.ravel()[k]), complex(grid.ravel()[k])
    # grid-local maxima (>= all 8 neighbours); plateaus give many, keep the best 8
    padded = np.pad(speed, 1, constant_values=-np.inf)
    local = np.ones_like(speed, dtype=bool)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di or dj:
                local &= speed >= padded[1 + di : 1 + di + samples, 1 + dj : 1 + dj + samples]
    idx = np.flatnonzero(local)
    idx = idx[np.argsort(speed.ravel()[idx])[::-1][:8]]
    centers = grid.ravel()[idx]
    hx, hy = width / (samples - 1), height / (samples - 1)
    offsets = np.linspace(-1.0, 1.0, 11)
    best = speed.ravel()[idx]
    for _ in range(3):
        px = np.clip(centers.real[:, None, None] + hx * offsets[None, None, :], 0.0, width)
        py = np.clip(centers.imag[:, None, None] + hy * offsets[None, :, None], 0.0, height)
        pts = px + 1j * py
        local_speed = np.abs(flow.velocity(pts)).reshape(len(centers), -1)
        k = np.argmax(local_speed, axis=1)
        best = local_speed[np.arange(len(centers)), k]
        centers = pts.reshape(len(centers), -1)[np.arange(len(centers)), k]
        hx, hy = hx / 5, hy / 5
    j = int(np.argmax(best))
    return float(best[j]), complex(centers[j])


def max_speed_on_domain(flow: Flowfield, width: float, height: float, samples: int = 201) -> float:
    """``max |f|`` over the domain ``[0, X] x [0, Y]`` (see :func:`max_speed_location`)."""
    return max_speed_location(flow, width, height, samples)[0]


def scaled(flow: Flowfield, max_speed: float, width: float, height: float) -> Flowfield:
    """``flow`` multiplied by a constant so that ``max |f|`` on the domain is ``max_speed``."""
    _check_positive("max_speed", max_speed)
    current = max_speed_on_domain(flow, width, height)
    if not np.isfinite(current) or current <= 0:
        raise ConfigError(f"cannot scale a {flow.name} flow with max |f| = {current}")
    return flow.scaled_by(max_speed / current)


def check_flow(flow: Flowfield, width: float, height: float, limit: float = 1.0) -> float:
    """Refuse a flow the unit-speed vehicles cannot beat (docs/method.md, section 2).

    Returns
    -------
    max_speed : float
        ``max |f|`` over the domain, when it is below ``limit``.

    Raises
    ------
    FlowTooStrongError
        When ``max |f| >= limit`` (or is not finite) somewhere in the domain.
    """
    speed, where = max_speed_location(flow, width, height)
    at = f"({where.real:.3g}, {where.imag:.3g})"
    if not np.isfinite(speed):
        raise FlowTooStrongError(f"{flow.name} flow: |f| is not finite at {at}")
    if speed >= limit:
        raise FlowTooStrongError(
            f"{flow.name} flow: max |f| = {speed:.3g} at {at} >= {limit:g}: the vehicles "
            f"(unit speed) cannot hold a course; scale the flow below {limit:g}, "
            f"e.g. max_speed = {0.5 * limit:g}"
        )
    return speed


# ---------------------------------------------------------------------- build_flow


def _check_positive(name: str, value: Any) -> None:
    if not _is_number(value) or not value > 0:
        raise ConfigError(f"{name} must be a positive finite number, got {value!r}")


def _is_number(value: Any) -> bool:
    return (
        isinstance(value, int | float | np.integer | np.floating)
        and not isinstance(value, bool)
        and math.isfinite(value)
    )


def _positive(value: Any) -> bool:
    return _is_number(value) and value > 0


def _point(value: Any) -> bool:
    return isinstance(value, list | tuple) and len(value) == 2 and all(_is_number(v) for v in value)


def _count(value: Any) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool) and value >= 1


# kind -> key -> (check, description, default); a default of _REQUIRED must be given
_REQUIRED = object()
_Checker = Callable[[Any], bool]
_SCHEMA: dict[str, dict[str, tuple[_Checker, str, Any]]] = {
    "basis": {"max_speed": (_positive, "positive number", 0.5)},
    "fourier": {
        "modes": (_count, "positive integer", 8),
        "max_speed": (_positive, "positive number", 0.5),
    },
    "uniform": {"value": (_point, "[u, v] numbers", _REQUIRED)},
    "double_gyre": {
        "amplitude": (_is_number, "number", 0.3),
        "max_speed": (_positive, "positive number (instead of amplitude)", None),
        "epsilon": (lambda v: _is_number(v) and 0 <= v <= 0.5,
                    "number in [0, 0.5] (the periodic gyre's sway; 0: steady)", 0.0),
        "period": (_positive, "positive number (s, the sway's period)", 10.0),
    },
    "rankine": {
        "center": (_point, "[x, y] numbers (default: domain centre)", None),
        "core_radius": (_positive, "positive number", 2.0),
        "max_speed": (_positive, "positive number", 0.5),
        "clockwise": (lambda v: isinstance(v, bool), "bool", False),
    },
}
_SCHEMA["lamb_oseen"] = dict(_SCHEMA["rankine"])


def _accepted() -> str:
    return "; ".join(
        f"{kind}: {', '.join(f'{k} ({d})' for k, (_, d, _) in keys.items())}"
        for kind, keys in _SCHEMA.items()
    )


def build_flow(
    spec: Mapping[str, Any],
    basis: CosineBasis | None,
    width: float,
    height: float,
    rng: np.random.Generator,
) -> Flowfield:
    """Build the true flow from a run-file section and check it.

    Parameters
    ----------
    spec : mapping
        ``{"kind": ..., **parameters}``; kinds and keys are listed in the
        ConfigError raised for anything else, e.g. ``{"kind": "basis",
        "max_speed": 0.5}``, ``{"kind": "fourier", "modes": 8}``,
        ``{"kind": "uniform", "value": [0.3, -0.1]}``,
        ``{"kind": "double_gyre", "amplitude": 0.3}``,
        ``{"kind": "rankine", "center": [5, 5], "core_radius": 2, "max_speed": 0.6}``.
    basis : CosineBasis or None
        Required for ``kind = "basis"`` (its domain must be ``width x height``).
    width, height : float
        The domain ``[0, X] x [0, Y]``.
    rng : numpy.random.Generator
        Source of the random kinds' numbers (``basis``, ``fourier``); others draw nothing.

    Raises
    ------
    ConfigError
        Unknown kind, unknown key, missing key or wrong type.
    FlowTooStrongError
        From :func:`check_flow`, which is always called.
    """
    if not isinstance(spec, Mapping):
        raise ConfigError(f"flow section must be a mapping, got {type(spec).__name__}")
    given = spec.get("kind")
    keys = None if given not in _SCHEMA else ", ".join(
        f"{k} ({d})" for k, (_, d, _) in _SCHEMA[given].items())
    kind = check_kind(spec, _SCHEMA, "flow", ConfigError, kinds_text=f"(with their keys) "
                      f"{_accepted()}", keys_text=keys)
    schema = _SCHEMA[kind]
    p: dict[str, Any] = {}
    for key, (check, desc, default) in schema.items():
        if key in spec:
            if not check(spec[key]):
                raise ConfigError(f"flow {kind}.{key} must be a {desc}, got {spec[key]!r}")
            p[key] = spec[key]
        elif default is _REQUIRED:
            raise ConfigError(f"flow kind {kind!r} needs key {key!r} ({desc})")
        else:
            p[key] = default

    flow: Flowfield
    if kind == "basis":
        if basis is None:
            raise ConfigError("flow kind 'basis' needs a basis")
        if (basis.width, basis.height) != (width, height):
            raise ConfigError(
                f"basis domain {basis.width} x {basis.height} differs from the "
                f"world domain {width} x {height}"
            )
        flow = random_basis_flow(basis, rng, float(p["max_speed"]))
    elif kind == "fourier":
        flow = random_fourier_flow(width, height, rng, int(p["modes"]), float(p["max_speed"]))
    elif kind == "uniform":
        flow = UniformFlow(complex(*p["value"]))
    elif kind == "double_gyre":
        if "amplitude" in spec and p["max_speed"] is not None:
            raise ConfigError("double_gyre takes amplitude or max_speed, not both")
        flow = DoubleGyre(float(p["amplitude"]), width, height, float(p["epsilon"]),
                          float(p["period"]))
        if p["max_speed"] is not None:
            flow = scaled(flow, float(p["max_speed"]), width, height)
    else:
        center = complex(*p["center"]) if p["center"] is not None else complex(width, height) / 2
        cls = RankineVortex if kind == "rankine" else LambOseenVortex
        flow = cls(center, float(p["core_radius"]), float(p["max_speed"]), p["clockwise"])
    check_flow(flow, width, height)
    return flow
