"""Stability of PI dynamic average consensus on a graph (docs/method.md, section 7).

Per channel, with the stacked state ``z = [tau; eta]`` (``2n`` values),

    dtau/dt = xi (tau0 - tau) - K_P L tau + K_I L eta
    deta/dt = -K_I L tau

i.e. ``dz/dt = A z + xi [tau0; 0]`` with

    A = [[-xi I - K_P L,  K_I L],
         [-K_I L,         0    ]].

One round of messages is one Euler sub-step of length ``h``:

    z' = M z + h xi [tau0; 0],      M = I_2n + h A.

Neutral mode. On a balanced graph ``1^T L = 0``, so ``d(1^T eta)/dt = 0``: the sum
of ``eta`` never changes. ``A`` has the eigenvalue 0 (``M`` the eigenvalue 1), with
right eigenvector ``[0; 1]`` (``L 1 = 0``) and left eigenvector ``w = [0; 1]``.
Because ``w^T A = 0`` the subspace ``S = {z : 1^T eta = 0}`` (dimension ``2n - 1``)
is invariant, and the spectrum of ``A`` restricted to ``S`` is that of ``A`` with
exactly this one zero left out. With ``Q`` an orthonormal basis of ``S`` we use
``Q^T A Q`` and ``Q^T M Q = I + h Q^T A Q``. The neutral mode is harmless: ``eta``
starts at 0, so its sum stays 0 (the state lives in ``S``).

When ``K_I = 0`` all of ``eta`` is constant (``deta/dt = 0``) and decoupled from
``tau``, so every ``eta`` direction is neutral; only the ``tau`` block
``-xi I - K_P L`` is then examined.

Euler stability in ``h``. Every eigenvalue of ``M`` is ``1 + h lambda`` with
``lambda`` an eigenvalue of the reduced ``A``, and

    |1 + h lambda| < 1   <=>   Re(lambda) < 0  and  h < -2 Re(lambda) / |lambda|^2,

so the set of stable ``h`` is an interval ``(0, h_max)``, empty when the
continuous-time system is unstable (some ``Re(lambda) >= 0``), with

    h_max = min_lambda  -2 Re(lambda) / |lambda|^2.

:func:`largest_stable_substep` brackets and bisects ``spectral_radius(h) < 1``
starting from this value, so the answer is the one the iteration matrix gives.
"""

from __future__ import annotations

import math
from numbers import Real

import numpy as np

from topologies.errors import GainError, TopologyError, UnstableConsensusError
from topologies.graph import Digraph

_SUGGESTED_FACTORS = tuple(2**i for i in range(1, 11))  # K_P = K_I * 2, 4, ..., 1024
_INVARIANCE_TOL = 1e-9


