"""Cosine basis for the flowfield (docs/method.md, section 4).

The flow is modelled as ``f(r) = sum_{m,n} a_{m,n} psi_{m,n}(r)`` with

    psi_{m,n}(r) = cos(pi m y / Y) cos(pi n x / X),     r = x + i y,

on the domain ``[0, X] x [0, Y]`` (Peterson and Paley, eq. 5). The basis is
real and the coefficients ``a`` are complex. Basis functions are ordered with
``n`` varying fastest: index ``j = (m - first) * nbar + (n - first)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from agent.arrays import ComplexArray, FloatArray
from agent.errors import ConfigError


@dataclass(frozen=True)
class CosineBasis:
    """A tensor-product cosine basis of ``mbar * nbar`` functions.

    Parameters
    ----------
    mbar, nbar : int
        Number of modes along ``y`` (index ``m``) and ``x`` (index ``n``).
    width, height : float
        Domain size ``X`` and ``Y``.
    first_index : int
        First value of ``m`` and ``n`` (0 keeps the constant mode; the
        transcription of the note cannot tell 0 from 1).
    """

    mbar: int
    nbar: int
    width: float = 10.0
    height: float = 10.0
    first_index: int = 0

    def __post_init__(self) -> None:
        for name in ("mbar", "nbar", "first_index"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or isinstance(value, bool):
                raise ConfigError(f"basis {name} must be an integer, got {value!r}")
        if self.mbar < 1 or self.nbar < 1:
            raise ConfigError(f"basis needs mbar, nbar >= 1, got {self.mbar} x {self.nbar}")
        if self.first_index not in (0, 1):
            raise ConfigError(f"basis first_index must be 0 or 1, got {self.first_index}")
        if not (np.isfinite(self.width) and np.isfinite(self.height)) or min(
            self.width, self.height
        ) <= 0:
            raise ConfigError(
                f"domain must be positive and finite, got {self.width} x {self.height}"
            )

    @property
    def size(self) -> int:
        """Number of basis functions ``l = mbar * nbar``."""
        return self.mbar * self.nbar

    @cached_property
    def _wavenumbers(self) -> tuple[FloatArray, FloatArray]:
        m = np.arange(self.first_index, self.first_index + self.mbar, dtype=float)
        n = np.arange(self.first_index, self.first_index + self.nbar, dtype=float)
        return np.pi * m / self.height, np.pi * n / self.width

    def evaluate(self, r: ComplexArray | complex) -> FloatArray:
        """Basis values ``psi(r)``.

        Parameters
        ----------
        r : complex array of any shape ``S``
            Positions ``x + i y``.

        Returns
        -------
        psi : float array of shape ``S + (l,)``
        """
        r = np.asarray(r)
        ky, kx = self._wavenumbers
        cy = np.cos(r.imag[..., None] * ky)
        cx = np.cos(r.real[..., None] * kx)
        psi: FloatArray = (cy[..., :, None] * cx[..., None, :]).reshape(*r.shape, self.size)
        return psi

    def gradient(self, r: ComplexArray | complex) -> tuple[FloatArray, FloatArray]:
        """Partial derivatives of the basis, ``(d psi / dx, d psi / dy)``.

        ``d psi/dx = -(pi n / X) cos(pi m y / Y) sin(pi n x / X)`` and
        ``d psi/dy = -(pi m / Y) sin(pi m y / Y) cos(pi n x / X)``.

        Returns
        -------
        dpsi_dx, dpsi_dy : float arrays of shape ``S + (l,)``
        """
        _, dpsi_dx, dpsi_dy = self.evaluate_with_gradient(r)
        return dpsi_dx, dpsi_dy

    def evaluate_with_gradient(
        self, r: ComplexArray | complex
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``psi``, ``d psi/dx`` and ``d psi/dy`` in one pass (shared sines and cosines)."""
        r = np.asarray(r)
        ky, kx = self._wavenumbers
        ay = r.imag[..., None] * ky
        ax = r.real[..., None] * kx
        cy, sy = np.cos(ay), np.sin(ay)
        cx, sx = np.cos(ax), np.sin(ax)
        shape = (*r.shape, self.size)
        psi = (cy[..., :, None] * cx[..., None, :]).reshape(shape)
        dx = (-(cy[..., :, None] * (kx * sx)[..., None, :])).reshape(shape)
        dy = (-((ky * sy)[..., :, None] * cx[..., None, :])).reshape(shape)
        return psi, dx, dy


def flow_from_coefficients(psi: FloatArray, coefficients: ComplexArray) -> ComplexArray:
    """Flow ``f = psi^T a`` for basis values ``psi`` (..., l) and complex ``a`` (..., l)."""
    # multiply-and-sum (not einsum/matmul) so a batch of agents and a single
    # agent round identically
    flow: ComplexArray = (psi * coefficients).sum(axis=-1)
    return flow
