"""Information filter for the flow coefficients (``docs/method.md``, section 6).

The coefficients ``a`` are constant, so prediction is the identity and the
filter in information form only accumulates (Peterson and Paley, eqs. 6-8)::

    C_k = psi_k psi_k^T / R_k            (l x l, real, symmetric)
    y_k = psi_k ftilde_k / R_k           (l, complex)
    I  <- I + sum_k C_k,   i <- i + sum_k y_k,   ahat = I^{-1} i.

The real and imaginary parts of ``a`` are two real estimates that share the
information matrix ``I``. The centralized filter is this with the true sums; an
agent of the decentralized filter replaces them by ``N Cbar_k`` and
``N ybar_k``, its consensus estimates of the averages.

Every function here accepts any number of leading axes (one per agent, or
none), so the in-process engine and one agent process run the same code.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
from scipy.linalg import lapack

from agent.arrays import BoolArray, ComplexArray, FloatArray, IntArray
from agent.errors import EstimateError, ShapeError


@dataclass(frozen=True)
class ChannelLayout:
    """How ``C`` and ``y`` are laid out in one consensus vector ``tau``.

    ``tau = [upper triangle of C (row-major), Re y, Im y]``, of length
    ``d = l (l + 1) / 2 + 2 l`` (docs/method.md, section 7).
    """

    size: int

    @property
    def packed(self) -> int:
        return self.size * (self.size + 1) // 2

    @property
    def channels(self) -> int:
        return self.packed + 2 * self.size


@lru_cache(maxsize=16)
def _upper_indices(size: int) -> tuple[IntArray, IntArray, IntArray]:
    rows, cols = np.triu_indices(size)
    # position of every (a, b) of the full matrix in the packed upper triangle
    position = np.empty((size, size), dtype=np.intp)
    position[rows, cols] = np.arange(rows.size)
    position[cols, rows] = np.arange(rows.size)
    return rows, cols, position.reshape(-1)


def pack_upper(matrix: FloatArray) -> FloatArray:
    """Upper triangle (row-major) of symmetric matrices ``(..., l, l) -> (..., l(l+1)/2)``."""
    size = matrix.shape[-1]
    if matrix.shape[-2] != size:
        raise ShapeError("symmetric matrix", "(..., l, l)", matrix.shape)
    rows, cols, _ = _upper_indices(size)
    return matrix[..., rows, cols]


def unpack_upper(packed: FloatArray, size: int) -> FloatArray:
    """Symmetric matrices from their packed upper triangle ``(..., l(l+1)/2) -> (..., l, l)``."""
    expected = size * (size + 1) // 2
    if packed.shape[-1] != expected:
        raise ShapeError("packed upper triangle", f"(..., {expected})", packed.shape)
    _, _, position = _upper_indices(size)
    return packed[..., position].reshape(*packed.shape[:-1], size, size)


def measurement_channels(
    psi: FloatArray, ftilde: ComplexArray, variance: float | FloatArray
) -> FloatArray:
    """Consensus input ``tau0 = [triu(C), Re y, Im y]`` of one measurement per agent.

    ``C = psi psi^T / R`` and ``y = psi ftilde / R`` (``docs/method.md``,
    sections 6 and 7), formed without building the full ``l x l`` matrix.

    Parameters
    ----------
    psi : float array (..., l)
        Basis at the measurement point.
    ftilde : complex array (...)
        Measured flow.
    variance : float or float array (...)
        Per-axis measurement variance ``R_k`` (the note's Table 1 takes one per
        vehicle).
    """
    return weighted_channels(psi, ftilde, 1.0 / np.asarray(variance, dtype=float))


def weighted_channels(psi: FloatArray, ftilde: ComplexArray, weight: FloatArray) -> FloatArray:
    """``[triu(w psi psi^T), Re(w psi ftilde), Im(w psi ftilde)]`` with the weight ``w = 1 / R``
    given directly (``(...)``), as a flooding agent derives it for an item it holds."""
    size = psi.shape[-1]
    rows, cols, _ = _upper_indices(size)
    weight = np.asarray(weight, dtype=float)[..., None]
    upper = psi[..., rows] * psi[..., cols] * weight
    y = psi * (np.asarray(ftilde)[..., None] * weight)
    return np.concatenate([upper, y.real, y.imag], axis=-1)


def split_channels(tau: FloatArray, layout: ChannelLayout) -> tuple[FloatArray, ComplexArray]:
    """``(C, y)`` from a consensus vector: symmetric ``(..., l, l)`` and complex ``(..., l)``."""
    if tau.shape[-1] != layout.channels:
        raise ShapeError("consensus vector", f"(..., {layout.channels})", tau.shape)
    packed, size = layout.packed, layout.size
    matrix = unpack_upper(tau[..., :packed], size)
    y = tau[..., packed : packed + size] + 1j * tau[..., packed + size :]
    return matrix, y


def prior(
    size: int, information_value: float, leading: tuple[int, ...] = ()
) -> tuple[FloatArray, ComplexArray]:
    """Prior ``I_0 = Id / sigma_a^2``, ``i_0 = 0``: every coefficient zero-mean with sd ``sigma_a``.

    ``information_value`` is ``1 / sigma_a^2``. A prior sized to the flow the
    vehicles can fly in keeps the directions the swarm does not observe near
    zero (``docs/method.md``, section 6).
    """
    information = np.broadcast_to(information_value * np.eye(size),
                                  (*leading, size, size)).copy()
    vector = np.zeros((*leading, size), dtype=complex)
    return information, vector


def accumulate(
    information: FloatArray,
    vector: ComplexArray,
    matrix_increment: FloatArray,
    vector_increment: ComplexArray,
) -> tuple[FloatArray, ComplexArray]:
    """``I <- I + C``, ``i <- i + y`` (a pure function: new arrays out)."""
    return information + matrix_increment, vector + vector_increment


def solve_each(information: FloatArray, vector: ComplexArray
               ) -> tuple[ComplexArray, BoolArray]:
    """``ahat = I^{-1} i`` of every system by Cholesky, ``I = G G^T``, and which succeeded.

    ``G z = i``, ``G^T ahat = z`` with LAPACK's ``potrf``/``potrs`` (real and
    imaginary parts of ``i`` as two right-hand sides), one system at a time:
    measured, that beats numpy's batched calls for a swarm's small systems, and
    one agent and a batch of agents round identically. A system whose ``I`` is
    not positive definite (a corrupted accumulation) gets ``ahat = 0`` and
    ``ok = False``.

    Parameters
    ----------
    information : float array (..., l, l)
    vector : complex array (..., l)

    Returns
    -------
    estimate : complex array (..., l)
    ok : bool array (...)
    """
    lead, size = information.shape[:-2], information.shape[-1]
    matrices = information.reshape(-1, size, size)
    rhs = np.stack([vector.real, vector.imag], axis=-1).reshape(-1, size, 2)
    count = matrices.shape[0]
    ok = np.ones(count, dtype=bool)
    solution = np.zeros((count, size, 2))
    potrf, potrs = lapack.dpotrf, lapack.dpotrs
    for k in range(count):
        factor, info = potrf(matrices[k], lower=1, clean=0)
        if info != 0:
            ok[k] = False
            continue
        solution[k], info = potrs(factor, rhs[k], lower=1)
        ok[k] = info == 0
    estimate = (solution[..., 0] + 1j * solution[..., 1]).reshape(*lead, size)
    return estimate, ok.reshape(lead)


def floor_eigenvalues(information: FloatArray, floor: float) -> FloatArray:
    """The nearest symmetric matrix to ``I`` with ``I >= floor Id``: ``V max(Lambda, floor) V^T``.

    ``I = V Lambda V^T`` (its symmetric part's eigendecomposition). The set
    ``{I : I >= I_0}`` with ``I_0 = floor Id`` (the prior, :func:`prior`) is convex
    and holds every true information matrix ``I_0 + sum C`` (each ``C`` positive
    semidefinite), and this is the Frobenius projection onto it, so it never
    moves a consensus estimate of ``I`` farther from the true one
    (``docs/method.md``, section 6).

    Parameters
    ----------
    information : float array (..., l, l)
    floor : float
        ``1 / sigma_a^2``, the prior's information.
    """
    symmetric = 0.5 * (information + np.swapaxes(information, -1, -2))
    values, vectors = np.linalg.eigh(symmetric)
    raised = np.maximum(values, floor)
    floored: FloatArray = (vectors * raised[..., None, :]) @ np.swapaxes(vectors, -1, -2)
    return floored


def solve(information: FloatArray, vector: ComplexArray) -> ComplexArray:
    """``ahat = I^{-1} i`` by Cholesky (:func:`solve_each`).

    Raises
    ------
    EstimateError
        When ``I`` is not positive definite (a corrupted accumulation).
    """
    estimate, ok = solve_each(information, vector)
    if not np.all(ok):
        raise EstimateError("information matrix is not positive definite")
    return estimate


@dataclass(frozen=True)
class CentralizedFilter:
    """The centralized information filter: every agent's measurement, summed.

    ``I <- I + sum_k C_k``, ``i <- i + sum_k y_k``, ``ahat = I^{-1} i``: the accuracy
    limit the decentralized estimates are judged against (it attains the
    Cramer-Rao bound of this linear-Gaussian model). Pure: :meth:`update`
    returns a new filter; its :attr:`estimate` is solved when first read (the
    engine reads it only where it records metrics).
    """

    layout: ChannelLayout
    information: FloatArray
    vector: ComplexArray

    @classmethod
    def start(cls, layout: ChannelLayout, prior_information: float) -> CentralizedFilter:
        information, vector = prior(layout.size, prior_information)
        return cls(layout, information, vector)

    @cached_property
    def estimate(self) -> ComplexArray:
        """``ahat = I^{-1} i`` (complex, shape ``(l,)``)."""
        return solve(self.information, self.vector)

    def discounted(self, discount: float, prior_information: float) -> CentralizedFilter:
        """Old information discounted (``docs/method.md`` 6b), the prior kept whole:
        ``I <- I_0 + lambda (I - I_0)``, ``i <- lambda i`` (``i_0 = 0``). Itself at
        ``lambda = 1``."""
        if discount == 1.0:
            return self
        prior_matrix = prior_information * np.eye(self.layout.size)
        return CentralizedFilter(self.layout,
                                 prior_matrix + discount * (self.information - prior_matrix),
                                 discount * self.vector)

    def update(self, inputs: FloatArray) -> CentralizedFilter:
        """Add the filter channels of every agent's input (``(A, d)`` or more channels)."""
        matrix, vector = split_channels(inputs[:, : self.layout.channels].sum(axis=0),
                                        self.layout)
        information, vector = accumulate(self.information, self.vector, matrix, vector)
        return CentralizedFilter(self.layout, information, vector)
