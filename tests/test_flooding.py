"""Measurement flooding (consensus.method = "flooding"): exact, order-free, light, hostile-proof.

- its sums are exact: the same items held in any order give the same bits, and equal
  the float sum of their channels to rounding;
- in the engine every agent ends at the centralized filter's estimate: fault-free on
  the note's ring, on fig3 and on a directed ring with the consensus formation law,
  and after 30 % message loss or a partition (the run drains what is in flight);
- the wire: a fig2 agent-step costs under 4 kB, a tenth of PI's, and the engine's
  count of PI's bytes is its encoded message size times the messages;
- a malformed batch is refused by the codec with its reason; an item out of the run's
  range, or one contradicting what is known, is dropped and counted.
"""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from agent import codec
from agent.flooding import DIRECT, EMPTY, Packet, diameter, item_dtype
from agent.spec import load_spec
from simworld import engine


def _items(method, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` items of one origin per step (origin 0 .. N-1 round-robin), valid."""
    items = np.zeros(count, dtype=item_dtype(False))
    n = method.graph.n
    items["origin"] = np.arange(count) % n
    items["step"] = np.arange(count) // n
    items["back"] = np.where(items["step"] > 0, 1, 0)
    items["gap"] = 1
    items["point"] = rng.uniform(0, 10, count) + 1j * rng.uniform(0, 10, count)
    items["ftilde"] = rng.normal(0, 0.3, count) + 1j * rng.normal(0, 0.3, count)
    return items


def test_sums_are_exact_and_independent_of_arrival_order():
    spec = load_spec("fig2", ["consensus.method=flooding"], duration=2)
    method = spec.method
    rng = np.random.default_rng(1)
    items = _items(method, 12 * 20, rng)
    states = []
    for order in (np.arange(len(items)), rng.permutation(len(items))):
        state = method.initial(1, 4, spec.channels, agents=np.array([0]))
        for chunk in np.array_split(items[order], 17):
            state = method.hold(state, [chunk])
        states.append(state)
    first, second = states
    assert np.array_equal(first.high, second.high) and np.array_equal(first.low, second.low)
    assert np.array_equal(method.average(first), method.average(second))
    # every origin's items are held in full, so the account is complete
    assert np.array_equal(first.watermark[0], np.full(12, 19)) and not first.beyond[0]
    exact = method.item_channels(items).sum(axis=0) / 12
    assert np.allclose(method.average(first)[0], exact, rtol=1e-13, atol=1e-12)


def test_an_item_is_counted_once_however_often_it_arrives():
    spec = load_spec("fig2", ["consensus.method=flooding"], duration=2)
    method = spec.method
    items = _items(method, 24, np.random.default_rng(2))
    state = method.initial(1, 4, spec.channels, agents=np.array([0]))
    once = method.hold(state, [items])
    thrice = method.hold(method.hold(once, [items[::-1]]), [np.concatenate([items, items])])
    assert np.array_equal(once.high, thrice.high) and np.array_equal(once.low, thrice.low)


def test_items_out_of_range_or_contradicting_are_dropped_and_counted():
    spec = load_spec("fig2", ["consensus.method=flooding"], duration=2)
    method = spec.method
    items = _items(method, 12, np.random.default_rng(3))
    state = method.hold(method.initial(1, 4, spec.channels, agents=np.array([0])), [items])
    bad = items[:4].copy()
    bad["origin"][0] = 12                     # no such agent
    bad["ftilde"][1] = 1e6                    # beyond any measurement of this run
    bad["gap"][2] = DIRECT                    # a sensor this run has not
    bad["step"][3], bad["back"][3] = 5, 9     # a link before step 0
    forged = items[4:6].copy()
    forged["ftilde"] += 0.5                   # another value for an item already known
    after = method.hold(state, [np.concatenate([bad, forged])])
    assert after.rejected[0] == 6
    assert np.array_equal(after.high, state.high) and np.array_equal(after.low, state.low)


def test_rounds_default_to_the_diameter_and_can_be_set():
    spec = load_spec("fig2", ["consensus.method=flooding"], duration=1)
    assert diameter(spec.graph) == 3 and spec.rounds == 3
    assert load_spec("fig2", ["consensus.method=flooding", "consensus.rounds=1"],
                     duration=1).rounds == 1
    with pytest.raises(ValueError, match="engine.kernel = operator"):
        load_spec("fig2", ["consensus.method=flooding", "engine.kernel=operator"], duration=1)


@pytest.mark.parametrize(("scenario", "settings"), [
    ("fig2", ()),
    ("fig2", ("consensus.rounds=1",)),  # pipelined: one hop per step, drained at the end
    ("fig3", ()),
    ("fig2", ("topology.kind=directed_ring", "formation.law=consensus")),
], ids=["fig2", "fig2-pipelined", "fig3", "directed-ring"])
def test_every_agent_ends_at_the_centralized_estimate(scenario, settings):
    spec = load_spec(scenario, ["consensus.method=flooding", *settings], duration=6)
    result = engine.run(spec)
    final, ratios = result.summary["final"], result.summary["ratios"]
    if final["estimate_gap"] is not None:  # fig3's truth is not in the span: no gap
        assert final["estimate_gap"] <= 1e-9
    assert ratios["flow_rmse_path_worst"] <= 1.000001
    estimates, centralized = result.series["estimates"], result.series["estimate_centralized"]
    scale = np.abs(centralized).max()
    assert np.abs(estimates[-1] - centralized[-1]).max() <= 1e-9 * scale
    if not settings:
        # every step, not only the end: D rounds bring every item of the step to everyone
        assert np.abs(estimates - centralized[:, None]).max() <= 1e-9 * scale


@pytest.mark.slow
@pytest.mark.parametrize("fault", [
    "faults.loss=0.3",
    "faults.partitions=[{start=5.0,end=15.0,split=[0,1,2,3,4,5]}]",
], ids=["loss-30", "partition"])
def test_lost_messages_cost_latency_never_information(fault):
    spec = load_spec("fig2", ["consensus.method=flooding", fault], duration=25)
    summary = engine.run(spec).summary
    assert summary["final"]["estimate_gap"] <= 1e-3
    assert summary.get("consensus_fallback") is None


def test_the_wire_is_light_and_counted():
    flood = engine.run(load_spec("fig2", ["consensus.method=flooding"], duration=3)).summary
    pi = engine.run(load_spec("fig2", [], duration=3)).summary
    per_step = flood["wire"]["edge_bytes_per_agent_step"]
    assert per_step <= 4096
    assert per_step <= pi["wire"]["edge_bytes_per_agent_step"] / 10
    # PI's messages all weigh the same: the fig2 message is 1,333 bytes once step > 255
    spec = load_spec("fig2", [], duration=3)
    size = len(codec.EdgeMessage(5, 300, 9, codec.SIZED_LIFE, 1 + 1j, {
        "tau": np.zeros(spec.channels), "eta": np.zeros(spec.channels)}).encode())
    assert size == 1333
    assert pi["wire"]["edge_messages"] == len(spec.graph.edges) * 10 * (spec.steps + 1)
    assert pi["wire"]["edge_bytes"] / pi["wire"]["edge_messages"] == pytest.approx(size, abs=3)


def test_a_flooding_packet_round_trips_and_a_malformed_one_is_refused():
    spec = load_spec("fig2", ["consensus.method=flooding"], duration=1)
    shapes = codec.Shapes.of(spec)
    items = _items(spec.method, 5, np.random.default_rng(4))
    items["gap"][0] = EMPTY
    packet = Packet(items, np.arange(12) - 1, frozenset({(3, 7), (0, 9)}), 41)
    payload = codec.EdgeMessage(2, 4, 1, 7, 1j, {"flood": packet}).encode()
    back = codec.decode(payload, "edge", 2, shapes).values["flood"]
    assert back.items.tobytes() == items.tobytes() and back.stamp == 41
    assert np.array_equal(back.watermark, packet.watermark) and back.beyond == packet.beyond
    raw = codec.unpack(payload)
    poisoned = items.copy()
    poisoned["ftilde"][2] = np.nan
    for name, value, reason in (("items", raw["items"][:-3], "shape"),
                                ("mark", raw["mark"][:8], "shape"),
                                ("items", poisoned.tobytes(), "nonfinite"),
                                ("beyond", b"\xff\x00" + raw["beyond"][2:], "field")):
        bad = dict(raw, **{name: value})
        with pytest.raises(codec.WireError) as error:
            codec.decode(msgpack.packb(bad, use_bin_type=True), "edge", 2, shapes)
        assert error.value.reason == reason, name


def test_an_item_named_again_long_after_it_was_counted_counts_once():
    """An item named again long after it was counted (an agent stopped for longer than
    the world's window of other methods' inputs names what it has no confirmation of)
    is not counted a second time."""
    from agent.flooding import ItemTable
    from agent.information import CentralizedFilter
    from simworld.acknowledged import KEPT_STEPS, Acknowledged

    spec = load_spec("fig2", ["consensus.method=flooding"], duration=60)
    method, n = spec.method, spec.agents
    table = ItemTable(n, spec.steps, with_centre=False)
    item = _items(method, 1, np.random.default_rng(3))  # origin 0, step 0
    table.admit(item)
    acknowledged = Acknowledged(n, method)
    start = CentralizedFilter.start(spec.layout, spec.prior_information)
    named = {0: np.eye(n, dtype=bool)[0]}
    acknowledged.hold(0, None)
    once = acknowledged.count(start, named, table)
    assert np.array_equal(once.information, start.update(method.item_channels(item)
                                                          ).information)
    # named again (its command's confirmation was lost) after the world's window
    for step in range(1, KEPT_STEPS + 50):
        acknowledged.hold(step, None)
    again = acknowledged.count(once, named, table)
    assert np.array_equal(again.information, once.information)
