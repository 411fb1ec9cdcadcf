"""Injected faults (counter-based decisions per message) and the loss-robust ratio
consensus, in isolation and in the engine."""

from __future__ import annotations

import numpy as np
import pytest

from agent.consensus import ratio_give, ratio_take
from agent.errors import ConfigError
from agent.faults import (
    COMMAND,
    DRAWS,
    EDGE,
    FIX,
    Crash,
    FaultPlan,
    LinkFaults,
    LinkSet,
    fault_seed,
    plan_from_section,
    uniforms,
)
from agent.spec import load_spec
from simworld.engine import run
from topologies.graph import directed_ring, ring

EDGES = ring(12).edges


def plan(section: dict | None = None, run_seed: int = 0, **link) -> FaultPlan:
    return plan_from_section({**(section or {}), **link}, 12, EDGES, run_seed=run_seed)


def losses(faults: dict, count: int = 20000, seed: int = 0) -> np.ndarray:
    """One link's lost messages over ``count`` steps (one message per step)."""
    links = LinkSet(plan({"seed": seed, **faults}), EDGE, [(0, 1)], rounds=1)
    return np.array([links.decide(step).sent[0] == 0 for step in range(count)])


def losses_across_links(faults: dict, count: int = 20000, seed: int = 0) -> np.ndarray:
    """The lost messages of step 0 on ``count`` links (independent loss needs no chain)."""
    links = LinkSet(plan({"seed": seed, **faults}), EDGE, [(0, k) for k in range(count)])
    return links.decide(0).sent == 0


# ------------------------------------------------------------------ the hash


def test_uniforms_are_a_pure_function_of_the_message() -> None:
    source, destination = np.array([0, 1, 2]), np.array([1, 2, 0])
    first = uniforms(7, EDGE, source, destination, 3, 4)
    assert first.shape == (3, DRAWS)
    assert np.all((first >= 0) & (first < 1))
    np.testing.assert_array_equal(first, uniforms(7, EDGE, source, destination, 3, 4))
    # every argument matters
    for changed in (uniforms(8, EDGE, source, destination, 3, 4),
                    uniforms(7, FIX, source, destination, 3, 4),
                    uniforms(7, EDGE, destination, source, 3, 4),
                    uniforms(7, EDGE, source, destination, 4, 4),
                    uniforms(7, EDGE, source, destination, 3, 5)):
        assert not np.any(changed == first)
    # a link's draws do not depend on which other links are asked about
    np.testing.assert_array_equal(uniforms(7, EDGE, source[1:], destination[1:], 3, 4),
                                  first[1:])
    many = uniforms(1, EDGE, np.zeros(50000, int), np.arange(50000), 0, 0)
    assert abs(many.mean() - 0.5) < 0.01 and abs(many.std() - np.sqrt(1 / 12)) < 0.01


def test_fault_seed_derives_from_the_run_seed() -> None:
    assert plan(run_seed=3).seed == fault_seed(3) == plan(run_seed=3).seed
    assert fault_seed(3) != fault_seed(4)
    assert plan({"seed": 11}, run_seed=3).seed == 11
    lost = [LinkSet(plan(run_seed=s, loss=0.5), EDGE, EDGES, rounds=1).decide(0).sent == 0
            for s in (0, 1)]
    assert not np.array_equal(*lost)


# ------------------------------------------------------------------ decisions


def test_independent_loss_rate_and_determinism():
    lost = losses_across_links({"loss": 0.3})
    assert abs(lost.mean() - 0.3) < 0.02
    assert np.array_equal(lost, losses_across_links({"loss": 0.3}))
    assert not np.array_equal(lost, losses_across_links({"loss": 0.3}, seed=1))
    # and over the messages of one link
    over_time = losses({"loss": 0.3}, count=3000)
    assert abs(over_time.mean() - 0.3) < 0.03
    assert np.array_equal(over_time, losses({"loss": 0.3}, count=3000))


