"""Finite-time exact average consensus from the Laplacian spectrum.

Theory (Sundaram and Hadjicostis 2007; Kibangou 2012). On a balanced, strongly
connected digraph the in-neighbour Laplacian ``L = D_in - A`` has ``L 1 = 0`` and
``1^T L = 0``, and 0 is a simple eigenvalue. Let ``lambda_1, ..., lambda_q`` be the
nonzero eigenvalues counted as in the minimal polynomial of ``L``: an eigenvalue
appears as often as its largest Jordan block is long (once if ``L`` is
diagonalizable). Then

    prod_{j=1..q} (I - L / lambda_j) = (1/N) 1 1^T,

because the polynomial ``p(s) = prod_j (1 - s / lambda_j)`` has ``p(0) = 1`` and
vanishes on every nonzero eigenvalue to the order of its Jordan blocks, so
``p(L)`` keeps the consensus direction ``1`` (with left eigenvector ``1^T / N``)
and annihilates the rest. Each factor is one round of messages: with ``x`` the
vector of the agents' values,

    x <- (I - L / lambda_j) x,      (L x)_k = deg_k x_k - sum_{j in N_k} x_j,

needs of agent ``k`` only its own value, its in-degree and the *sum* of what its
in-neighbours sent. After the ``q`` rounds every agent holds the exact average of
the starting vector.

Complex eigenvalues of a real ``L`` come in conjugate pairs; a pair is applied as
one real quadratic factor

    (I - L / l)(I - L / conj(l)) = I - c1 L + c2 L^2,   c1 = 2 Re(l) / |l|^2,
                                                        c2 = 1 / |l|^2,

in two rounds: round a sends ``x`` and keeps ``w = L x``; round b sends ``w`` and
sets ``x <- x - c1 w + c2 L w``. All arithmetic is real (float64). The number of
rounds is the degree ``q`` of the minimal polynomial with the factor ``s`` (the
zero eigenvalue) left out.

Spectrum. ``numpy.linalg.eigvals`` gives the eigenvalues; values within a relative
``tolerance`` are one eigenvalue. The index of a repeated eigenvalue ``mu`` is the
first ``p`` with ``dim ker (L - mu I)^p`` equal to its algebraic multiplicity,
found by a staircase of null spaces (Golub and Wilkinson 1976) with every rank
decided on ``L - mu I`` itself. A defective eigenvalue (Jordan block of size
``p > 1``, common on small random balanced graphs) is computed as ``p`` values
spread over a circle of relative radius about ``eps^(1/p)``; nearby values are
merged into their mean when the staircase confirms one eigenvalue. A normal ``L``
(symmetric graphs, circulants such as rings) is diagonalizable, so every index is 1.

Ordering. In exact arithmetic the factors commute; in floating point the partial
products ``prod_{j<=k} (1 - s / lambda_j)`` can be huge on the spectrum when the
eigenvalues are spread out, and the final cancellation then loses every digit.
The factors are taken in Leja order (Reichel 1991, Richardson iteration): the
eigenvalue of largest modulus first, then each next one maximises the product of
its distances to those already taken, which keeps the partial products moderate.
The product is formed by running the rounds on the identity, exactly as the
agents would, and checked against ``1 1^T / N``; a graph for which rounding still
spoils it is refused (:func:`finite_time_schedule`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from topologies.errors import TopologyError
from topologies.graph import Digraph

MAX_ERROR = 1e-8
REAL = "real"
PAIR_FIRST = "pair_first"
PAIR_SECOND = "pair_second"
_KINDS = (REAL, PAIR_FIRST, PAIR_SECOND)
# the computed eigenvalues of a Jordan block of size p are spread over a circle of
# radius ~ eps^(1/p) (relative); clusters this close are candidates for one defective
# eigenvalue, merged only when the staircase rank test (_jordan_index) confirms it
_DEFECTIVE_RADIUS = 1e-3


@dataclass(frozen=True)
class Stage:
    """One round of messages of a finite-time schedule.

    Parameters
    ----------
    kind : {"real", "pair_first", "pair_second"}
        ``"real"``: send ``x``, then ``x <- x - c1 L x`` (``c1 = 1 / lambda``).
        ``"pair_first"``: send ``x``, then ``w <- L x`` (``x`` unchanged).
        ``"pair_second"``: send ``w``, then ``x <- x - c1 w + c2 L w`` and ``w <- 0``
        (``c1 = 2 Re(l) / |l|^2``, ``c2 = 1 / |l|^2``).
    eigenvalue : complex
        The factor's eigenvalue ``lambda`` (real) or ``l`` with ``Im l > 0`` (both
        rounds of a pair carry the same ``l``).
    c1, c2 : float
        Real coefficients as above (``c2 = 0`` for a real factor).
    """

    kind: str
    eigenvalue: complex
    c1: float
    c2: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise TopologyError(
                f"finite-time stage kind must be one of {_KINDS}, got {self.kind!r}"
            )

    @property
    def sends(self) -> str:
        """Which state vector the agents send this round: ``"x"`` or ``"w"``."""
        return "w" if self.kind == PAIR_SECOND else "x"


@dataclass(frozen=True)
class FiniteTimeSchedule:
    """The rounds that turn every agent's value into the network average.

    Parameters
    ----------
    graph : Digraph
        The graph the schedule was computed for (balanced, strongly connected).
    stages : tuple of Stage
        One per round of messages, in the order they are run.
    eigenvalues : tuple of complex
        One per round, in the order applied: ``lambda`` for a real factor, ``l``
        then ``conj(l)`` for a pair. ``prod_j (I - L / eigenvalues[j]) = 1 1^T / N``.
    distinct : tuple of (complex, int)
        Every distinct nonzero eigenvalue of ``L`` (both members of a conjugate
        pair), sorted, with the number of times its factor is applied: its index in
        the minimal polynomial (largest Jordan block), or its algebraic multiplicity
        in the fallback of :func:`finite_time_schedule`. These numbers sum to
        ``rounds``.
    error : float
        ``max |matrix() - 1 1^T / N|``, as computed in float64 by the rounds.
    """

    graph: Digraph
    stages: tuple[Stage, ...]
    eigenvalues: tuple[complex, ...]
    distinct: tuple[tuple[complex, int], ...]
    error: float

    @property
    def rounds(self) -> int:
        """Number of message rounds ``q`` (the number of stages)."""
        return len(self.stages)

    def matrix(self) -> np.ndarray:
        """The ``N x N`` real matrix of all rounds, ``prod_j (I - L / lambda_j)``.

        Formed by running the rounds on the identity (one channel per column) with
        the agents' own arithmetic (:func:`run_schedule`), so it includes their
        rounding. Ideally ``1 1^T / N``.
        """
        return run_schedule(self.graph, self, np.eye(self.graph.n))


# ----------------------------------------------------------------------------- agent side


def initial_state(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Starting state ``(x, w)``: ``x`` the values (float64 copy), ``w = 0``.

    ``values`` has a leading agent axis, e.g. shape ``(A, c)``.
    """
    x = np.array(values, dtype=np.float64)
    return x, np.zeros_like(x)


