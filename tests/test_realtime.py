"""Realtime agents that cannot keep up: newest fix, folded measurements, cut rounds.

The pure parts (``interval_information``, ``begin_step``'s ``extra``) are checked
against the step functions themselves; the agent's bookkeeping on a real
``AgentNode`` fed with real codec payloads; the whole on real processes at a
speed no machine keeps up with.
"""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from agent import codec
from agent.errors import ShapeError
from agent.keys import Keys, default_prefix
from agent.node import AgentNode
from agent.plan import plan_swarm
from agent.runconfig import load
from agent.step import begin_step, initial_state, interval_information, ratio_take_round
from tests.helpers import environment, flowswarm

RNG = np.random.default_rng(7)


def _fixes(count: int) -> tuple[np.ndarray, np.ndarray]:
    """A short noisy track: positions and headings of ``count + 1`` fixes."""
    steps = np.arange(count + 1)
    positions = 2.0 + 0.1 * steps * (1 + 0.3j) + 0.01 * (RNG.normal(size=count + 1)
                                                          + 1j * RNG.normal(size=count + 1))
    headings = 0.2 + 0.05 * steps
    return positions, headings


@pytest.mark.parametrize("measurement", ["exact", "paper"])
def test_interval_information_is_the_sum_of_single_steps(measurement):
    config = load("fig2", overrides=[f"estimator.measurement={measurement}"])
    params = plan_swarm(config).params
    positions, headings = _fixes(5)
    expected = np.zeros(params.layout.channels)
    state = initial_state(params, 1)
    state = begin_step(params, state, 0, positions[:1], headings[:1])
    for step in range(1, 6):
        state = begin_step(params, state, step, positions[step:step + 1],
                           headings[step:step + 1])
        expected += state.tau0[0, :params.layout.channels]
    folded = interval_information(params, positions[:-1], positions[1:], headings[:-1],
                                  headings[1:])
    np.testing.assert_allclose(folded, expected, rtol=1e-12)
    assert np.any(folded != 0)


def test_interval_information_of_nothing_is_zero_and_shapes_are_checked():
    params = plan_swarm(load("fig2")).params
    empty = np.zeros(0)
    assert not np.any(interval_information(params, empty, empty, empty, empty))
    with pytest.raises(ShapeError, match=r"expected shape \(2,\), got \(3,\)"):
        interval_information(params, np.zeros(2), np.zeros(3), np.zeros(2), np.zeros(2))


def test_begin_step_adds_extra_information_to_the_input():
    params = plan_swarm(load("fig2")).params
    positions, headings = _fixes(1)
    state = begin_step(params, initial_state(params, 1), 0, positions[:1], headings[:1])
    extra = RNG.normal(size=(1, params.layout.channels))
    plain = begin_step(params, state, 1, positions[1:], headings[1:])
    folded = begin_step(params, state, 1, positions[1:], headings[1:], extra=extra)
    np.testing.assert_array_equal(folded.tau0, plain.tau0 + extra)
    with pytest.raises(ShapeError, match="extra information"):
        begin_step(params, state, 1, positions[1:], headings[1:], extra=extra[:, :3])


def _node(*overrides: str) -> AgentNode:
    config = load("fig2", overrides=list(overrides))
    return AgentNode(config, plan_swarm(config), 0, Keys(default_prefix("test")))


