"""Realtime agents that cannot keep up: newest fix, folded measurements, cut rounds.

The pure parts (``interval_information``, ``begin_step``'s ``extra``) are checked
against the step functions themselves; the agent's bookkeeping on the real
:class:`agent.node.FixIntake` and :class:`agent.zenoh_exchange.ZenohExchange`
(over a real Zenoh session) fed with real codec payloads; the whole on real
processes at a speed no machine keeps up with.
"""

from __future__ import annotations

import json
import subprocess
from collections import Counter

import numpy as np
import pytest

from agent import codec
from agent.codec import EdgeMessage, FixMessage
from agent.consensus import RatioConsensus
from agent.errors import ShapeError
from agent.exchange import Received
from agent.keys import Keys, default_prefix
from agent.node import FixIntake, folded_information
from agent.peer import Peer
from agent.spec import load_spec
from agent.step import Fix, begin_step, initial_state, interval_information
from agent.transport import Endpoints, open_session
from agent.zenoh_exchange import ZenohExchange
from simworld.summary_text import behind_line
from tests.helpers import environment, flowswarm

RNG = np.random.default_rng(7)


def _fixes(count: int) -> tuple[np.ndarray, np.ndarray]:
    """A short noisy track: positions and headings of ``count + 1`` fixes."""
    steps = np.arange(count + 1)
    positions = 2.0 + 0.1 * steps * (1 + 0.3j) + 0.01 * (RNG.normal(size=count + 1)
                                                          + 1j * RNG.normal(size=count + 1))
    headings = 0.2 + 0.05 * steps
    return positions, headings


def _one(position, heading) -> Fix:
    return Fix(np.atleast_1d(position), np.atleast_1d(heading))


@pytest.mark.parametrize("measurement", ["exact", "paper"])
def test_interval_information_is_the_sum_of_single_steps(measurement):
    spec = load_spec("fig2", [f"estimator.measurement={measurement}"])
    positions, headings = _fixes(5)
    expected = np.zeros(spec.layout.channels)
    state = initial_state(spec, [0], slots=4)
    state = begin_step(spec, state, 0, _one(positions[0], headings[0]))
    for step in range(1, 6):
        state = begin_step(spec, state, step, _one(positions[step], headings[step]))
        expected += state.tau0[0]
    folded = interval_information(spec, positions[:-1], positions[1:], headings[:-1],
                                  headings[1:], float(state.variance[0]))
    np.testing.assert_allclose(folded, expected, rtol=1e-12)
    assert np.any(folded != 0)


def test_interval_information_of_nothing_is_zero_and_shapes_are_checked():
    spec = load_spec("fig2")
    empty = np.zeros(0)
    assert not np.any(interval_information(spec, empty, empty, empty, empty, 1.0))
    with pytest.raises(ShapeError, match=r"expected shape \(2,\), got \(3,\)"):
        interval_information(spec, np.zeros(2), np.zeros(3), np.zeros(2), np.zeros(2), 1.0)


def test_begin_step_adds_extra_information_to_the_input():
    spec = load_spec("fig2")
    positions, headings = _fixes(1)
    state = begin_step(spec, initial_state(spec, [0], 4), 0, _one(positions[0], headings[0]))
    extra = RNG.normal(size=(1, spec.layout.channels))
    plain = begin_step(spec, state, 1, _one(positions[1], headings[1]))
    folded = begin_step(spec, state, 1, _one(positions[1], headings[1]), extra=extra)
    np.testing.assert_array_equal(folded.tau0, plain.tau0 + extra)
    with pytest.raises(ShapeError, match="extra information"):
        begin_step(spec, state, 1, _one(positions[1], headings[1]), extra=extra[:, :3])


def _fix(step: int, positions, headings, **fields) -> FixMessage:
    return FixMessage(step, 0.1 * step, complex(positions[step]), float(headings[step]),
                      complex(positions[step - 1]), float(headings[step - 1]), **fields)