def test_sender_receiver_and_engine_agree() -> None:
    """Each evaluates its own LinkSet over its own links, in its own order."""
    faults = plan(loss=0.3, reorder=0.1, duplicate=0.2)
    engine = LinkSet(faults, EDGE, EDGES, rounds=10)
    sender = LinkSet(faults, EDGE, [e for e in EDGES if e[0] == 4], rounds=10)
    receiver = LinkSet(faults, EDGE, [e for e in EDGES if e[1] == 7], rounds=10)
    for step in (5, 0, 3):
        for rnd in (9, 0, 4):
            everyone = engine.decide(step, rnd)
            index = {edge: i for i, edge in enumerate(EDGES)}
            for links in (sender, receiver):
                mine = links.decide(step, rnd, count=False)
                rows = [index[(int(s), int(d))] for s, d in zip(links.source, links.destination,
                                                                 strict=True)]
                np.testing.assert_array_equal(mine.sent, everyone.sent[rows])
                np.testing.assert_array_equal(mine.reordered, everyone.reordered[rows])
                np.testing.assert_array_equal(mine.delay, everyone.delay[rows])
            # asking about some links only gives the same answers for them
            some = engine.decide(step, rnd, which=[3, 1], count=False)
            np.testing.assert_array_equal(some.sent, everyone.sent[[3, 1]])
    assert sum(sender.counts.values()) == sum(receiver.counts.values()) == 0
    assert engine.counts["injected_loss"] > 0


def test_streams_are_independent() -> None:
    faults = plan({"loss": 0.5, "fixes": {"loss": 0.5}, "commands": {"loss": 0.5}})
    links = [(0, 1), (1, 2), (2, 3), (3, 4)] * 25
    edge = LinkSet(faults, EDGE, [(0, 1)], rounds=1)
    fix = LinkSet(faults, FIX, [(-1, 1)])
    command = LinkSet(faults, COMMAND, [(0, -1)])
    patterns = [np.array([s.decide(step).sent[0] for step in range(len(links))])
                for s in (edge, fix, command)]
    assert not np.array_equal(patterns[0], patterns[1])
    assert not np.array_equal(patterns[1], patterns[2])


def _mean_run(lost: np.ndarray) -> float:
    edges = np.flatnonzero(np.diff(np.r_[0, lost.astype(int), 0]))
    runs = edges[1::2] - edges[::2]
    return float(runs.mean())


def test_gilbert_elliott_loss_comes_in_bursts():
    bursty = {"p_good_to_bad": 0.05, "p_bad_to_good": 0.2, "loss_good": 0.0, "loss_bad": 0.9}
    lost = losses(bursty, count=6000)
    # stationary share of the bad state 0.05 / 0.25 = 0.2, losing 0.9 of it
    assert abs(lost.mean() - 0.18) < 0.03
    independent = losses_across_links({"loss": float(lost.mean())})
    # a loss run goes on with probability about 0.8 * 0.9 (mean length 3.6), against
    # 0.18 for independent loss (mean length 1.2)
    assert _mean_run(lost) > 2.5 * _mean_run(independent)


def test_the_bursty_chain_catches_up_over_skipped_messages():
    faults = plan(p_good_to_bad=0.1, p_bad_to_good=0.3, loss_bad=1.0)
    every = LinkSet(faults, EDGE, EDGES[:4], rounds=3)
    sparse = LinkSet(faults, EDGE, EDGES[:4], rounds=3)
    for step in range(60):
        for rnd in range(3):
            all_of_them = every.decide(step, rnd)
            if (3 * step + rnd) % 7 == 0:  # a sender that skipped the others
                np.testing.assert_array_equal(sparse.decide(step, rnd).sent, all_of_them.sent)


def test_delay_jitter_duplicates():
    links = LinkSet(plan(delay=0.05, jitter=0.01, duplicate=0.5), EDGE, EDGES[:1], rounds=1)
    decisions = [links.decide(step) for step in range(2000)]
    delay = np.array([d.delay[0] for d in decisions])
    assert delay.min() >= 0.05 and delay.max() <= 0.06 and delay.std() > 0.002
    sent = np.array([d.sent[0] for d in decisions])
    assert set(sent) == {1, 2} and 0.45 < np.mean(sent == 2) < 0.55
    twice = decisions[int(np.flatnonzero(sent == 2)[0])]
    first = float(twice.delay[0])
    assert twice.copies(0, 0.02, "realtime") == [first, first + 0.001]
    assert links.counts["injected_duplicate"] == int((sent == 2).sum())
    assert links.counts["injected_delay"] == 2000


