"""Tests for agent.exchange: the neighbour memory (the one missing-value policy) and the
in-memory exchanges of the engine, with the run's injected faults."""

from __future__ import annotations

import numpy as np
import pytest

from agent.exchange import (
    CENTRE,
    CentralExchange,
    InMemoryExchange,
    NeighbourMemory,
    Outgoing,
    stamp_of,
)
from agent.faults import EDGE, FaultPlan, LinkSet, plan_from_section
from topologies.graph import Digraph, ring

DEGREE = np.array([2.0])


def outgoing(key: int = 0, stand_in: float = 7.0, centre: complex = 1 + 1j,
             count: int = 1) -> Outgoing:
    """What one round sends: a two-channel field ``x`` and a number ``w``."""
    return Outgoing(
        values={"x": np.full((count, 2), 9.0), "w": np.full(count, 9.0)},
        stand_in={"x": np.full((count, 1, 2), stand_in), "w": np.full((count, 1), stand_in)},
        centre=np.full(count, centre),
        key=key,
    )


def offered(memory: NeighbourMemory, key: int, values: list[float], mask: list[bool],
            step: int, rnd: int) -> None:
    """Offer per-slot values of agent 0 (``x`` = [v, v], ``w`` = v, centre = v i)."""
    v = np.asarray(values, dtype=float)[None]
    memory.offer(key, {"x": np.repeat(v[..., None], 2, axis=-1), "w": v},
                 np.asarray(mask)[None], stamp_of(step, rnd))
    memory.offer(CENTRE, {"centre": 1j * v}, np.asarray(mask)[None], stamp_of(step, rnd))


def slot_x(received, slot: int) -> float:
    values = received.values["x"][0, slot]
    assert values[0] == values[1]
    return float(values[0])


# ------------------------------------------------------------------ the memory


def test_stamps_order_steps_before_rounds() -> None:
    assert stamp_of(0, 0) < stamp_of(0, 1) < stamp_of(0, 10_000) < stamp_of(1, 0)
    assert stamp_of(3, 4) == 3 * 2**20 + 4


def test_stand_in_before_anything_is_heard() -> None:
    memory = NeighbourMemory(np.array([[True, True]]))
    received = memory.received(outgoing(stand_in=7.0, centre=2 + 3j), 0, 0, DEGREE, DEGREE)
    np.testing.assert_array_equal(received.values["x"], np.full((1, 2, 2), 7.0))
    np.testing.assert_array_equal(received.values["w"], np.full((1, 2), 7.0))
    # a neighbour's centre never heard: our own, which adds no formation offset
    np.testing.assert_array_equal(received.values["centre"], np.full((1, 2), 2 + 3j))
    assert not received.arrived.any() and not received.first.any()
    assert not received.restarted.any()
    assert received.missing == 2
    np.testing.assert_array_equal(received.in_degree, DEGREE)


def test_newest_value_is_kept_and_older_stamps_never_replace_it() -> None:
    memory = NeighbourMemory(np.array([[True, True]]))
    offered(memory, 0, [1.0, 1.0], [True, True], step=0, rnd=0)
    offered(memory, 0, [2.0, 0.0], [True, False], step=0, rnd=1)
    received = memory.received(outgoing(), 0, 1, DEGREE, DEGREE)
    assert slot_x(received, 0) == 2.0 and slot_x(received, 1) == 1.0
    np.testing.assert_array_equal(received.arrived, [[True, False]])
    assert received.missing == 1
    np.testing.assert_array_equal(received.values["centre"], [[2j, 1j]])
    # a later step's value, then an older one that came late: the newer stays
    offered(memory, 0, [5.0, 5.0], [True, True], step=3, rnd=0)
    offered(memory, 0, [4.0, 4.0], [True, True], step=2, rnd=9)
    received = memory.received(outgoing(), 3, 1, DEGREE, DEGREE)
    assert slot_x(received, 0) == 5.0 and slot_x(received, 1) == 5.0
    np.testing.assert_array_equal(received.values["centre"], [[5j, 5j]])
    assert not received.arrived.any()  # nothing of round (3, 1) came
    # an equal stamp (a duplicate) does not replace either
    offered(memory, 0, [6.0, 6.0], [True, True], step=3, rnd=0)
    assert slot_x(memory.received(outgoing(), 3, 1, DEGREE, DEGREE), 0) == 5.0