def _check_value(name: str, value: object, positive: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, Real | np.floating | np.integer):
        raise GainError(f"consensus {name} must be a real number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise GainError(f"consensus {name} must be finite, got {v}")
    if positive and v <= 0:
        raise GainError(f"consensus {name} must be > 0, got {v}")
    if not positive and v < 0:
        raise GainError(f"consensus {name} must be >= 0, got {v}")
    return v


def _check_gains(k_p: float, k_i: float, xi: float) -> tuple[float, float, float]:
    return (
        _check_value("K_P", k_p, positive=False),
        _check_value("K_I", k_i, positive=False),
        _check_value("xi", xi, positive=True),
    )


def continuous_matrix(graph: Digraph, k_p: float, k_i: float, xi: float) -> np.ndarray:
    """Continuous-time system matrix ``A`` of PI consensus.

    ``A = [[-xi I - K_P L, K_I L], [-K_I L, 0]]`` acting on ``z = [tau; eta]``.

    Returns
    -------
    A : float array of shape ``(2n, 2n)``

    Raises
    ------
    GainError
        If a gain is not finite, ``K_P < 0``, ``K_I < 0`` or ``xi <= 0``.
    """
    k_p, k_i, xi = _check_gains(k_p, k_i, xi)
    n = graph.n
    L = graph.laplacian()
    return np.block(
        [
            [-xi * np.eye(n) - k_p * L, k_i * L],
            [-k_i * L, np.zeros((n, n))],
        ]
    )


def round_matrix(graph: Digraph, k_p: float, k_i: float, xi: float, h: float) -> np.ndarray:
    """One-round (one Euler sub-step) iteration matrix ``M = I_2n + h A``.

    Raises
    ------
    GainError
        If a gain is bad (see :func:`continuous_matrix`) or ``h`` is not finite and > 0.
    """
    h = _check_value("sub-step h", h, positive=True)
    A = continuous_matrix(graph, k_p, k_i, xi)
    matrix: np.ndarray = np.eye(A.shape[0]) + h * A
    return matrix


def _reduced_continuous(graph: Digraph, k_p: float, k_i: float, xi: float) -> np.ndarray:
    # Q^T A Q on the invariant subspace that leaves out the neutral mode(s)
    graph.validate()  # balanced is what makes {1^T eta = 0} invariant
    A = continuous_matrix(graph, k_p, k_i, xi)
    n = graph.n
    if float(k_i) == 0.0:
        # eta is frozen and decoupled: all n eta directions are neutral
        return A[:n, :n]
    w = np.concatenate([np.zeros(n), np.ones(n)]) / math.sqrt(n)
    leak = float(np.abs(w @ A).max())
    if leak > _INVARIANCE_TOL * max(1.0, float(np.abs(A).max())):
        raise TopologyError(
            f"topology {graph.name!r}: the subspace sum(eta) = 0 is not invariant "
            f"(|w^T A| = {leak:.3g}), so the graph is not balanced; use a balanced graph"
        )
    # complete w to an orthonormal basis; the remaining columns span {w^T z = 0}
    basis, _ = np.linalg.qr(np.column_stack([w, np.eye(2 * n)]))
    Q = basis[:, 1:]
    reduced: np.ndarray = Q.T @ A @ Q
    return reduced


def _reduced_eigenvalues(graph: Digraph, k_p: float, k_i: float, xi: float) -> np.ndarray:
    return np.linalg.eigvals(_reduced_continuous(graph, k_p, k_i, xi))


def max_real_part(graph: Digraph, k_p: float, k_i: float, xi: float) -> float:
    """Largest real part of the eigenvalues of ``Q^T A Q`` (neutral mode left out).

    Negative means the continuous-time consensus converges.

    Raises
    ------
    TopologyError
        If the graph fails :meth:`Digraph.validate` (e.g. not balanced).
    GainError
        For bad gains.
    """
    return float(_reduced_eigenvalues(graph, k_p, k_i, xi).real.max())


def spectral_radius(graph: Digraph, k_p: float, k_i: float, xi: float, h: float) -> float:
    """Spectral radius of ``Q^T M Q``, ``M = I + h A`` (neutral mode left out).

    Below 1 means the Euler iteration with sub-step ``h`` converges.

    Raises
    ------
    TopologyError
        If the graph fails :meth:`Digraph.validate` (e.g. not balanced).
    GainError
        For bad gains or ``h``.
    """
    h = _check_value("sub-step h", h, positive=True)
    reduced = _reduced_continuous(graph, k_p, k_i, xi)
    M = np.eye(reduced.shape[0]) + h * reduced
    return float(np.abs(np.linalg.eigvals(M)).max())


def _radius(reduced: np.ndarray, h: float) -> float:
    return float(np.abs(np.linalg.eigvals(np.eye(reduced.shape[0]) + h * reduced)).max())


def largest_stable_substep(graph: Digraph, k_p: float, k_i: float, xi: float) -> float | None:
    """Largest Euler sub-step ``h_max`` with ``spectral_radius(h) < 1`` for all ``h < h_max``.

    The stable set is the interval ``(0, h_max)`` (see the module docstring):
    ``|1 + h lambda| < 1`` iff ``h < -2 Re(lambda) / |lambda|^2`` for each eigenvalue
    ``lambda`` of the reduced ``A``. That closed form gives the bracket; bisection on
    ``spectral_radius(h) < 1`` then pins the boundary to a relative ``1e-10`` (the
    value returned is on the stable side).

    Returns
    -------
    h_max : float or None
        ``None`` when the continuous-time system is not stable (max real part >= 0):
        then no sub-step works.
    """
    reduced = _reduced_continuous(graph, k_p, k_i, xi)
    eig = np.linalg.eigvals(reduced)
    if eig.real.max() >= 0.0:
        return None
    guess = float(np.min(-2.0 * eig.real / np.abs(eig) ** 2))
    # bracket [lo, hi] with radius < 1 at lo and >= 1 at hi, then bisect; the loops are
    # bounded because rounding can blur |1 + h lambda| vs 1 for extreme eigenvalues
    lo, hi = 0.5 * guess, 2.0 * guess
    for _ in range(60):
        if _radius(reduced, lo) < 1.0:
            break
        lo *= 0.5
    else:
        return guess
    for _ in range(60):
        if _radius(reduced, hi) >= 1.0:
            break
        hi *= 2.0
    while hi - lo > 1e-10 * hi:
        mid = 0.5 * (lo + hi)
        if _radius(reduced, mid) < 1.0:
            lo = mid
        else:
            hi = mid
    return lo


def _min_rounds(
    graph: Digraph, k_p: float, k_i: float, xi: float, dt: float, h_max: float, margin: float
) -> int | None:
    # smallest p with radius(dt / p) < 1 - margin, starting just below the boundary;
    # None if even 10^5 extra rounds do not reach the margin (a huge margin)
    reduced = _reduced_continuous(graph, k_p, k_i, xi)
    eig = np.linalg.eigvals(reduced)
    p0 = max(1, math.floor(dt / h_max) + 1)
    for p in range(p0, p0 + 100_000):
        # eigenvalues of I + h A are 1 + h lambda: a cheap screen, confirmed below
        if np.abs(1.0 + (dt / p) * eig).max() < 1.0 - margin and (
            _radius(reduced, dt / p) < 1.0 - margin
        ):
            return p
    return None


def _floor_sig(x: float, digits: int = 4) -> float:
    # round down to `digits` significant digits, so a printed bound is on the safe side
    scale = 10.0 ** (digits - 1 - math.floor(math.log10(x)))
    return math.floor(x * scale) / scale


def _suggest_k_p(graph: Digraph, k_i: float, xi: float) -> tuple[float, int] | None:
    # first K_P = K_I * factor whose continuous-time system is stable
    for factor in _SUGGESTED_FACTORS:
        if max_real_part(graph, k_i * factor, k_i, xi) < 0.0:
            return k_i * factor, factor
    return None


def check_stability(
    graph: Digraph,
    k_p: float,
    k_i: float,
    xi: float,
    h: float,
    margin: float = 1e-9,
    dt: float | None = None,
) -> float:
    """Refuse a graph, gains and sub-step whose consensus iteration diverges.

    Parameters
    ----------
    graph : Digraph
        Must be balanced and strongly connected (validated here).
    k_p, k_i, xi : float
        Gains ``K_P >= 0``, ``K_I >= 0``, ``xi > 0``.
    h : float
        Euler sub-step (one round of messages), ``h > 0``.
    margin : float
        The radius must be below ``1 - margin``.
    dt : float, optional
        World step; if given, the message states the minimum rounds ``p`` per step
        (``h = dt / p``).

    Returns
    -------
    rho : float
        Spectral radius of ``Q^T M Q`` (neutral mode left out), ``< 1 - margin``.

    Raises
    ------
    UnstableConsensusError
        If ``rho >= 1 - margin``. The message names the graph, gains, ``h`` and
        ``rho``, and says what to change: a larger ``K_P`` (first stable
        ``K_P = K_I * 2^j``) or a symmetric graph when the continuous-time system is
        unstable, otherwise the largest stable ``h`` (and ``p`` if ``dt`` is given).
    GainError
        For bad gains, ``h``, ``margin`` or ``dt``.
    TopologyError
        If the graph is not balanced or not strongly connected.
    """
    k_p, k_i, xi = _check_gains(k_p, k_i, xi)
    h = _check_value("sub-step h", h, positive=True)
    margin = _check_value("margin", margin, positive=False)
    if margin >= 1.0:
        raise GainError(f"consensus margin must be < 1, got {margin}")
    if dt is not None:
        dt = _check_value("world step dt", dt, positive=True)
    rho = spectral_radius(graph, k_p, k_i, xi, h)
    if rho < 1.0 - margin:
        return rho

    head = (
        f"PI consensus on topology {graph.name!r} with K_P={k_p:g}, K_I={k_i:g}, "
        f"xi={xi:g} and sub-step h={h:g} does not converge: the spectral radius of the "
        f"one-round iteration matrix (neutral sum-of-eta mode left out) is {rho:.6g}, "
        f"which must be below {1.0 - margin:.10g}."
    )
    h_max = largest_stable_substep(graph, k_p, k_i, xi)
    if h_max is None:
        real = max_real_part(graph, k_p, k_i, xi)
        advice = (
            f" No sub-step can fix this: the continuous-time system itself is unstable "
            f"(max real part of its eigenvalues {real:+.4g} >= 0), as happens on directed "
            "graphs unless K_P is well above K_I."
        )
        suggestion = _suggest_k_p(graph, k_i, xi)
        if suggestion is None:
            advice += (
                f" No K_P = K_I * {_SUGGESTED_FACTORS[0]}..{_SUGGESTED_FACTORS[-1]} is "
                "stable on this graph; use a symmetric graph such as ring offsets "
                "(-2, -1, 1, 2)."
            )
        else:
            k_p_new, factor = suggestion
            h_new = largest_stable_substep(graph, k_p_new, k_i, xi)
            assert h_new is not None  # stable in continuous time by construction
            rounds = ""
            p_new = None if dt is None else _min_rounds(graph, k_p_new, k_i, xi, dt, h_new, margin)
            if p_new is not None:
                rounds = f", i.e. at least p={p_new} rounds per step of dt={dt:g}"
            advice += (
                f" Raise K_P to {k_p_new:g} (= {factor} K_I), which is stable in continuous "
                f"time and then needs h < {_floor_sig(h_new):.4g}{rounds}; or use a symmetric "
                "graph such as ring offsets (-2, -1, 1, 2)."
            )
    else:
        real = max_real_part(graph, k_p, k_i, xi)
        advice = (
            f" The continuous-time system is stable (max real part {real:.4g}), so the "
            f"sub-step is too long: use h < {_floor_sig(h_max):.4g} (the largest stable sub-step)"
        )
        p = None if dt is None else _min_rounds(graph, k_p, k_i, xi, dt, h_max, margin)
        if p is not None:
            advice += f", i.e. use at least p={p} rounds per step of dt={dt:g} (h = dt/p)"
        advice += "; or lower K_P and K_I."
    raise UnstableConsensusError(head + advice)
