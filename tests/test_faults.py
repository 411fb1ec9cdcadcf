"""Injected faults and the loss-robust ratio consensus, in isolation and in the engine."""

from __future__ import annotations

import numpy as np
import pytest

from agent.consensus import ratio_give, ratio_take
from agent.errors import ConfigError
from agent.faults import LinkFaults, LinkState, plan_from_section
from agent.runconfig import load
from simworld.engine import run
from simworld.scenario import build_scenario
from topologies.graph import directed_ring, ring

EDGES = ring(12).edges


def _losses(faults: LinkFaults, count: int = 20000, seed: int = 0) -> np.ndarray:
    link = LinkState(faults, seed, (0, 1, 2))
    return np.array([not link.decide() for _ in range(count)])


def test_independent_loss_rate_and_determinism():
    lost = _losses(LinkFaults(loss=0.3))
    assert abs(lost.mean() - 0.3) < 0.02
    assert np.array_equal(lost, _losses(LinkFaults(loss=0.3)))
    assert not np.array_equal(lost, _losses(LinkFaults(loss=0.3), seed=1))


def _mean_run(lost: np.ndarray) -> float:
    edges = np.flatnonzero(np.diff(np.r_[0, lost.astype(int), 0]))
    runs = edges[1::2] - edges[::2]
    return float(runs.mean())


def test_gilbert_elliott_loss_comes_in_bursts():
    bursty = LinkFaults(p_good_to_bad=0.05, p_bad_to_good=0.2, loss_good=0.0, loss_bad=0.9)
    lost = _losses(bursty)
    # stationary share of the bad state 0.05 / 0.25 = 0.2, losing 0.9 of it
    assert abs(lost.mean() - 0.18) < 0.03
    independent = _losses(LinkFaults(loss=float(lost.mean())))
    assert _mean_run(lost) > 3 * _mean_run(independent)


def test_delay_jitter_duplicates_and_cuts():
    link = LinkState(LinkFaults(delay=0.05, jitter=0.01, duplicate=0.5), 3, (0, 0, 1))
    decisions = [link.decide() for _ in range(2000)]
    first = np.array([d[0] for d in decisions])
    assert first.min() >= 0.05 and first.max() <= 0.06
    assert 0.45 < np.mean([len(d) == 2 for d in decisions]) < 0.55
    assert link.decide(cut=True) == []


def test_partitions_split_and_window():
    plan = plan_from_section(
        {"partitions": [{"start": 30.0, "end": 40.0, "split": [0, 1, 2, 3, 4, 5]}]}, 12, EDGES
    )
    crossing = {e for e in EDGES if (e[0] < 6) != (e[1] < 6)}
    assert plan.partitions[0].edges == crossing
    assert plan.cut(5, 6, 35.0) and not plan.cut(5, 6, 40.0) and not plan.cut(4, 5, 35.0)


@pytest.mark.parametrize(
    "section, message",
    [
        ({"los": 0.1}, "unknown keys"),
        ({"loss": 1.5}, "probability"),
        ({"delay": -1}, "[0, 60]"),
        ({"edges": [{"src": 0, "dst": 6, "loss": 0.5}]}, "not an edge"),
        ({"partitions": [{"start": 5.0, "end": 1.0}]}, "start < end"),
        ({"crashes": [{"agent": 12, "at": 1.0}]}, "agent must be in"),
        ({"fixes": {"loss": "much"}}, "must be a number"),
    ],
)
def test_bad_fault_plans_are_refused(section, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        plan_from_section(section, 12, EDGES)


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
    first = run(build_scenario(load("fig2", overrides, duration=3.0)))
    second = run(build_scenario(load("fig2", overrides, duration=3.0)))
    assert np.array_equal(first.series["estimates"], second.series["estimates"])
    injected = first.summary["injected"]["injected_loss"]
    messages = 31 * 10 * len(EDGES)
    assert 0.25 * messages < injected < 0.35 * messages


def test_ratio_consensus_keeps_the_swarm_near_the_centralized_filter_under_loss():
    """Running sums deliver a lost message's mass later: under 50 % loss the
    decentralized estimates stay close to the centralized one."""
    summary = run(build_scenario(load(
        "fig2", ["consensus.method=ratio", "faults.loss=0.5"], duration=30.0
    ))).summary
    assert summary["final"]["estimate_gap"] < 0.2
    assert summary["ratios"]["coef_rmse_worst"] < 1.2