def test_offered_values_are_copied() -> None:
    memory = NeighbourMemory(np.array([[True]]))
    values = {"x": np.array([[[1.0, 1.0]]]), "w": np.array([[1.0]])}
    memory.offer(0, values, np.array([[True]]), stamp_of(0, 0))
    values["x"][...] = 99.0
    assert slot_x(memory.received(outgoing(), 0, 0, DEGREE, DEGREE), 0) == 1.0


def test_first_is_reported_once() -> None:
    memory = NeighbourMemory(np.array([[True, True]]))
    offered(memory, 0, [1.0, 0.0], [True, False], step=0, rnd=0)
    first = memory.received(outgoing(), 0, 0, DEGREE, DEGREE)
    np.testing.assert_array_equal(first.first, [[True, False]])
    offered(memory, 0, [1.0, 1.0], [True, True], step=0, rnd=1)
    second = memory.received(outgoing(), 0, 1, DEGREE, DEGREE)
    np.testing.assert_array_equal(second.first, [[False, True]])
    third = memory.received(outgoing(), 0, 2, DEGREE, DEGREE)
    assert not third.first.any()


def test_memory_keys_are_kept_apart() -> None:
    """A finite-time round's values mean something else in every round: round 1's value
    never stands in for round 0's."""
    memory = NeighbourMemory(np.array([[True]]))
    offered(memory, 1, [3.0], [True], step=0, rnd=1)
    received = memory.received(outgoing(key=0, stand_in=7.0), 1, 0, DEGREE, DEGREE)
    assert slot_x(received, 0) == 7.0
    received = memory.received(outgoing(key=1, stand_in=7.0), 1, 1, DEGREE, DEGREE)
    assert slot_x(received, 0) == 3.0
    # the centres ride on every round, under their own key
    np.testing.assert_array_equal(received.values["centre"], [[3j]])


def test_forget_after_a_restart() -> None:
    memory = NeighbourMemory(np.array([[True, True]]))
    offered(memory, 0, [1.0, 2.0], [True, True], step=0, rnd=0)
    memory.received(outgoing(), 0, 0, DEGREE, DEGREE)  # reports first
    memory.forget(np.array([[False, True]]))
    received = memory.received(outgoing(stand_in=7.0, centre=4j), 0, 1, DEGREE, DEGREE)
    np.testing.assert_array_equal(received.restarted, [[False, True]])
    assert slot_x(received, 0) == 1.0  # the other neighbour's value is kept
    assert slot_x(received, 1) == 7.0  # the old life's value means nothing now
    assert received.values["centre"][0, 1] == 4j
    assert not received.first.any()
    # restarted is reported once; the new life's first message is "first" again,
    # even with an older stamp than the old life's newest
    offered(memory, 0, [0.0, 8.0], [False, True], step=0, rnd=0)
    again = memory.received(outgoing(), 0, 2, DEGREE, DEGREE)
    assert not again.restarted.any()
    np.testing.assert_array_equal(again.first, [[False, True]])
    assert slot_x(again, 1) == 8.0


