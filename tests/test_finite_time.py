"""Tests for the finite-time exact average consensus schedule (topologies.finite_time)."""

from __future__ import annotations

import numpy as np
import pytest

from topologies.errors import TopologyError
from topologies.finite_time import (
    PAIR_FIRST,
    PAIR_SECOND,
    REAL,
    FiniteTimeSchedule,
    Stage,
    apply_round,
    finite_time_schedule,
    in_neighbour_sum,
    initial_state,
    outgoing,
    run_schedule,
)
from topologies.graph import (
    Digraph,
    complete,
    directed_ring,
    from_edges,
    random_balanced,
    ring,
)

# Defective Laplacians (not diagonalizable), found by an exhaustive search over every
# balanced, strongly connected digraph on 3, 4 and 5 agents (from_edges over all edge
# subsets): for each, the exact degree of the minimal polynomial (rank of I, L, L^2,
# ... in rational arithmetic) was compared with the number of distinct eigenvalues
# (degree of the square-free part of the exact characteristic polynomial). None on 3
# agents, 60 on 4, about 1000 on 5 (all with one Jordan block of size 2 at most).
# A: a 3-cycle and a 2-cycle through agent 0; det(sI - L) = s (s - 1) (s - 2)^2 and
#    the minimal polynomial is the same: eigenvalue 2 has a 2x2 Jordan block.
DEFECTIVE_A = from_edges(4, [(0, 1), (1, 2), (2, 0), (0, 3), (3, 0)], name="defective A")
# B: det(sI - L) = s (s - 2)^3, minimal polynomial s (s - 2)^2: eigenvalue 2 has a
#    Jordan block of size 2 and one of size 1 (index 2 < algebraic multiplicity 3).
DEFECTIVE_B = from_edges(
    4, [(0, 1), (0, 2), (1, 0), (1, 3), (2, 1), (3, 0)], name="defective B"
)
# C: det(sI - L) = s (s - 3)^3 (s - 5), minimal polynomial s (s - 3)^2 (s - 5).
DEFECTIVE_C = from_edges(
    5,
    [(0, 1), (0, 2), (0, 3), (0, 4), (1, 0), (1, 2), (1, 3), (2, 0), (2, 1), (2, 4),
     (3, 0), (3, 2), (4, 0), (4, 1)],
    name="defective C",
)
# D: det(sI - L) = s (s - 1)^2 (s^2 - 4 s + 5): a defective real eigenvalue 1 next to
#    the complex pair 2 +- i.
DEFECTIVE_D = from_edges(
    5, [(0, 1), (0, 2), (1, 4), (2, 3), (3, 0), (4, 0)], name="defective D"
)

SMALL = [
    Digraph(((),), name="single agent"),
    ring(2, (1,)),
    ring(3, (-1, 1)),
    ring(4, (-1, 1)),
    ring(5, (-1, 1)),
    ring(5),
    directed_ring(2),
    directed_ring(3),
    directed_ring(4),
    directed_ring(5),
    directed_ring(5, 2),
]
GRAPHS = [
    ring(12),
    directed_ring(12, 1),
    directed_ring(12, 2),
    complete(12),
    *(random_balanced(24, 3, seed) for seed in range(5)),
    ring(50),
    random_balanced(50, 4, 0),
    DEFECTIVE_A,
    DEFECTIVE_B,
    DEFECTIVE_C,
    DEFECTIVE_D,
    *SMALL,
]


def _ids(graphs: list[Digraph]) -> list[str]:
    return [g.name for g in graphs]


def _projector(n: int) -> np.ndarray:
    return np.full((n, n), 1.0 / n)


def _values(n: int, channels: int = 64, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, channels)) * rng.uniform(0.1, 100.0, size=channels)


def _assert_average(graph: Digraph, schedule: FiniteTimeSchedule, tol: float = 1e-10) -> None:
    values = _values(graph.n)
    out = run_schedule(graph, schedule, values)
    assert out.dtype == np.float64 and out.shape == values.shape
    scale = np.abs(values).max(axis=0)
    np.testing.assert_array_less(np.abs(out - values.mean(axis=0)) / scale, tol)


def _distinct(values: np.ndarray, tol: float = 1e-9) -> list[complex]:
    out: list[complex] = []
    for v in values:
        if all(abs(v - u) > tol for u in out):
            out.append(complex(v))
    return out


# ----------------------------------------------------------------------------- the paper ring