def test_agent_steps_on_the_newest_fix_and_folds_the_ones_it_skipped():
    node = _node()
    positions, headings = _fixes(5)
    # out of order, and one duplicate: what a late agent may find in its inbox
    for step in (3, 1, 5, 2, 4, 4):
        node.handle(node.keys.fix(0), codec.encode(
            "fix", "world", step, t=0.1 * step, position=complex(positions[step]),
            heading=float(headings[step]), previous_position=complex(positions[step - 1]),
            previous_heading=float(headings[step - 1]),
        ), current_step=0)
    fix, skipped = node.take_fixes()
    assert fix["step"] == 5
    assert [f["step"] for f in skipped] == [1, 2, 3, 4]
    assert not node.fixes
    folded = node.skipped_information(skipped)
    expected = interval_information(node.plan.params, positions[:4], positions[1:5],
                                    headings[:4], headings[1:5])
    np.testing.assert_allclose(folded[0], expected, rtol=1e-12)
    assert node.counters["intervals_folded"] == 4
    # a fix at or before the step already taken is stale, not stepped on again
    node.handle(node.keys.fix(0), codec.encode(
        "fix", "world", 5, t=0.5, position=1j, heading=0.0, previous_position=None,
        previous_heading=None), current_step=5)
    assert not node.fixes and node.counters["rejected_stale"] == 1


def _edge(sender: int, step: int, rnd: int, total: float, weight: float, channels: int) -> bytes:
    return codec.encode("edge", sender, step, round=rnd, tau=np.full(channels, total),
                        weight=weight, centre=0j, life=1)


def test_ratio_consensus_never_takes_an_older_running_sum():
    """A neighbour that ran ahead: its newer sum is taken first, and its older message of
    a later round, arriving after, must not take mass away (a negative weight)."""
    node = _node("consensus.method=ratio")
    params = node.plan.params
    channels = params.channels
    neighbour = node.in_neighbours[0]
    slot = node.in_neighbours.index(neighbour)
    key = node.keys.edge(neighbour, 0)
    state = initial_state(params, 1, slots=len(node.in_neighbours))
    state = begin_step(params, state, 0, np.array([1 + 1j]), np.array([0.1]))
    node.handle(key, _edge(neighbour, 0, 2, total=3.0, weight=0.6, channels=channels), 0)
    state, incoming, weights = node.running_sums(0, 0, state)
    assert weights[0, slot] == pytest.approx(0.6)
    state = ratio_take_round(params, state, incoming, weights, node.out_degree)
    node.handle(key, _edge(neighbour, 0, 1, total=2.0, weight=0.4, channels=channels), 0)
    state, incoming, weights = node.running_sums(0, 1, state)
    assert weights[0, slot] == pytest.approx(0.6)  # the sum already taken, not 0.4
    assert np.all(incoming[0, slot] == 3.0)
    assert node.counters["older_sum_ignored"] == 1
    state = ratio_take_round(params, state, incoming, weights, node.out_degree)
    assert state.z[0] > 0


@pytest.mark.parametrize("restarted", [False, True])
def test_only_a_restarted_agent_gives_up_what_its_neighbours_gave(restarted):
    """Ratio consensus: an original member whose first fixes were lost takes its
    neighbours' running sums in full (that mass is its own; dropping it lost up to
    three quarters of the swarm's weight); a restarted process, which the world's
    fix marks, takes them as its baseline (what they gave its previous life died
    with it)."""
    node = _node("consensus.method=ratio")
    params = node.plan.params
    neighbour = node.in_neighbours[0]
    slot = node.in_neighbours.index(neighbour)
    positions, headings = _fixes(4)
    node.handle(node.keys.fix(0), codec.encode(
        "fix", "world", 3, t=0.3, position=complex(positions[3]), heading=float(headings[3]),
        previous_position=complex(positions[2]), previous_heading=float(headings[2]),
        restarted=restarted,
    ), current_step=-1)
    fix, _ = node.take_fixes()
    node.start(fix)
    assert node.new_life is restarted
    state = initial_state(params, 1, slots=len(node.in_neighbours))
    state = begin_step(params, state, 3, positions[3:4], headings[3:4])
    key = node.keys.edge(neighbour, 0)
    node.handle(key, _edge(neighbour, 3, 0, total=5.0, weight=0.8,
                           channels=params.channels), 3)
    state, incoming, weights = node.running_sums(3, 0, state)
    taken = weights[0, slot] - state.received_weight[0, slot]
    assert taken == pytest.approx(0.0 if restarted else 0.8)