def test_padding_slots_give_zeros() -> None:
    valid = np.array([[True, False], [True, True]])
    memory = NeighbourMemory(valid)
    received = memory.received(outgoing(stand_in=7.0, count=2), 0, 0, DEGREE, DEGREE)
    np.testing.assert_array_equal(received.values["x"][0, 1], [0.0, 0.0])
    assert received.values["w"][0, 1] == 0.0 and received.values["centre"][0, 1] == 0
    assert received.values["w"][1, 1] == 7.0
    assert received.missing == 3
    # an offer into a padding slot is ignored
    memory.offer(0, {"x": np.full((2, 2, 2), 5.0), "w": np.full((2, 2), 5.0)},
                 np.ones((2, 2), bool), stamp_of(0, 0))
    received = memory.received(outgoing(count=2), 0, 0, DEGREE, DEGREE)
    np.testing.assert_array_equal(received.values["w"], [[5.0, 0.0], [5.0, 5.0]])
    np.testing.assert_array_equal(received.arrived, valid)
    assert received.missing == 0


# ------------------------------------------------------------------ in memory


def uneven_graph() -> Digraph:
    """In-degrees 1, 2, 1 (not balanced: the exchange does not need it to be)."""
    return Digraph(((1,), (0, 2), (1,)), name="uneven")


def round_values(n: int, step: int, rnd: int) -> dict[str, np.ndarray]:
    base = 1000.0 * step + 10.0 * rnd + np.arange(n)
    return {"x": np.stack([base, -base], axis=1), "w": base}


def exchange_outgoing(n: int, step: int, rnd: int, stand_in: float = -1.0) -> Outgoing:
    values = round_values(n, step, rnd)
    return Outgoing(values, {"x": np.full((n, 1, 2), stand_in), "w": np.full((n, 1), stand_in)},
                    values["w"] + 1j, key=0)


def test_gather_is_in_slot_order_with_zero_padding() -> None:
    exchange = InMemoryExchange(uneven_graph(), FaultPlan(), rounds=2, dt=0.1)
    np.testing.assert_array_equal(exchange.index, [[1, 3], [0, 2], [1, 3]])
    np.testing.assert_array_equal(exchange.valid, [[True, False], [True, True], [True, False]])
    np.testing.assert_array_equal(exchange.gather(np.array([10.0, 20.0, 30.0])),
                                  [[20.0, 0.0], [10.0, 30.0], [20.0, 0.0]])
    np.testing.assert_array_equal(exchange.in_degree, [1.0, 2.0, 1.0])
    np.testing.assert_array_equal(exchange.out_degree, [1.0, 2.0, 1.0])
    assert exchange.slot_edges == [(1, 0), (0, 1), (2, 1), (1, 2)]


def test_without_faults_every_message_arrives() -> None:
    graph = ring(6)
    exchange = InMemoryExchange(graph, FaultPlan(), rounds=3, dt=0.1)
    assert not exchange.lossy
    received = exchange.exchange(0, 0, exchange_outgoing(6, 0, 0))
    assert received.arrived.all() and received.missing == 0
    expected = exchange.gather(round_values(6, 0, 0)["x"])
    np.testing.assert_array_equal(received.values["x"], expected)
    np.testing.assert_array_equal(received.values["centre"],
                                  exchange.gather(round_values(6, 0, 0)["w"] + 1j))
    assert exchange.delivered == len(graph.edges)