def test_paper_ring_four_rounds_exact_average():
    g = ring(12)
    s = finite_time_schedule(g)
    assert s.rounds == 4 == len(s.stages) == len(s.eigenvalues)
    assert all(stage.kind == REAL for stage in s.stages)
    # circulant: lambda_k = 4 - 2 cos(2 pi k / 12) - 2 cos(4 pi k / 12), k = 1..11
    theta = 2 * np.pi * np.arange(1, 12) / 12
    expected = np.unique(np.round(4 - 2 * np.cos(theta) - 2 * np.cos(2 * theta), 9))
    np.testing.assert_allclose(expected, [4 - np.sqrt(3) - 1, 4, 4 + np.sqrt(3) - 1, 6])
    np.testing.assert_allclose(sorted(e.real for e, _ in s.distinct), expected, atol=1e-12)
    assert all(e.imag == 0.0 and p == 1 for e, p in s.distinct)
    # Leja order: the largest eigenvalue first
    assert s.eigenvalues[0] == pytest.approx(6.0)
    for seed in range(5):
        values = _values(12, channels=200, seed=seed)
        out = run_schedule(g, s, values)
        np.testing.assert_allclose(out, np.broadcast_to(values.mean(axis=0), out.shape),
                                   rtol=0, atol=1e-10)
    assert s.error < 1e-14


# ----------------------------------------------------------------------------- directed rings


@pytest.mark.parametrize("hops", [1, 2])
def test_directed_ring_complex_pairs_real_arithmetic(hops):
    n = 12
    g = directed_ring(n, hops)
    s = finite_time_schedule(g)
    # circulant: lambda_k = hops - sum_{h=1..hops} exp(-2 pi i k h / n), k = 1..n-1
    k = np.arange(1, n)
    lam = hops - sum(np.exp(-2j * np.pi * k * h / n) for h in range(1, hops + 1))
    expected = _distinct(lam)
    assert s.rounds == len(expected) == len(s.distinct)  # hops=2: 3 is double (k = 4, 8)
    assert s.rounds == (11 if hops == 1 else 10)
    for e in expected:
        assert min(abs(e - d) for d, _ in s.distinct) < 1e-9
    kinds = [stage.kind for stage in s.stages]
    assert kinds.count(PAIR_FIRST) == kinds.count(PAIR_SECOND) > 0
    # a pair is two consecutive rounds: send x, then send w
    for i, stage in enumerate(s.stages):
        if stage.kind == PAIR_FIRST:
            assert s.stages[i + 1].kind == PAIR_SECOND
            assert s.stages[i + 1].eigenvalue == stage.eigenvalue
            assert stage.eigenvalue.imag > 0
            assert (stage.sends, s.stages[i + 1].sends) == ("x", "w")
    _assert_average(g, s)


def test_pair_rounds_are_the_real_quadratic_factor():
    g = directed_ring(12, 1)
    L = g.laplacian()
    s = finite_time_schedule(g)
    i = next(i for i, st in enumerate(s.stages) if st.kind == PAIR_FIRST)
    first, second = s.stages[i], s.stages[i + 1]
    lam = first.eigenvalue
    assert isinstance(first.c1, float) and isinstance(first.c2, float)
    assert first.c1 == pytest.approx(2 * lam.real / abs(lam) ** 2)
    assert first.c2 == pytest.approx(1 / abs(lam) ** 2)
    # run the two rounds on the identity
    x, w = initial_state(np.eye(g.n))
    for stage in (first, second):
        x, w = apply_round(stage, x, w, in_neighbour_sum(g, outgoing(stage, x, w)), g.in_degree)
    assert x.dtype == np.float64 and w.dtype == np.float64
    np.testing.assert_array_equal(w, 0.0)  # w is scratch within the pair
    quadratic = np.eye(g.n) - first.c1 * L + first.c2 * L @ L
    complex_product = (np.eye(g.n) - L / lam) @ (np.eye(g.n) - L / lam.conjugate())
    np.testing.assert_allclose(x, quadratic, atol=1e-14)
    np.testing.assert_allclose(complex_product.imag, 0.0, atol=1e-14)
    np.testing.assert_allclose(x, complex_product.real, atol=1e-14)


# ----------------------------------------------------------------------------- other graphs