def outgoing(stage: Stage, x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The vector ``v`` the agents send in this round: ``x``, or ``w`` in round b of a pair."""
    return w if stage.kind == PAIR_SECOND else x


def apply_round(
    stage: Stage,
    x: np.ndarray,
    w: np.ndarray,
    neighbour_sum: np.ndarray,
    in_degree: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Update ``(x, w)`` after a round, from the sum of the in-neighbours' messages.

    With ``v = outgoing(stage, x, w)`` and ``s_k = sum_{j in N_k} v_j`` (what agent
    ``k`` received),

        (L v)_k = deg_k v_k - s_k,

    and then (see :class:`Stage`)

        real:         x <- x - c1 L x
        pair_first:   w <- L x
        pair_second:  x <- x - c1 w + c2 L w,   w <- 0.

    Parameters
    ----------
    stage : Stage
    x, w : float arrays with a leading agent axis, shape ``(A, c)``
    neighbour_sum : float array, same shape as ``x``
        ``s`` above, for each agent and channel.
    in_degree : array of shape ``(A,)``
        ``deg_k = |N_k|``.

    Returns
    -------
    x, w : float64 arrays, new (the inputs are not modified)
    """
    x = np.asarray(x, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    v = outgoing(stage, x, w)
    # in_degree broadcasts over the channel axes
    deg = np.asarray(in_degree, dtype=np.float64).reshape((-1,) + (1,) * (v.ndim - 1))
    Lv = deg * v - np.asarray(neighbour_sum, dtype=np.float64)
    if stage.kind == REAL:
        return x - stage.c1 * Lv, w
    if stage.kind == PAIR_FIRST:
        return x, Lv
    return x - stage.c1 * w + stage.c2 * Lv, np.zeros_like(w)


def _slots(graph: Digraph) -> np.ndarray:
    # (N, max in-degree) neighbour ids, sorted per row, padded with N (a zero row)
    index = np.full((graph.n, graph.max_in_degree), graph.n, dtype=int)
    for k, row in enumerate(graph.in_neighbours):
        index[k, : len(row)] = row
    return index


def _sum_slots(index: np.ndarray, v: np.ndarray) -> np.ndarray:
    padded = np.concatenate([v, np.zeros((1,) + v.shape[1:])], axis=0)
    total = np.zeros_like(v)
    # one slot at a time = each agent adding its messages in sorted order; a padded
    # slot adds +0.0, which changes no value
    for slot in range(index.shape[1]):
        total = total + padded[index[:, slot]]
    return total


def in_neighbour_sum(graph: Digraph, v: np.ndarray) -> np.ndarray:
    """``s_k = sum_{j in N_k} v_j`` for every agent, added in sorted in-neighbour order.

    ``v`` has a leading agent axis (shape ``(N, ...)``). The sum is ``0 + v_j1 + v_j2
    + ...`` with ``j1 < j2 < ...``, the order in which an agent adds what it hears,
    so the result is bit for bit what the agents compute.
    """
    return _sum_slots(_slots(graph), np.asarray(v, dtype=np.float64))


def run_schedule(graph: Digraph, schedule: FiniteTimeSchedule, values: np.ndarray) -> np.ndarray:
    """Run the schedule round by round as the agents would, and return the final ``x``.

    Each round every agent sends ``outgoing(stage, x, w)``, adds what its
    in-neighbours sent in sorted order (:func:`in_neighbour_sum`) and applies
    :func:`apply_round`. Ideally the result is the average of ``values`` over the
    agent axis, in every row.

    Parameters
    ----------
    graph : Digraph
        Must be the graph of ``schedule``.
    schedule : FiniteTimeSchedule
    values : array with a leading agent axis, shape ``(N, c)`` (or ``(N,)``)

    Returns
    -------
    x : float64 array, same shape as ``values``

    Raises
    ------
    TopologyError
        If ``graph`` is not the schedule's graph or ``values`` has not ``N`` rows.
    """
    if graph.in_neighbours != schedule.graph.in_neighbours:
        raise TopologyError(
            f"finite-time schedule was computed for topology {schedule.graph.name!r}, "
            f"not for {graph.name!r}; compute it with finite_time_schedule(graph)"
        )
    x, w = initial_state(values)
    if x.ndim == 0 or x.shape[0] != graph.n:
        raise TopologyError(
            f"topology {graph.name!r}: values must have a leading agent axis of length "
            f"{graph.n}, got shape {x.shape}"
        )
    degree, index = graph.in_degree, _slots(graph)
    for stage in schedule.stages:
        received = _sum_slots(index, outgoing(stage, x, w))
        x, w = apply_round(stage, x, w, received, degree)
    return x


# ----------------------------------------------------------------------------- spectrum


def _components(points: np.ndarray, radius: float) -> list[list[int]]:
    # single-linkage clusters: i ~ j when |p_i - p_j| <= radius, closed transitively
    n = len(points)
    close = np.abs(points[:, None] - points[None, :]) <= radius
    label = [-1] * n
    groups: list[list[int]] = []
    for start in range(n):
        if label[start] >= 0:
            continue
        label[start] = len(groups)
        members, stack = [], [start]
        while stack:
            i = stack.pop()
            members.append(i)
            for j in np.flatnonzero(close[i]):
                if label[j] < 0:
                    label[j] = label[start]
                    stack.append(int(j))
        groups.append(sorted(members))
    return groups


def _jordan_index(L: np.ndarray, mu: complex, multiplicity: int, threshold: float) -> int | None:
    """Index of ``mu`` in the minimal polynomial of ``L`` (its largest Jordan block).

    Staircase of null spaces (Golub and Wilkinson 1976): ``V_1`` spans
    ``ker(B)``, ``B = L - mu I``, and ``V_{p+1}`` spans ``{v : B v in span V_p}``,
    i.e. ``ker(B^{p+1})``, found as the null space of ``[B, -V_p]``. Every rank is
    decided on ``B`` itself (singular values ``<= threshold``), not on a power of
    it, so two distinct eigenvalues ``delta`` apart are not taken for one unless
    ``delta`` is about ``threshold``. Returns the first ``p`` with
    ``dim ker(B^p) = multiplicity``, or ``None`` if the dimensions stall below it
    or overshoot (then ``mu`` is not one eigenvalue of that multiplicity).
    """
    n = L.shape[0]
    B = L - mu * np.eye(n)
    # scaled to norm 1, so that a unit null vector (v, c) of [B, -V] has |v| >= |c|
    norm = float(np.linalg.norm(B, 2))
    B, threshold = B / norm, threshold / norm
    basis = np.zeros((n, 0), dtype=B.dtype)
    for p in range(1, multiplicity + 1):
        _, sigma, vh = np.linalg.svd(np.hstack([B, -basis]))
        rank = int(np.sum(sigma > threshold))
        kernel = vh[rank:].conj().T[:n]  # the v parts of the null vectors (v, c)
        if kernel.shape[1] == 0:
            return None
        # the v parts of orthonormal null vectors have singular values >= 1/sqrt(2)
        u, s, _ = np.linalg.svd(kernel, full_matrices=False)
        dim = int(np.sum(s > 0.5))
        if dim > multiplicity or dim <= basis.shape[1]:
            return None
        if dim == multiplicity:
            return p
        basis = u[:, :dim]
    return None


def _snap_real(mu: complex, radius: float) -> complex:
    # a conjugation-symmetric group has a real mean up to rounding: make it exactly real
    return complex(mu.real, 0.0) if abs(mu.imag) <= radius else complex(mu)


@dataclass(frozen=True)
class _Spectrum:
    # nonzero eigenvalues as (mu, algebraic multiplicity, index or None), both halves
    # of the complex plane: clusters of numerically equal values (`fine`), and the
    # same with nearby clusters merged where the staircase confirms one defective
    # eigenvalue (`merged`)
    fine: tuple[tuple[complex, int, int | None], ...]
    merged: tuple[tuple[complex, int, int | None], ...]


def _spectrum(L: np.ndarray, tolerance: float) -> _Spectrum:
    """Distinct nonzero eigenvalues of ``L``, multiplicities and minimal-polynomial indices.

    Computed eigenvalues within ``tolerance * rho`` of each other (``rho`` the
    spectral radius, single linkage) are one eigenvalue. A defective eigenvalue with
    a Jordan block of size ``p`` comes out of ``eigvals`` spread over a circle of
    radius about ``eps^(1/p) rho``; clusters within ``_DEFECTIVE_RADIUS * rho`` are
    merged into their mean (accurate to ``O(eps)``: the trace of the block is) when
    :func:`_jordan_index` confirms one eigenvalue of the summed multiplicity.
    """
    eig = np.linalg.eigvals(L)
    # 0 is simple on a strongly connected graph: drop the one nearest 0 (mode along 1)
    eig = np.delete(eig, np.argmin(np.abs(eig)))
    rho = float(np.abs(eig).max())
    threshold = tolerance * rho
    # a normal L (symmetric graphs, circulants) is diagonalizable: every index is 1.
    # L has small integer entries, so this test is exact in float64
    normal = bool(np.array_equal(L @ L.T, L.T @ L))
    fine: tuple[tuple[complex, int, int | None], ...]
    if normal:
        fine = tuple((_snap_real(complex(eig[g].mean()), threshold), len(g), 1)
                     for g in _components(eig, threshold))
        return _Spectrum(fine, fine)
    groups: list[tuple[complex, int, int | None]] = []
    for group in _components(eig, threshold):
        mu = _snap_real(complex(eig[group].mean()), threshold)
        m = len(group)
        groups.append((mu, m, 1 if m == 1 else _jordan_index(L, mu, m, threshold)))
    fine = tuple(groups)
    merged = []
    centres = np.array([mu for mu, _, _ in fine])
    for group in _components(centres, _DEFECTIVE_RADIUS * rho):
        if len(group) == 1:
            merged.append(fine[group[0]])
            continue
        m = sum(fine[i][1] for i in group)
        mu = _snap_real(sum(fine[i][0] * fine[i][1] for i in group) / m, threshold)
        index = _jordan_index(L, mu, m, threshold)
        if index is None:
            merged.extend(fine[i] for i in group)  # close but distinct eigenvalues
        else:
            merged.append((mu, m, index))
    return _Spectrum(tuple(fine), tuple(merged))


def _leja(points: list[complex]) -> list[int]:
    """Leja order of ``points`` (Reichel 1991): largest modulus first, then each next
    maximises ``sum_j log|z - z_j|`` over those taken (and their conjugates)."""
    order: list[int] = []
    taken: list[complex] = []
    left = list(range(len(points)))
    while left:
        if not taken:
            best = max(left, key=lambda i: (abs(points[i]), -i))
        else:
            arr = np.array(taken)

            def score(i: int, arr: np.ndarray = arr) -> tuple[float, int]:
                d = np.abs(points[i] - arr)
                return (float(np.sum(np.log(d))) if d.min() > 0 else -math.inf, -i)

            best = max(left, key=score)
        order.append(best)
        left.remove(best)
        z = points[best]
        taken.extend([z] if z.imag == 0.0 else [z, z.conjugate()])
    return order


def _stages(factors: list[tuple[complex, int]]) -> list[Stage]:
    # factors: (eigenvalue with Im >= 0, index); repeats of a defective eigenvalue go
    # in later passes, each pass in Leja order
    stages: list[Stage] = []
    points = [mu for mu, _ in factors]
    order = _leja(points)
    for copy in range(max((p for _, p in factors), default=0)):
        for i in order:
            mu, p = factors[i]
            if copy >= p:
                continue
            if mu.imag == 0.0:
                stages.append(Stage(REAL, mu, 1.0 / mu.real))
            else:
                modulus2 = mu.real**2 + mu.imag**2
                c1, c2 = 2.0 * mu.real / modulus2, 1.0 / modulus2
                stages.append(Stage(PAIR_FIRST, mu, c1, c2))
                stages.append(Stage(PAIR_SECOND, mu, c1, c2))
    return stages


def _applied(stages: list[Stage]) -> tuple[complex, ...]:
    # one eigenvalue per round: l for round a of a pair, conj(l) for round b
    return tuple(
        s.eigenvalue.conjugate() if s.kind == PAIR_SECOND else s.eigenvalue for s in stages
    )


def _schedule(graph: Digraph, factors: list[tuple[complex, int]]) -> FiniteTimeSchedule:
    stages = _stages(factors)
    distinct: list[tuple[complex, int]] = []
    for mu, p in factors:
        distinct.append((mu, p))
        if mu.imag != 0.0:
            distinct.append((mu.conjugate(), p))
    distinct.sort(key=lambda item: (item[0].real, item[0].imag))
    schedule = FiniteTimeSchedule(graph, tuple(stages), _applied(stages), tuple(distinct), 0.0)
    # the error is measured with the agents' own arithmetic (run on the identity)
    projector = np.full((graph.n, graph.n), 1.0 / graph.n)
    return replace(schedule, error=float(np.abs(schedule.matrix() - projector).max()))


def finite_time_schedule(
    graph: Digraph, tolerance: float = 1e-9, *, max_error: float = MAX_ERROR
) -> FiniteTimeSchedule:
    """Rounds that give every agent the exact average of the starting values.

    Builds the factors of

        prod_j (I - L / lambda_j) = (1/N) 1 1^T

    over the distinct nonzero eigenvalues ``lambda_j`` of the in-neighbour
    Laplacian, each repeated to its index in the minimal polynomial, conjugate
    pairs merged into real quadratic factors (two rounds), in Leja order
    (Sundaram and Hadjicostis 2007; Kibangou 2012; see the module docstring).

    Parameters
    ----------
    graph : Digraph
        Must be balanced and strongly connected (validated here).
    tolerance : float
        Relative distance (to the spectral radius of ``L``) below which computed
        eigenvalues are one eigenvalue; also the relative singular-value threshold
        of the rank tests that find Jordan block sizes.
    max_error : float
        Largest accepted ``max |matrix() - 1 1^T / N|``.

    Returns
    -------
    FiniteTimeSchedule
        ``rounds`` message rounds (``0`` for ``N = 1``) and the measured ``error``.

    Raises
    ------
    TopologyError
        If the graph is not balanced or not strongly connected, or rounding spoils
        the product (``error > max_error``): the message names the graph, the
        rounds, the distinct eigenvalues and the error, and suggests
        ``consensus.method = "pi"`` or ``"ratio"``.
    """
    graph.validate()
    tolerance = float(tolerance)
    if not (math.isfinite(tolerance) and 0.0 < tolerance < 1.0):
        raise TopologyError(f"finite-time tolerance must be in (0, 1), got {tolerance!r}")
    if graph.n == 1:
        # one agent already holds the average: no rounds
        return FiniteTimeSchedule(graph, (), (), (), 0.0)
    spectrum = _spectrum(graph.laplacian(), tolerance)
    # candidates, fewest rounds first: defective eigenvalues merged; numerically equal
    # ones only; the same at the algebraic multiplicity, which annihilates whatever
    # the Jordan structure (a fallback should a rank decision have gone wrong)
    candidates = [
        [(mu, m if p is None else p) for mu, m, p in spectrum.merged],
        [(mu, m if p is None else p) for mu, m, p in spectrum.fine],
        [(mu, m) for mu, m, _ in spectrum.fine],
    ]
    schedule: FiniteTimeSchedule | None = None
    for i, factors in enumerate(candidates):
        if i and factors == candidates[i - 1]:
            continue
        # one factor per real eigenvalue, one quadratic per conjugate pair (Im > 0)
        trial = _schedule(graph, [(mu, p) for mu, p in factors if mu.imag >= 0.0])
        if schedule is None or trial.error < schedule.error:
            schedule = trial
        if schedule.error <= max_error:
            break
    assert schedule is not None
    if not schedule.error <= max_error:
        moduli = [abs(mu) for mu, _ in schedule.distinct]
        raise TopologyError(
            f"finite-time consensus on topology {graph.name!r} (n={graph.n}) is "
            f"numerically ill-conditioned: the {schedule.rounds} rounds over its "
            f"{len(schedule.distinct)} distinct nonzero Laplacian eigenvalues (moduli "
            f"{min(moduli):.3g} to {max(moduli):.3g}) give every agent the average only "
            f"up to an error of {schedule.error:.3g} > {max_error:g}, because with this "
            "many, this widely spread eigenvalues the intermediate products amplify "
            'rounding; use consensus.method = "pi" or "ratio" on this graph, or a graph '
            "with fewer distinct eigenvalues (a ring or a complete graph)"
        )
    return schedule