@pytest.mark.parametrize(
    "section",
    [{"loss": 0.3}, {"loss": 0.2, "reorder": 0.2, "duplicate": 0.3},
     {"p_good_to_bad": 0.2, "p_bad_to_good": 0.3, "loss_bad": 0.9}],
    ids=["loss", "reorder", "bursty"],
)
def test_loss_drops_exactly_the_messages_the_link_set_decides(section) -> None:
    graph, rounds = ring(8), 3
    plan = plan_from_section(section, 8, graph.edges, run_seed=5)
    exchange = InMemoryExchange(graph, plan, rounds=rounds, dt=0.1)
    assert exchange.lossy
    # an independent evaluator of the same decisions (a receiver, say)
    judge = LinkSet(plan, EDGE, exchange.slot_edges, rounds=rounds, dt=0.1)
    newest = np.full(exchange.valid.shape, -1.0)  # the newest w that arrived per slot
    lost = delivered = 0
    for step in range(6):
        for rnd in range(rounds):
            on_time = judge.decide(step, rnd, count=False).on_time
            expected = np.zeros(exchange.valid.shape, bool)
            expected[exchange.valid] = on_time
            received = exchange.exchange(step, rnd, exchange_outgoing(8, step, rnd))
            np.testing.assert_array_equal(received.arrived, expected)
            assert received.missing == int((~expected).sum())
            sent = exchange.gather(round_values(8, step, rnd)["w"])
            newest = np.where(expected, sent, newest)
            # arrived: this round's value; missing: the newest known, else the stand-in
            np.testing.assert_array_equal(received.values["w"], newest)
            np.testing.assert_array_equal(received.values["x"][..., 0], newest)
            lost += int((~on_time).sum())
            delivered += int(on_time.sum())
    assert lost > 0 and delivered > 0
    assert exchange.delivered == delivered
    # the exchange counted what it injected, the judge did not
    assert sum(exchange.links.counts.values()) > 0
    assert sum(judge.counts.values()) == 0


def test_agents_sitting_a_step_out_neither_send_nor_take() -> None:
    """A lost fix (the only reason the engine sits an agent out) keeps the memory on."""
    graph = ring(6)
    plan = plan_from_section({"fixes": {"loss": 0.5}}, 6, graph.edges)
    exchange = InMemoryExchange(graph, plan, rounds=1, dt=0.1)
    assert exchange.lossy  # no edge faults, but a message may still be missing
    exchange.sending = np.array([True, False, True, True, True, True])
    received = exchange.exchange(0, 0, exchange_outgoing(6, 0, 0, stand_in=-1.0))
    from_one = exchange.index == 1
    assert not received.arrived[from_one].any()
    assert not received.arrived[1].any()  # agent 1 takes nothing in either
    others = ~from_one
    others[1] = False
    assert received.arrived[others].all()
    np.testing.assert_array_equal(received.values["w"][from_one], -1.0)
    np.testing.assert_array_equal(received.values["w"][1], -1.0)
    assert exchange.delivered == len(graph.edges) - len(graph.out_neighbours[1]) - len(
        graph.in_neighbours[1])
    # the next step it is back, and every message arrives again
    exchange.sending[:] = True
    received = exchange.exchange(1, 0, exchange_outgoing(6, 1, 0))
    assert received.arrived.all()


def test_partitions_cut_their_edges_in_their_window() -> None:
    graph = ring(6)
    plan = plan_from_section({"partitions": [{"start": 0.2, "end": 0.4, "split": [0, 1, 2]}]},
                             6, graph.edges)
    exchange = InMemoryExchange(graph, plan, rounds=1, dt=0.1)
    crossing = np.array([[(exchange.index[k, s] < 3) != (k < 3) for s in range(4)]
                         for k in range(6)])
    for step in range(6):
        received = exchange.exchange(step, 0, exchange_outgoing(6, step, 0))
        cut = 2 <= step < 4
        np.testing.assert_array_equal(received.arrived, ~crossing if cut else exchange.valid)


def test_central_exchange_returns_the_network_mean() -> None:
    graph = ring(5)
    exchange = CentralExchange(graph, FaultPlan(), rounds=1, dt=0.1)
    values = np.random.default_rng(0).normal(size=(5, 3))
    out = Outgoing({"x": values}, {"x": values[:, None]}, np.zeros(5, complex), key=0)
    received = exchange.exchange(0, 0, out)
    assert received.values["mean"].shape == (5, 1, 3)
    np.testing.assert_allclose(received.values["mean"][:, 0],
                               np.broadcast_to(values.mean(axis=0), (5, 3)), rtol=1e-15)
    np.testing.assert_array_equal(received.values["x"], exchange.gather(values))