@pytest.mark.parametrize("n", [2, 3, 5, 8, 12])
def test_complete_graph_one_round(n):
    g = complete(n)
    s = finite_time_schedule(g)
    assert s.rounds == 1
    (stage,) = s.stages
    assert stage.kind == REAL and stage.c1 == pytest.approx(1.0 / n)
    ((lam, index),) = s.distinct
    assert lam == pytest.approx(n) and lam.imag == 0.0 and index == 1
    np.testing.assert_allclose(s.matrix(), _projector(n), atol=1e-15)
    _assert_average(g, s)


@pytest.mark.parametrize(
    ("n", "degree", "seed"),
    [(6, 2, 0), (10, 3, 1), (16, 2, 2), (24, 3, 0), (24, 3, 4), (30, 5, 3), (40, 4, 7)],
)
def test_random_balanced(n, degree, seed):
    g = random_balanced(n, degree, seed)
    s = finite_time_schedule(g)
    assert s.rounds == sum(p for _, p in s.distinct) <= n - 1
    # real factors one round, conjugate pairs two
    real_rounds = sum(p for e, p in s.distinct if e.imag == 0.0)
    assert s.rounds == real_rounds + 2 * sum(1 for st in s.stages if st.kind == PAIR_FIRST)
    assert s.error < 1e-12
    _assert_average(g, s)


@pytest.mark.parametrize("graph", SMALL, ids=_ids(SMALL))
def test_small_graphs(graph):
    s = finite_time_schedule(graph)
    np.testing.assert_allclose(s.matrix(), _projector(graph.n), atol=1e-14)
    _assert_average(graph, s)


def test_small_ring_rounds():
    # n = 1: nothing to do; n = 2: eigenvalue 2; n = 3: {3, 3}; n = 4: {2, 2, 4};
    # n = 5 (offsets -1, 1): 2 - 2 cos(2 pi k / 5) = {1.38, 1.38, 3.62, 3.62}
    rounds = [finite_time_schedule(g).rounds for g in SMALL[:5]]
    assert rounds == [0, 1, 1, 2, 2]
    assert finite_time_schedule(ring(5)).rounds == 1  # ring(5) with offsets +-1, +-2 = K5
    assert [finite_time_schedule(directed_ring(n)).rounds for n in (2, 3, 4, 5)] == [1, 2, 3, 4]


def test_single_agent_has_no_rounds():
    for g in (Digraph(((),), name="one"), complete(1)):
        s = finite_time_schedule(g)
        assert s.rounds == 0 and s.stages == () and s.eigenvalues == () and s.error == 0.0
        np.testing.assert_array_equal(s.matrix(), [[1.0]])
        values = np.array([[1.5, -2.0, 7.0]])
        np.testing.assert_array_equal(run_schedule(g, s, values), values)


# ----------------------------------------------------------------------------- defective L


def test_defective_laplacians_are_defective():
    # the search result, re-checked: algebraic multiplicity > geometric multiplicity
    for g, lam, algebraic in ((DEFECTIVE_A, 2, 2), (DEFECTIVE_B, 2, 3), (DEFECTIVE_C, 3, 3),
                              (DEFECTIVE_D, 1, 2)):
        g.validate()
        L = g.laplacian()
        geometric = g.n - np.linalg.matrix_rank(L - lam * np.eye(g.n))
        generalized = g.n - np.linalg.matrix_rank(np.linalg.matrix_power(L - lam * np.eye(g.n), 2))
        assert geometric < algebraic == generalized, g.name


@pytest.mark.parametrize(
    ("graph", "distinct", "rounds"),
    [
        (DEFECTIVE_A, [(1, 1), (2, 2)], 3),
        (DEFECTIVE_B, [(2, 2)], 2),
        (DEFECTIVE_C, [(3, 2), (5, 1)], 3),
        (DEFECTIVE_D, [(1, 2), (2 - 1j, 1), (2 + 1j, 1)], 4),
    ],
    ids=["A", "B", "C", "D"],
)
def test_defective_laplacian_repeats_factors(graph, distinct, rounds):
    s = finite_time_schedule(graph)
    assert s.rounds == rounds
    assert len(s.distinct) == len(distinct)
    for (got, p), (want, q) in zip(s.distinct, distinct, strict=True):
        assert abs(got - want) < 1e-9 and p == q
    np.testing.assert_allclose(s.matrix(), _projector(graph.n), atol=1e-13)
    _assert_average(graph, s)
    # each distinct eigenvalue once is not enough: the Jordan block survives
    L = graph.laplacian()
    once = np.eye(graph.n, dtype=complex)
    for lam, _ in s.distinct:
        once = once @ (np.eye(graph.n) - L / lam)
    assert np.abs(once - _projector(graph.n)).max() > 0.01