def test_a_neighbour_without_a_fix_is_not_waited_for_that_step_only():
    node = _node()
    neighbour = node.in_neighbours[0]
    node.inbox.alive = lambda: {node.keys.alive("agent", k) for k in node.in_neighbours}
    node.heard_step = {k: 4 for k in node.in_neighbours}  # all in step at step 4
    positions, headings = _fixes(6)

    def take(step: int, no_fix: list[int]) -> None:
        node.handle(node.keys.fix(0), codec.encode(
            "fix", "world", step, t=0.1 * step, position=complex(positions[step]),
            heading=float(headings[step]), previous_position=complex(positions[step - 1]),
            previous_heading=float(headings[step - 1]), no_fix=no_fix,
        ), current_step=step - 1)
        node.take_fixes()

    take(5, [neighbour, 0])  # the list may name anyone, this agent too
    assert node.awaited(5) == set(node.in_neighbours) - {neighbour}
    for k in set(node.in_neighbours) - {neighbour}:
        node.heard_step[k] = 5  # the others sent their step-5 values
    take(6, [])  # the one without a fix at 5 counts as in step: waited for at 6
    assert node.awaited(6) == set(node.in_neighbours)


def test_a_world_that_cannot_keep_up_still_applies_commands(tmp_path):
    """Realtime at a speed no machine keeps up with (a 0.1 ms tick): the world runs
    late every step, the agents skip steps and cut rounds. The world must still hear
    the commands (it once did not: running late it never read its inbox), the agents
    must fold the skipped fixes in and count what they left out."""
    out = tmp_path / "run"
    result = subprocess.run(
        flowswarm("demo", "--rerun", "off", "--quiet", "--agents", "4", "--out", str(out),
                  "--duration", "30", "--clock", "realtime", "--speed", "1000",
                  "--set", "topology.offsets=[-1, 1]", "--set", "consensus.method=ratio"),
        env=environment(), capture_output=True, text=True, timeout=240,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    series = dict(np.load(out / "timeseries.npz"))
    network = summary["network"]
    assert network["skipped_steps"] > 0
    assert network["intervals_folded"] > 0
    assert network["rounds_cut"] > 0
    assert 0 < network["skipped_step_fraction"] < 1
    assert 1 <= network["rounds_done_per_step"] < 10
    assert "behind: the agents skipped" in result.stdout and "lower --speed" in result.stdout
    commands = series["commands"]
    # commands arrived and kept changing through the run, not only at the start
    assert np.count_nonzero(np.diff(commands[len(commands) // 2:], axis=0)) > 10
    assert np.all(np.isfinite(series["estimates"]))


def test_agents_fit_their_rounds_into_the_worlds_tick_at_any_rate(tmp_path):
    """runtime.rate = 40 (a 25 ms tick where dt = 0.1 s): with 30 % loss the rounds
    wait for missing values, so an agent that sized its rounds from dt / speed (100 ms)
    instead of the world's tick came late and skipped about 64 % of the steps."""
    out = tmp_path / "run"
    result = subprocess.run(
        flowswarm("demo", "--rerun", "off", "--quiet", "--agents", "6", "--out", str(out),
                  "--duration", "10", "--clock", "realtime", "--rate", "40", "--loss", "0.3"),
        env=environment(), capture_output=True, text=True, timeout=240,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    network = json.loads((out / "summary.json").read_text())["network"]
    assert network["missing"] > 0  # the rounds did wait
    # the old sizing: 63-65 % skipped and 2100-2650 late commands; sized right, none idle
    # and a few hundred late at most with a busy loop beside it
    assert network["skipped_step_fraction"] < 0.35
    assert network["late"] < 6 * 101


def test_fixes_are_stamped_when_they_arrive_not_when_handled():
    """The realtime deadline counts from a fix's arrival (a real Zenoh session)."""
    import time

    from agent.transport import Endpoints, Inbox, open_session

    inbox = Inbox()
    with open_session(Endpoints(listen=("tcp/127.0.0.1:0",))) as session:
        subscriber = session.declare_subscriber("flowswarm-test/fix", inbox.stamping_callback)
        before = time.monotonic()
        session.put("flowswarm-test/fix", b"payload")
        deadline = time.monotonic() + 5
        while inbox.last_arrival == 0.0 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)  # handled well after it came
        assert before <= inbox.last_arrival <= time.monotonic() - 0.15
        assert inbox.drain() == [("flowswarm-test/fix", b"payload")]
        subscriber.undeclare()


def test_an_inbox_reset_forgets_liveliness_too():
    """An agent that opens its session again resets its inbox: tokens seen by the old
    session must not stay alive (a neighbour gone meanwhile would be awaited)."""
    import time

    from agent.transport import Endpoints, Inbox, open_session

    inbox = Inbox()
    with open_session(Endpoints(listen=("tcp/127.0.0.1:0",))) as session:
        token = session.liveliness().declare_token("flowswarm-test/alive/agent/1")
        subscriber = session.liveliness().declare_subscriber(
            "flowswarm-test/alive/agent/*", inbox.liveliness_callback, history=True)
        deadline = time.monotonic() + 5
        while not inbox.alive() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert inbox.alive() == {"flowswarm-test/alive/agent/1"}
        generation = inbox.generation
        inbox.reset()
        assert inbox.alive() == set() and inbox.liveliness_changes() == []
        assert inbox.generation > generation  # callers' caches see the change
        subscriber.undeclare()
        token.undeclare()


def test_the_demo_says_when_agents_fell_behind_and_what_to_do():
    from simworld.demo import _behind

    kept_up = {"network": {"skipped_steps": 0, "rounds_cut": 0}}
    assert _behind(kept_up) == ""
    behind = {"network": {"skipped_steps": 300, "rounds_cut": 9000,
                          "skipped_step_fraction": 0.3, "rounds_done_per_step": 2.0},
              "config": {"consensus": {"method": "pi"}}}
    line = _behind(behind)
    assert "skipped 30.0 % of the steps" in line and "2.0 consensus rounds" in line
    assert "lower --speed" in line and "consensus.method=ratio" in line
    behind["config"]["consensus"]["method"] = "ratio"
    assert "consensus.method=ratio" not in _behind(behind)


def test_ratio_estimate_is_held_while_the_weight_is_tiny():
    """An agent that hears nothing back keeps 1/(D+1) of its weight each round; a new
    input over z < 0.01 would be blown up into a spike, so tau is held then."""
    from agent.step import ratio_give_round

    node = _node("consensus.method=ratio")
    params = node.plan.params
    positions, headings = _fixes(3)
    state = initial_state(params, 1, slots=len(node.in_neighbours))
    state = begin_step(params, state, 0, positions[:1], headings[:1])

    def silent_rounds(state, count):
        for _ in range(count):
            state = ratio_give_round(params, state, node.out_degree)
            # nothing new from any in-neighbour: what is taken equals what was taken
            state = ratio_take_round(params, state, state.received, state.received_weight,
                                     node.out_degree)
        return state

    state = silent_rounds(state, 2)  # D = 4: z = 1/25
    assert state.z[0] == pytest.approx(0.04)
    before = state.tau[0].copy()
    state = begin_step(params, state, 1, positions[1:2], headings[1:2])
    np.testing.assert_allclose(state.tau[0], state.y[0] / state.z[0])  # still y / z
    assert not np.allclose(state.tau[0], before)
    state = silent_rounds(state, 1)  # z = 1/125
    held = state.tau[0].copy()
    state = begin_step(params, state, 2, positions[2:3], headings[2:3])
    np.testing.assert_array_equal(state.tau[0], held)