def test_lost_messages_have_no_copies():
    links = LinkSet(plan(loss=1.0), EDGE, EDGES[:3], rounds=1)
    decisions = links.decide(0)
    np.testing.assert_array_equal(decisions.sent, 0)
    assert not decisions.on_time.any()
    assert decisions.copies(1, 0.02, "lockstep") == []
    assert links.counts["injected_loss"] == 3


def test_reordered_messages_are_late():
    links = LinkSet(plan(reorder=0.3, reorder_delay=0.05), EDGE, EDGES, rounds=1)
    decisions = links.decide(2)
    assert decisions.reordered.any() and not decisions.reordered.all()
    np.testing.assert_array_equal(decisions.on_time, ~decisions.reordered)
    np.testing.assert_array_equal(decisions.sent, 1)
    late = int(np.flatnonzero(decisions.reordered)[0])
    assert decisions.copies(late, 0.05, "realtime") == [0.05]
    assert decisions.copies(late, 0.05, "lockstep") == [0.0]


def test_no_faults_decide_everything_sent():
    links = LinkSet(FaultPlan(), EDGE, EDGES, rounds=10)
    assert not links.active
    decisions = links.decide(3, 2)
    assert decisions.on_time.all() and (decisions.sent == 1).all()
    assert not decisions.delay.any()


def test_partitions_split_and_window():
    faults = plan({"partitions": [{"start": 30.0, "end": 40.0, "split": [0, 1, 2, 3, 4, 5]}]})
    crossing = {e for e in EDGES if (e[0] < 6) != (e[1] < 6)}
    assert faults.partitions[0].edges == crossing
    assert faults.cut(5, 6, 35.0) and not faults.cut(5, 6, 40.0) and not faults.cut(4, 5, 35.0)
    assert faults.edges_active and faults.active
    links = LinkSet(faults, EDGE, EDGES, rounds=10, dt=0.1)
    assert links.active
    cut = np.array([e in crossing for e in EDGES])
    np.testing.assert_array_equal(links.decide(350, 3).sent == 0, cut)
    assert (links.decide(400, 0).sent == 1).all()
    assert (links.decide(299, 9).sent == 1).all()
    everything = plan({"partitions": [{"start": 0.0, "end": 1.0}]})
    assert everything.partitions[0].edges == frozenset(EDGES)
    listed = plan({"partitions": [{"start": 0.0, "end": 1.0, "edges": [[0, 1], [1, 0]]}]})
    assert listed.partitions[0].edges == {(0, 1), (1, 0)}


def test_per_edge_overrides_and_crashes():
    faults = plan({"loss": 0.1, "edges": [{"src": 0, "dst": 1, "duplicate": 0.5}],
                   "crashes": [{"agent": 3, "at": 5.0, "restart": 9.0}, {"agent": 4, "at": 2}]})
    assert faults.edge_faults(0, 1) == LinkFaults(loss=0.1, duplicate=0.5)
    assert faults.edge_faults(1, 0) == LinkFaults(loss=0.1)
    assert faults.crashes == (Crash(3, 5.0, 9.0), Crash(4, 2.0, None))
    assert faults.active


def test_timed_faults_and_activity():
    assert not FaultPlan().active and not FaultPlan().edges_active
    assert plan(delay=0.1).timed_faults() == ["delay"]
    assert plan({"jitter": 0.1}).timed_faults() == ["jitter"]
    assert plan({"edges": [{"src": 0, "dst": 1, "delay": 0.2}]}).timed_faults() == ["delay"]
    only_fixes = plan({"fixes": {"loss": 0.1}})
    assert only_fixes.active and not only_fixes.edges_active
    assert LinkFaults(p_good_to_bad=0.1).bursty and not LinkFaults(loss=0.5).bursty