# Small random balanced graphs are often defective (about 1 in 4 for n <= 24 and degree
# 2 or 3: A = D - L, a sum of permutation matrices, tends to be singular with nilpotent
# parts, so lambda = degree is defective). For 420 of them (n = 6..24, degree 2..4,
# seeds 0..19) the rounds were checked against the exact degree of the minimal
# polynomial (rational arithmetic): all equal. A few, with their exact structure:
@pytest.mark.parametrize(
    ("args", "rounds", "indices"),
    [
        ((6, 2, 1), 3, {2: 2}),
        ((8, 2, 3), 6, {2: 4, 3: 2}),  # 7 nonzero eigenvalues, only 2 distinct
        ((8, 3, 2), 7, {3: 3, 4: 2}),
        ((16, 2, 2), 14, {2: 2}),  # eigenvalue 2: Jordan blocks of sizes 2 and 1
        ((16, 2, 10), 14, {2: 4}),
    ],
    ids=str,
)
def test_random_balanced_defective(args, rounds, indices):
    g = random_balanced(*args)
    s = finite_time_schedule(g)
    assert s.rounds == rounds
    defective = {round(e.real): e for e, p in s.distinct if p > 1}
    assert {round(e.real): p for e, p in s.distinct if p > 1} == indices
    L = g.laplacian()
    for lam, p in indices.items():
        # dim ker (L - lam I)^k grows up to k = p and not beyond (p = largest Jordan block)
        nullity = [g.n - np.linalg.matrix_rank(np.linalg.matrix_power(L - lam * np.eye(g.n), k))
                   for k in range(1, p + 2)]
        assert nullity[p - 2] < nullity[p - 1] == nullity[p]
        assert defective[lam].imag == 0.0 and abs(defective[lam] - lam) < 1e-12
    np.testing.assert_allclose(s.matrix(), _projector(g.n), rtol=0, atol=1e-13)
    _assert_average(g, s)


# ----------------------------------------------------------------------------- matrix, driver


@pytest.mark.parametrize("graph", GRAPHS, ids=_ids(GRAPHS))
def test_matrix_is_the_averaging_projector(graph):
    s = finite_time_schedule(graph)
    M = s.matrix()
    assert M.dtype == np.float64 and M.shape == (graph.n, graph.n)
    np.testing.assert_allclose(M, _projector(graph.n), rtol=0, atol=1e-12)
    assert s.error == float(np.abs(M - _projector(graph.n)).max()) < 1e-12
    assert s.rounds == len(s.stages) == len(s.eigenvalues) == sum(p for _, p in s.distinct)
    # real arithmetic: Python float coefficients, complex eigenvalues only as labels
    assert all(type(st.c1) is float and type(st.c2) is float for st in s.stages)


@pytest.mark.parametrize("graph", GRAPHS, ids=_ids(GRAPHS))
def test_run_schedule_equals_matrix_times_values(graph):
    s = finite_time_schedule(graph)
    values = _values(graph.n, channels=7, seed=3)
    out = run_schedule(graph, s, values)
    np.testing.assert_allclose(out, s.matrix() @ values, rtol=0,
                               atol=1e-12 * np.abs(values).max())
    # a single channel without the channel axis works as well
    np.testing.assert_allclose(run_schedule(graph, s, values[:, 0]), out[:, 0], rtol=0,
                               atol=1e-12 * np.abs(values).max())


def test_agent_driver_loop_matches_run_schedule_bit_for_bit():
    # what an agent does: own x, w, own in-degree, and the sum of what it received,
    # added in sorted in-neighbour order
    g = random_balanced(16, 3, 5)
    s = finite_time_schedule(g)
    values = _values(g.n, channels=5, seed=9)
    x, w = initial_state(values)
    for stage in s.stages:
        sent = outgoing(stage, x, w)
        received = np.zeros_like(sent)
        for k, row in enumerate(g.in_neighbours):
            for j in row:
                received[k] = received[k] + sent[j]
        np.testing.assert_array_equal(received, in_neighbour_sum(g, sent))
        x, w = apply_round(stage, x, w, received, g.in_degree)
    np.testing.assert_array_equal(x, run_schedule(g, s, values))