def test_agent_steps_on_the_newest_fix_and_folds_the_ones_it_skipped():
    spec = load_spec("fig2")
    counters: Counter = Counter()
    rejected: list[str] = []
    intake = FixIntake(0, spec.steps, counters)
    positions, headings = _fixes(5)
    shapes = codec.Shapes.of(spec)
    # out of order, and one duplicate: what a late agent may find in its inbox
    for step in (3, 1, 5, 2, 4, 4):
        message = codec.decode(_fix(step, positions, headings).encode(), "fix", "world", shapes)
        intake.on_fix(message, (0,), lambda reason, detail: rejected.append(reason))
    fix, skipped = intake.take()
    assert fix.step == 5
    assert [f.step for f in skipped] == [1, 2, 3, 4]
    assert not intake.pending
    state = initial_state(spec, [0], 4)
    folded = folded_information(spec, state, skipped)
    expected = interval_information(spec, positions[:4], positions[1:5], headings[:4],
                                    headings[1:5], float(state.variance[0]))
    np.testing.assert_allclose(folded[0], expected, rtol=1e-12)
    # a fix at or before the step already taken is stale, not stepped on again
    intake.on_fix(_fix(5, positions, headings), (0,),
                  lambda reason, detail: rejected.append(reason))
    assert not intake.pending and rejected == ["stale"]
    intake.on_fix(_fix(4, positions, headings), (1,),
                  lambda reason, detail: rejected.append(reason))
    assert rejected == ["stale", "not_for_me"]


def test_only_a_restarted_agent_gives_up_what_its_neighbours_gave():
    """Ratio consensus: an original member whose first fixes were lost takes its
    neighbours' running sums in full (that mass is its own); a restarted process, which
    the world's fix marks, takes them as its baseline (what they gave its previous life
    died with it)."""
    method = RatioConsensus(rounds=10)
    for new_life, expected in ((False, 0.8), (True, 0.0)):
        state = method.initial(1, 2, 3)
        state = method.begin(state, np.ones((1, 3)), np.array([True]))
        state = type(state)(**{**state.__dict__, "new_life": np.array([new_life])})
        state, _ = method.send(state, 0, np.array([2.0]))
        first = np.array([[True, False]])
        received = Received(
            values={"sigma": np.array([[[5.0] * 3, [0.0] * 3]]),
                    "omega": np.array([[0.8, 0.0]])},
            arrived=first, first=first, restarted=np.zeros((1, 2), bool),
            in_degree=np.array([2.0]), out_degree=np.array([2.0]))
        after = method.take(state, 0, received)
        assert after.z[0] - state.z[0] / 3 == pytest.approx(expected)


@pytest.fixture
def session():
    with open_session(Endpoints(listen=("tcp/127.0.0.1:0",))) as opened:
        yield opened


def _exchange(session, spec, agent: int = 0) -> ZenohExchange:
    keys = Keys(default_prefix("test-exchange"))
    peer = Peer(keys, codec.Shapes.of(spec), f"agent {agent}", __import__("logging")
                .getLogger("test"))
    publishers = {dst: session.declare_publisher(keys.edge(agent, dst))
                  for dst in spec.graph.out_neighbours[agent]}
    return ZenohExchange(spec, agent, peer, publishers, life=1)


@pytest.mark.processes
def test_a_neighbour_without_a_fix_is_not_waited_for_that_step_only(session):
    spec = load_spec("fig2")
    exchange = _exchange(session, spec)
    neighbours = set(exchange.in_neighbours)
    neighbour = min(neighbours)
    exchange.live_neighbours = lambda: neighbours
    exchange.heard_step = {k: 4 for k in neighbours}
    exchange.step = 4  # the agent ran step 4
    exchange.begin(5, frozenset({neighbour, 0}), 0.0)  # the list may name this agent too
    assert exchange.awaited(5, 0) == neighbours - {neighbour}
    for k in neighbours - {neighbour}:
        exchange.heard_step[k] = 5  # the others sent their step-5 values
    exchange.begin(6, frozenset(), 0.0)  # the one without a fix at 5 counts as in step
    assert exchange.awaited(6, 0) == neighbours