@pytest.mark.parametrize(
    "section, message",
    [
        ({"los": 0.1}, "unknown keys"),
        ({"loss": 1.5}, "probability"),
        ({"delay": -1}, "[0, 60]"),
        ({"loss": True}, "must be a number"),
        ({"seed": 1.5}, "faults.seed must be an integer"),
        ({"edges": [{"src": 0, "dst": 6, "loss": 0.5}]}, "not an edge"),
        ({"edges": [{"src": 0, "loss": 0.5}]}, "src, dst"),
        ({"edges": [{"src": 0, "dst": 1, "lose": 0.5}]}, "unknown keys"),
        ({"partitions": [{"start": 5.0, "end": 1.0}]}, "start < end"),
        ({"partitions": [{"start": 0.0}]}, "need start and end"),
        ({"partitions": [{"start": 0.0, "end": 1.0, "agents": [1]}]}, "unknown keys"),
        ({"crashes": [{"agent": 12, "at": 1.0}]}, "agent must be in"),
        ({"crashes": [{"agent": 1, "at": 3.0, "restart": 2.0}]}, "restart must come after"),
        ({"fixes": {"loss": "much"}}, "must be a number"),
        ({"commands": {"delay": 0.1}}, "only loss is injected on this link"),
        ({"fixes": {"reorder": 0.1}}, "only loss is injected on this link"),
    ],
)
def test_bad_fault_plans_are_refused(section, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        plan_from_section(section, 12, EDGES)


def test_faults_in_a_run_description():
    spec = load_spec("fig2", ["faults.loss=0.2", "faults.seed=5"])
    assert spec.faults.seed == 5 and spec.faults.edges == LinkFaults(loss=0.2)
    with pytest.raises(ConfigError, match="unknown keys"):
        load_spec("fig2", ["faults.lose=0.2"])


# ------------------------------------------------------------------ ratio consensus


def _ratio_consensus(graph, inputs, rounds, loss, seed=0):
    """Iterate ratio consensus with lossy links; returns y / z per agent."""
    n = graph.n
    rng = np.random.default_rng(seed)
    out_degree = np.array([len(o) for o in graph.out_neighbours], dtype=float)
    width = max(len(i) for i in graph.in_neighbours)
    y, z = inputs.copy(), np.ones(n)
    sent, sent_w = np.zeros_like(inputs), np.zeros(n)
    received = np.zeros((n, width, inputs.shape[1]))
    received_w = np.zeros((n, width))
    for _ in range(rounds):
        sent, sent_w = ratio_give(y, z, sent, sent_w, out_degree)
        incoming, incoming_w = received.copy(), received_w.copy()
        for k, nbrs in enumerate(graph.in_neighbours):
            for slot, j in enumerate(nbrs):
                if rng.random() >= loss:
                    incoming[k, slot], incoming_w[k, slot] = sent[j], sent_w[j]
        y, z = ratio_take(y, z, out_degree, incoming, incoming_w, received, received_w)
        received, received_w = incoming, incoming_w
    return y / z[:, None]


@pytest.mark.parametrize("loss", [0.0, 0.3, 0.6])
def test_ratio_consensus_reaches_the_exact_average_under_loss(loss):
    graph = directed_ring(9, hops=2)
    inputs = np.random.default_rng(4).normal(size=(9, 5))
    estimate = _ratio_consensus(graph, inputs, rounds=1500, loss=loss)
    assert np.max(np.abs(estimate - inputs.mean(axis=0))) < 1e-8


def test_engine_with_loss_is_reproducible_and_counts_what_it_injected():
    overrides = ["faults.loss=0.3", "consensus.method=ratio"]
    first = run(load_spec("fig2", overrides, duration=3.0))
    second = run(load_spec("fig2", overrides, duration=3.0))
    assert np.array_equal(first.series["estimates"], second.series["estimates"])
    injected = first.summary["injected"]["injected_loss"]
    messages = 31 * 10 * len(EDGES)
    assert 0.25 * messages < injected < 0.35 * messages
    assert first.summary["edge_messages_delivered"] == messages - injected
    # the loss pattern follows the run seed
    other = run(load_spec("fig2", overrides, duration=3.0, seed=1))
    assert other.summary["injected"]["injected_loss"] != injected


@pytest.mark.slow
def test_ratio_consensus_keeps_the_swarm_near_the_centralized_filter_under_loss():
    """Running sums deliver a lost message's mass later: under 50 % loss the
    decentralized estimates stay close to the centralized one."""
    summary = run(load_spec(
        "fig2", ["consensus.method=ratio", "faults.loss=0.5"], duration=30.0
    )).summary
    assert summary["final"]["estimate_gap"] < 0.2
    assert summary["ratios"]["coef_rmse_worst"] < 1.2