def test_apply_round_is_pure_and_real():
    g = directed_ring(6, 1)
    s = finite_time_schedule(g)
    x, w = initial_state(_values(6, channels=3))
    x0, w0 = x.copy(), w.copy()
    for stage in s.stages:
        assert isinstance(stage.c1, float) and isinstance(stage.c2, float)
        x1, w1 = apply_round(stage, x, w, in_neighbour_sum(g, outgoing(stage, x, w)),
                             g.in_degree)
        assert x1.dtype == np.float64 and w1.dtype == np.float64
        np.testing.assert_array_equal(x, x0)
        np.testing.assert_array_equal(w, w0)
    assert outgoing(Stage(PAIR_SECOND, 1j, 0.0, 1.0), x, w) is w
    assert outgoing(Stage(PAIR_FIRST, 1j, 0.0, 1.0), x, w) is x
    assert outgoing(Stage(REAL, 2.0, 0.5), x, w) is x


def test_leja_order_keeps_intermediate_vectors_bounded():
    for g in (ring(50), directed_ring(50, 1)):
        s = finite_time_schedule(g)
        x, w = initial_state(np.eye(g.n))
        biggest = 0.0
        for stage in s.stages:
            x, w = apply_round(stage, x, w, in_neighbour_sum(g, outgoing(stage, x, w)),
                               g.in_degree)
            biggest = max(biggest, np.abs(x).max())
        # in ascending order the entries reach ~6e4 (ring) and ~1e10 (directed ring)
        assert biggest < 100.0, g.name


@pytest.mark.parametrize(
    ("graph", "rounds"),
    [
        (ring(12), 4),
        (directed_ring(12, 1), 11),
        (directed_ring(12, 2), 10),
        (complete(12), 1),
        *((random_balanced(24, 3, seed), 23) for seed in range(5)),
        (ring(50), 24),  # 24 distinct: 5 is a fourfold eigenvalue (k = 10, 15, 35, 40)
        (random_balanced(50, 4, 0), 49),
    ],
    ids=lambda v: v.name if isinstance(v, Digraph) else str(v),
)
def test_measured_rounds_and_errors(graph, rounds):
    s = finite_time_schedule(graph)
    assert s.rounds == rounds
    assert s.error < 1e-14


# ----------------------------------------------------------------------------- refusals


def test_unbalanced_graph_is_refused():
    # 3-cycle plus a chord 0 -> 2: strongly connected, agent 0 sends twice
    g = from_edges(3, [(0, 1), (1, 2), (2, 0), (0, 2)], name="chord")
    with pytest.raises(TopologyError, match=r"'chord'.*not balanced"):
        finite_time_schedule(g)


def test_not_strongly_connected_graph_is_refused():
    g = from_edges(4, [(0, 1), (1, 0), (2, 3), (3, 2)], name="two pairs")
    with pytest.raises(TopologyError, match=r"'two pairs'.*not strongly connected"):
        finite_time_schedule(g)
    with pytest.raises(TopologyError, match="no agents"):
        finite_time_schedule(Digraph((), name="empty"))


def test_ill_conditioned_schedule_is_refused_with_advice():
    # no graph tried (up to 400 agents) is ill-conditioned after Leja ordering, so the
    # refusal is provoked with an unreachable error bound
    g = directed_ring(12, 1)
    with pytest.raises(TopologyError) as info:
        finite_time_schedule(g, max_error=1e-30)
    message = str(info.value)
    assert "directed_ring(n=12, hops=1)" in message
    assert "ill-conditioned" in message and "11 rounds" in message
    assert 'consensus.method = "pi" or "ratio"' in message


def test_bad_tolerance_and_wrong_graph_or_shape_are_refused():
    with pytest.raises(TopologyError, match="tolerance"):
        finite_time_schedule(ring(12), tolerance=0.0)
    s = finite_time_schedule(ring(12))
    with pytest.raises(TopologyError, match="computed for topology"):
        run_schedule(ring(13), s, np.zeros((13, 2)))
    with pytest.raises(TopologyError, match="leading agent axis of length 12"):
        run_schedule(ring(12), s, np.zeros((11, 2)))
    with pytest.raises(TopologyError, match="stage kind"):
        Stage("complex", 1j, 0.0)


def test_schedule_is_frozen():
    s = finite_time_schedule(ring(12))
    with pytest.raises(AttributeError):
        s.error = 0.0  # type: ignore[misc]
    with pytest.raises(AttributeError):
        s.stages[0].c1 = 1.0  # type: ignore[misc]
