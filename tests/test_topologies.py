"""Tests for communication graphs and PI-consensus stability (docs/method.md, sections 1 and 7)."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from agent import errors as agent_errors
from topologies import (
    Digraph,
    build,
    check_stability,
    complete,
    continuous_matrix,
    directed_ring,
    from_edges,
    largest_stable_substep,
    load,
    max_real_part,
    random_balanced,
    ring,
    round_matrix,
    save,
    spectral_radius,
)
from topologies.errors import GainError, TopologyError, UnstableConsensusError
from topologies.graph import paper_offsets

PAPER = dict(k_p=5.0, k_i=5.0, xi=1.0)


def unbalanced() -> Digraph:
    # 3-cycle 0 -> 1 -> 2 -> 0 plus a chord 0 -> 2: strongly connected, agent 0 sends twice
    return from_edges(3, [(0, 1), (1, 2), (2, 0), (0, 2)], name="chord")


# ----------------------------------------------------------------------------- builders


def test_paper_ring_structure():
    g = ring(12)
    assert g.n == 12
    assert g.in_neighbours[0] == (1, 2, 10, 11)
    assert g.in_neighbours[5] == (3, 4, 6, 7)
    assert g.out_neighbours[0] == (1, 2, 10, 11)
    assert len(g.edges) == 48 and (1, 0) in g.edges
    assert g.is_symmetric() and g.is_balanced() and g.is_strongly_connected()
    assert g.max_in_degree == 4
    assert "offsets=(-2, -1, 1, 2)" in g.name
    assert g.validate() is g


def test_directed_ring_structure():
    g = directed_ring(12)
    assert g.in_neighbours[0] == (11,) and g.in_neighbours[3] == (2,)
    assert g.out_neighbours[0] == (1,)
    assert directed_ring(12, hops=2).in_neighbours[0] == (10, 11)
    assert not g.is_symmetric()
    assert g.is_balanced() and g.is_strongly_connected()
    with pytest.raises(TopologyError, match=r"hops must be an int in 1\.\.11"):
        directed_ring(12, hops=12)


def test_complete_structure():
    g = complete(5)
    assert g.in_neighbours[2] == (0, 1, 3, 4)
    assert len(g.edges) == 20
    np.testing.assert_array_equal(g.in_degree, 4)
    np.testing.assert_array_equal(g.out_degree, 4)
    assert complete(1).validate().n == 1


def test_ring_refuses_self_loops_and_duplicates():
    with pytest.raises(TopologyError, match=r"equal mod 3.*use offsets \(-1, 1\)"):
        ring(3)
    with pytest.raises(TopologyError, match=r"offset 12 is 0 mod 12.*self loop"):
        ring(12, (1, 12))
    with pytest.raises(TopologyError, match="offsets 1 and 13 are equal mod 12"):
        ring(12, (1, 13))


def test_edges_and_degrees_follow_receive_convention():
    g = from_edges(3, [(0, 1), (1, 2), (2, 0)])
    # src sends to dst, so dst lists src among its in-neighbours
    assert g.in_neighbours == ((2,), (0,), (1,))
    assert g.out_neighbours == ((1,), (2,), (0,))
    assert g.edges == [(0, 1), (1, 2), (2, 0)]
    h = unbalanced()
    np.testing.assert_array_equal(h.in_degree, [1, 1, 2])
    np.testing.assert_array_equal(h.out_degree, [2, 1, 1])
    assert h.in_degree.dtype.kind == "i"


def test_digraph_normalises_lists_to_sorted_tuples():
    g = Digraph([[2, 1], [0], [0]])
    assert g.in_neighbours == ((1, 2), (0,), (0,))
    assert hash(g) == hash(Digraph(((1, 2), (0,), (0,))))


@pytest.mark.parametrize(
    ("rows", "fragment"),
    [
        (((1,), (5,)), r"agent 1 lists neighbour 5, but ids must be in 0\.\.1"),
        (((1,), (1,)), r"agent 1 lists itself.*self loop"),
        (((1, 1), (0,)), "agent 0 lists neighbour 1 more than once"),
        (((1.0,), (0,)), "neighbour ids must be ints"),
        (((True,), (0,)), "neighbour ids must be ints"),
    ],
)
def test_digraph_refuses_bad_structure(rows, fragment):
    with pytest.raises(TopologyError, match=fragment):
        Digraph(rows, name="bad")


def test_validate_refuses_unbalanced_with_both_degrees():
    g = unbalanced()  # can be built and inspected
    assert g.is_strongly_connected() and not g.is_balanced()
    with pytest.raises(
        TopologyError,
        match=r"'chord'.*not balanced: agent 0 receives from 1 agents .* sends to 2",
    ):
        g.validate()


def test_validate_refuses_not_strongly_connected_and_names_a_pair():
    isolated = from_edges(3, [(0, 1), (1, 0)])
    assert not isolated.is_strongly_connected()
    with pytest.raises(TopologyError, match="from agent 0 to agent 2"):
        isolated.validate()
    # everyone hears from 0, but nobody's data reaches 0
    source = from_edges(3, [(0, 1), (1, 2), (2, 1)])
    assert not source.is_strongly_connected()
    with pytest.raises(TopologyError, match="from agent 1 to agent 0"):
        source.validate()
    with pytest.raises(TopologyError, match="not strongly connected"):
        ring(12, (2, -2)).validate()
    with pytest.raises(TopologyError, match="no agents"):
        Digraph(()).validate()


# ----------------------------------------------------------------------------- Laplacian


@pytest.mark.parametrize(
    "graph",
    [ring(12), directed_ring(7, 2), complete(4), random_balanced(9, 3, 1), unbalanced()],
    ids=lambda g: g.name,
)
def test_laplacian_matches_definition(graph):
    L = graph.laplacian()
    z = np.random.default_rng(0).normal(size=graph.n)
    expected = [sum(z[k] - z[j] for j in graph.in_neighbours[k]) for k in range(graph.n)]
    np.testing.assert_allclose(L @ z, expected, atol=1e-12)
    np.testing.assert_allclose(L.sum(axis=1), 0.0, atol=1e-12)
    assert np.allclose(L.sum(axis=0), 0.0) == graph.is_balanced()


def test_laplacian_entries_of_directed_ring():
    L = directed_ring(4).laplacian()
    expected = np.eye(4) - np.roll(np.eye(4), -1, axis=1)  # A[k, k-1] = 1
    np.testing.assert_array_equal(L, expected)


@pytest.mark.parametrize("n", [2, 3, 5, 8])
def test_algebraic_connectivity_of_complete_graph_is_n(n):
    assert complete(n).algebraic_connectivity() == pytest.approx(n)


def test_algebraic_connectivity_ring_and_directed():
    # circulant: lambda_1 = 4 - 2 cos(2 pi / n) - 2 cos(4 pi / n)
    assert ring(12).algebraic_connectivity() == pytest.approx(4 - 2 * math.cos(math.pi / 6) - 1)
    # directed ring: eigenvalues 1 - exp(-2 pi i m / n); smallest non-zero real part
    expected = 1 - math.cos(2 * math.pi / 12)
    assert directed_ring(12).algebraic_connectivity() == pytest.approx(expected)
    assert from_edges(4, [(0, 1), (1, 0), (2, 3), (3, 2)]).algebraic_connectivity() == (
        pytest.approx(0.0, abs=1e-12)
    )


# ----------------------------------------------------------------------------- random graphs


# (8, 6) exercises the relabelled-circulant fallback for some seeds
@pytest.mark.parametrize(
    ("n", "degree"), [(12, 3), (12, 1), (7, 4), (5, 3), (4, 3), (6, 5), (8, 6)]
)
def test_random_balanced_is_balanced_connected_and_regular(n, degree):
    for seed in range(6):
        g = random_balanced(n, degree, seed)
        g.validate()
        np.testing.assert_array_equal(g.in_degree, degree)
        np.testing.assert_array_equal(g.out_degree, degree)


def test_random_balanced_is_deterministic_per_seed():
    assert random_balanced(12, 3, 7) == random_balanced(12, 3, 7)
    graphs = {random_balanced(12, 3, seed).in_neighbours for seed in range(5)}
    assert len(graphs) == 5
    with pytest.raises(TopologyError, match=r"degree must be an int in 1\.\.11"):
        random_balanced(12, 12, 0)


def test_from_edges_refuses_bad_edges():
    with pytest.raises(TopologyError, match="self loop"):
        from_edges(3, [(1, 1)])
    with pytest.raises(TopologyError, match="appears more than once"):
        from_edges(3, [(0, 1), (0, 1)])
    with pytest.raises(TopologyError, match=r"ids must be in 0\.\.2"):
        from_edges(3, [(0, 3)])
    with pytest.raises(TopologyError, match=r"pair \[src, dst\]"):
        from_edges(3, [(0, 1, 2)])


# ----------------------------------------------------------------------------- files


def test_save_load_round_trip_json(tmp_path):
    g = random_balanced(10, 3, 4)
    path = tmp_path / "graph.json"
    save(g, path)
    data = json.loads(path.read_text())
    assert data["format"] == "flowswarm-topology" and data["version"] == 1
    assert data["agents"] == 10 and len(data["edges"]) == 30
    assert load(path) == g


def test_load_toml(tmp_path):
    path = tmp_path / "tri.toml"
    path.write_text(
        'format = "flowswarm-topology"\nversion = 1\nname = "tri"\nagents = 3\n'
        "edges = [[0, 1], [1, 2], [2, 0]]\n"
    )
    g = load(path)
    assert g.name == "tri" and g.in_neighbours == ((2,), (0,), (1,))
    with pytest.raises(TopologyError, match="JSON only"):
        save(g, tmp_path / "out.toml")


@pytest.mark.parametrize(
    ("patch", "fragment"),
    [
        ({"colour": "red"}, r"unknown key\(s\) \['colour'\]; accepted keys"),
        ({"format": "other"}, "format is 'other'"),
        ({"version": 2}, "only version 1"),
        ({"agents": 0}, "agents must be an int >= 1"),
        ({"edges": [[0, 0]]}, "self loop"),
        ({"edges": [[0, 5]]}, r"ids must be in 0\.\.2"),
    ],
)
def test_load_refuses_bad_files_naming_them(tmp_path, patch, fragment):
    data = {"format": "flowswarm-topology", "version": 1, "agents": 3, "edges": [[0, 1]]}
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data | patch))
    with pytest.raises(TopologyError, match=fragment) as info:
        load(path)
    assert str(path) in str(info.value)


def test_load_refuses_unreadable_and_unparsable(tmp_path):
    with pytest.raises(TopologyError, match="missing.json: cannot read"):
        load(tmp_path / "missing.json")
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(TopologyError, match="junk.json: is not valid JSON"):
        load(tmp_path / "junk.json")
    (tmp_path / "junk.toml").write_text("agents = = 3")
    with pytest.raises(TopologyError, match="junk.toml: is not valid TOML"):
        load(tmp_path / "junk.toml")
    (tmp_path / "partial.json").write_text('{"format": "flowswarm-topology", "version": 1}')
    with pytest.raises(TopologyError, match=r"missing key\(s\) \['agents', 'edges'\]"):
        load(tmp_path / "partial.json")


# ----------------------------------------------------------------------------- build


def test_build_kinds_and_shorthands(tmp_path):
    assert build({"kind": "ring", "offsets": [-2, -1, 1, 2]}, 12) == ring(12)
    assert build("ring", 12) == ring(12)
    assert build({"kind": "directed_ring", "hops": 2}, 8) == directed_ring(8, 2)
    assert build("directed_ring", 8) == directed_ring(8)
    assert build("complete", 4) == complete(4)
    spec = {"kind": "random_balanced", "degree": 3, "seed": 7}
    assert build(spec, 12) == random_balanced(12, 3, 7)
    save(ring(6, (-1, 1)), tmp_path / "six.json")
    assert build({"kind": "file", "path": "six.json"}, 6, base_dir=tmp_path).n == 6


def test_build_refuses_unknown_kinds_keys_and_bad_graphs(tmp_path):
    with pytest.raises(TopologyError, match=r"unknown topology kind 'star'; accepted kinds are \["):
        build({"kind": "star"}, 5)
    with pytest.raises(TopologyError, match="accepted shorthands are"):
        build("random_balanced", 5)
    with pytest.raises(TopologyError, match=r"\['hop'\]; accepted: \['kind', 'hops'\]"):
        build({"kind": "directed_ring", "hop": 1}, 5)
    with pytest.raises(TopologyError, match=r"needs key\(s\) \['degree'\]"):
        build({"kind": "random_balanced"}, 5)
    with pytest.raises(TopologyError, match="not strongly connected"):
        build({"kind": "ring", "offsets": [2, -2]}, 12)
    save(unbalanced(), tmp_path / "chord.json")
    with pytest.raises(TopologyError, match=r"chord\.json: .*not balanced"):
        build({"kind": "file", "path": str(tmp_path / "chord.json")}, 3)
    with pytest.raises(TopologyError, match="declares 3 agents but the run has n=4"):
        build({"kind": "file", "path": str(tmp_path / "chord.json")}, 4)


@pytest.mark.parametrize(
    ("n", "offsets"),
    [(1, ()), (2, (1,)), (3, (-1, 1)), (4, (-1, 1, 2)), (5, (-2, -1, 1, 2)),
     (12, (-2, -1, 1, 2))],
)
def test_paper_offsets_adapt_to_small_rings(n, offsets):
    assert paper_offsets(n) == offsets
    residues = [o % n for o in offsets]
    assert len(set(residues)) == len(residues) and 0 not in residues


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
def test_default_ring_builds_for_every_small_swarm(n):
    graph = build("ring", n)
    assert graph == build({"kind": "ring"}, n)
    assert graph.n == n and graph.is_symmetric() and graph.is_balanced()
    # everyone hears everyone else while the paper's four offsets do not fit
    expected = n - 1 if n <= 5 else 4
    assert all(len(nbrs) == expected for nbrs in graph.in_neighbours)
    if n == 1:
        assert graph.in_neighbours == ((),) and graph.edges == []
    else:
        assert graph == ring(n, paper_offsets(n))


def test_explicit_offsets_are_not_adapted():
    with pytest.raises(TopologyError, match="self loop"):
        build({"kind": "ring", "offsets": [1]}, 1)
    with pytest.raises(TopologyError, match="use offsets \\(-1, 1\\)"):
        ring(3)  # the paper's offsets named outright: refused, with the working ones


def test_graph_errors_are_value_errors_and_shared_with_agent():
    for error in (TopologyError, UnstableConsensusError, GainError):
        assert issubclass(error, ValueError)
    assert agent_errors.TopologyError is TopologyError
    assert agent_errors.UnstableConsensusError is UnstableConsensusError
    assert agent_errors.GainError is GainError


# ----------------------------------------------------------------------------- stability


def test_matrices_have_the_documented_blocks():
    g = ring(6, (-1, 1))
    L = g.laplacian()
    A = continuous_matrix(g, 2.0, 3.0, 0.5)
    np.testing.assert_allclose(A[:6, :6], -0.5 * np.eye(6) - 2.0 * L)
    np.testing.assert_allclose(A[:6, 6:], 3.0 * L)
    np.testing.assert_allclose(A[6:, :6], -3.0 * L)
    np.testing.assert_array_equal(A[6:, 6:], 0.0)
    np.testing.assert_allclose(round_matrix(g, 2.0, 3.0, 0.5, 0.1), np.eye(12) + 0.1 * A)


def test_paper_ring_is_stable_and_neutral_mode_is_left_out():
    g = ring(12)
    M = round_matrix(g, h=0.01, **PAPER)
    full = np.linalg.eigvals(M)
    assert np.min(np.abs(full - 1.0)) < 1e-12  # the neutral sum-of-eta mode
    assert np.max(np.abs(full)) >= 1.0 - 1e-12
    rho = spectral_radius(g, h=0.01, **PAPER)
    assert rho < 1.0
    assert check_stability(g, h=0.01, **PAPER) == pytest.approx(rho)
    assert max_real_part(g, **PAPER) == pytest.approx(-1.0)  # the mean decays at xi


def test_directed_rings_are_continuous_time_unstable():
    # docs/method.md, section 7: about +2.0 (receive from k-1) and +3.9 (k-1 and k-2)
    one = max_real_part(directed_ring(12, 1), **PAPER)
    two = max_real_part(directed_ring(12, 2), **PAPER)
    assert one == pytest.approx(2.0355, abs=1e-3)
    assert two == pytest.approx(3.8541, abs=1e-3)
    assert largest_stable_substep(directed_ring(12, 1), **PAPER) is None


def test_largest_stable_substep_on_paper_ring():
    g = ring(12)
    h_max = largest_stable_substep(g, **PAPER)
    assert h_max == pytest.approx(0.034444, abs=1e-5)  # docs/method.md, section 7: about 0.034
    assert spectral_radius(g, h=h_max * (1 - 1e-6), **PAPER) < 1.0
    assert spectral_radius(g, h=h_max * (1 + 1e-6), **PAPER) > 1.0
    # the stable set is the interval (0, h_max)
    for h in np.linspace(1e-4, 3 * h_max, 40):
        assert (spectral_radius(g, h=h, **PAPER) < 1.0) == (h < h_max)


def test_euler_iteration_reaches_the_mean_on_a_stable_graph():
    g, h, xi = ring(12), 0.01, 1.0
    tau0 = np.random.default_rng(3).normal(size=12)
    M = round_matrix(g, 5.0, 5.0, xi, h)
    z = np.concatenate([tau0, np.zeros(12)])
    drive = h * xi * np.concatenate([tau0, np.zeros(12)])
    for _ in range(4000):
        z = M @ z + drive
    np.testing.assert_allclose(z[:12], tau0.mean(), atol=1e-9)
    assert abs(z[12:].sum()) < 1e-9  # sum of eta is conserved


def test_check_stability_suggests_a_working_substep():
    g = ring(12)
    with pytest.raises(UnstableConsensusError) as info:
        check_stability(g, h=0.05, dt=0.1, **PAPER)
    message = str(info.value)
    assert g.name in message and "K_P=5" in message and "h=0.05" in message
    assert "h < 0.03444" in message and "at least p=3 rounds per step of dt=0.1" in message
    h_suggested = float(re.search(r"h < ([0-9.e-]+)", message).group(1))
    check_stability(g, h=h_suggested, **PAPER)
    check_stability(g, h=0.1 / 3, **PAPER)
    with pytest.raises(UnstableConsensusError):
        check_stability(g, h=0.1 / 2, **PAPER)


@pytest.mark.parametrize(("hops", "factor"), [(1, 4), (2, 2)])
def test_check_stability_suggests_a_working_k_p(hops, factor):
    g = directed_ring(12, hops)
    with pytest.raises(UnstableConsensusError) as info:
        check_stability(g, h=0.01, dt=0.1, **PAPER)
    message = str(info.value)
    assert "continuous-time system itself is unstable" in message
    assert "max real part" in message and "symmetric graph" in message
    match = re.search(r"Raise K_P to ([0-9.]+) \(= (\d+) K_I\).*needs h < ([0-9.e-]+)", message)
    assert match is not None
    k_p, h = float(match.group(1)), float(match.group(3))
    assert k_p == 5.0 * factor and int(match.group(2)) == factor
    assert check_stability(g, k_p, 5.0, 1.0, h) < 1.0
    p = int(re.search(r"at least p=(\d+)", message).group(1))
    check_stability(g, k_p, 5.0, 1.0, 0.1 / p)
    # the previous factor is not enough
    assert max_real_part(g, 5.0 * factor / 2, 5.0, 1.0) > 0


def test_zero_integral_gain_leaves_eta_out():
    # with K_I = 0, eta is frozen and decoupled: only the tau block matters
    assert check_stability(directed_ring(12), 1.0, 0.0, 1.0, 0.1) < 1.0


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        (dict(k_p=float("nan"), k_i=5.0, xi=1.0, h=0.01), "K_P must be finite"),
        (dict(k_p=-1.0, k_i=5.0, xi=1.0, h=0.01), "K_P must be >= 0"),
        (dict(k_p=5.0, k_i=-1.0, xi=1.0, h=0.01), "K_I must be >= 0"),
        (dict(k_p=5.0, k_i=5.0, xi=0.0, h=0.01), "xi must be > 0"),
        (dict(k_p=5.0, k_i=5.0, xi=1.0, h=0.0), "h must be > 0"),
        (dict(k_p=5.0, k_i=5.0, xi=1.0, h=float("inf")), "h must be finite"),
        (dict(k_p="5", k_i=5.0, xi=1.0, h=0.01), "K_P must be a real number"),
    ],
)
def test_bad_gains_raise_config_error(kwargs, fragment):
    with pytest.raises(GainError, match=fragment):
        check_stability(ring(12), **kwargs)


def test_stability_refuses_unbalanced_graph():
    with pytest.raises(TopologyError, match="not balanced"):
        spectral_radius(unbalanced(), h=0.01, **PAPER)