@pytest.mark.processes
def test_an_agent_that_sat_steps_out_still_waits_for_a_neighbour_that_did_too(session):
    """Both this agent's and a neighbour's fixes of step 5 were lost: this agent never
    saw step 5's no_fix list, so the neighbour, last heard at step 4, is still in step
    at step 6 (judged against the last step this agent ran)."""
    spec = load_spec("fig2")
    exchange = _exchange(session, spec)
    neighbours = set(exchange.in_neighbours)
    exchange.live_neighbours = lambda: neighbours
    exchange.heard_step = {k: 4 for k in neighbours}
    exchange.step = 4
    exchange.begin(6, frozenset(), 0.0)
    assert exchange.awaited(6, 0) == neighbours


@pytest.mark.processes
def test_messages_dropped_on_purpose_are_not_awaited_and_keep_the_sender_in_step(session):
    """Lockstep, 50 % loss: the receiver evaluates the sender's decision, waits only for
    what was sent, and a neighbour whose messages were all cut (a partition) is not
    mistaken for one that fell behind."""
    spec = load_spec("fig2", ["faults.loss=0.5"])
    exchange = _exchange(session, spec)
    neighbours = set(exchange.in_neighbours)
    exchange.live_neighbours = lambda: neighbours
    exchange.step = 2
    exchange.heard_step = {k: 2 for k in neighbours}
    exchange.begin(3, frozenset(), 0.0)
    on_time = exchange.receive_links.decide(3, 0, count=False).on_time
    expected = {src for src in neighbours if on_time[exchange.slot[src]]}
    assert exchange.awaited(3, 0) == expected
    assert all(exchange.heard_step[src] == 3 for src in neighbours - expected)


@pytest.mark.processes
def test_a_new_life_resets_what_was_known_of_a_neighbour_once_its_token_says_so(session):
    spec = load_spec("fig2", ["consensus.method=ratio"])
    exchange = _exchange(session, spec)
    src = exchange.in_neighbours[0]
    values = {"sigma": np.ones(spec.channels), "omega": 1.0}
    tokens = {src: {7}}
    exchange.token_lives = lambda: tokens  # the liveliness view: life 7 holds the token
    exchange.on_edge(EdgeMessage(src, 0, 0, 7, 0j, values), (src, 0))
    exchange.on_edge(EdgeMessage(src, 0, 1, 8, 0j, values), (src, 0))  # no token: refused
    assert exchange.counters["rejected_life"] == 1
    assert exchange.counters["neighbour_restarted"] == 0
    tokens[src] = {8}  # the process restarted: its new token came first
    exchange.on_edge(EdgeMessage(src, 0, 1, 8, 0j, values), (src, 0))
    assert exchange.counters["neighbour_restarted"] == 1
    assert (0, 0) not in exchange.buffer or src not in exchange.buffer[(0, 0)]


@pytest.mark.processes
@pytest.mark.slow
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
    # how late the commands were, and that the agents predicted over it
    age = network["command_age_steps"]
    assert 0 <= age["median"] <= age["p90"] <= age["max"] and age["max"] >= 1
    assert network["steps_predicted"] > 0
    assert "behind: the agents skipped" in result.stdout and "lower --speed" in result.stdout
    commands = series["commands"]
    # commands arrived and kept changing through the run, not only at the start
    assert np.count_nonzero(np.diff(commands[len(commands) // 2:], axis=0)) > 10
    assert np.all(np.isfinite(series["estimates"]))


@pytest.mark.processes
@pytest.mark.slow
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


@pytest.mark.processes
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


@pytest.mark.processes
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
    kept_up = {"network": {"skipped_steps": 0, "rounds_cut": 0}}
    assert behind_line(kept_up) == ""
    behind = {"network": {"skipped_steps": 300, "rounds_cut": 9000,
                          "skipped_step_fraction": 0.3, "rounds_done_per_step": 2.0,
                          "estimate_held": 12},
              "consensus": "pi", "consensus_rounds": 10}
    line = behind_line(behind)
    assert "skipped 30.0 % of the steps" in line and "2.0 of 10 consensus rounds" in line
    assert "lower --speed" in line and "consensus.method=finite_time" in line
    assert "12 agent-steps kept their previous estimate" in line
    assert "commands reached the world" not in line
    behind["network"]["command_age_steps"] = {"median": 2, "p90": 5, "max": 20}
    assert "a median 2 and at most 20 steps after the fix" in behind_line(behind)
    behind["consensus"] = "finite_time"
    assert "consensus.method=finite_time" not in behind_line(behind)
