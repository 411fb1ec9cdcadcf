"""Wire codec (protocol v3) and key layout: round trips of every typed message, and every
malformed input refused by reason."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from agent import codec
from agent.codec import (
    CommandMessage,
    ControlMessage,
    EdgeMessage,
    FixMessage,
    RunMessage,
    SnapshotMessage,
    StateMessage,
    TruthMessage,
)
from agent.errors import ConfigError
from agent.keys import Keys, default_prefix
from agent.spec import load_spec, spec_from_dict

SHAPES = codec.Shapes(channels=7, basis=3, agents=4, filter_channels=5)
RNG = np.random.default_rng(0)


def _messages() -> dict[str, tuple[object, str | int]]:
    return {
        "fix": (FixMessage(step=4, t=0.4, position=1.5 + 2.5j, heading=0.3,
                           previous_position=1.4 + 2.4j, previous_heading=0.2,
                           no_fix=frozenset({1, 3}), flow=0.1 - 0.2j), "world"),
        "cmd": (CommandMessage(2, 4, -0.7), 2),
        "edge": (EdgeMessage(1, 4, 3, 0xDEADBEEF, 5 + 5j,
                             {"tau": RNG.normal(size=7), "eta": RNG.normal(size=7)}), 1),
        "state": (StateMessage(3, 4, RNG.normal(size=3) + 1j, 4 + 4j, RNG.normal(size=5),
                               {"sent": 3, "late": 1}, final=True), 3),
        "truth": (TruthMessage(4, 0.4, RNG.normal(size=4) + 1j * RNG.normal(size=4),
                               RNG.normal(size=4), np.ones(4) * (5 + 5j),
                               RNG.normal(size=3) + 1j, RNG.normal(size=5)), "world"),
        "control": (ControlMessage(4, "stop", "done"), "world"),
        "run": (RunMessage("0.1.0", load_spec("fig2").shared_dict(), 4), "world"),
        "snapshot": (SnapshotMessage(2, 4, _information(), RNG.normal(size=3) + 1j), 2),
    }


def _information() -> np.ndarray:
    factor = RNG.normal(size=(3, 3))
    return factor @ factor.T + 3 * np.eye(3)


def same(a, b) -> bool:
    """Dataclass messages equal field by field, arrays bit for bit."""
    if type(a) is not type(b):
        return False
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, dict) and isinstance(y, dict):
            if x.keys() != y.keys() or not all(same_value(x[k], y[k]) for k in x):
                return False
        elif not same_value(x, y):
            return False
    return True


def same_value(x, y) -> bool:
    if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
        return isinstance(x, np.ndarray) and isinstance(y, np.ndarray) and x.dtype == y.dtype \
            and np.array_equal(x, y)
    return x == y


def test_every_kind_has_a_message_class() -> None:
    assert set(codec.MESSAGES) == set(codec.KINDS)
    assert codec.VERSION == 3
    assert set(_messages()) == set(codec.KINDS)


@pytest.mark.parametrize("kind", codec.KINDS)
def test_round_trip_of_every_kind(kind):
    message, sender = _messages()[kind]
    payload = message.encode()
    assert isinstance(payload, bytes)
    raw = msgpack.unpackb(payload)
    assert raw["v"] == codec.VERSION and raw["kind"] == kind
    assert raw["from"] == sender and raw["step"] == 4
    allowed = frozenset({1}) if kind == "edge" else None
    shapes = None if kind == "run" else SHAPES
    decoded = codec.decode(payload, kind, sender, shapes, allowed_senders=allowed)
    assert type(decoded) is type(message) and decoded.kind == kind
    assert same(decoded, message), (decoded, message)


def test_a_snapshot_carries_the_pi_tau_when_it_has_one():
    message = SnapshotMessage(2, 4, _information(), RNG.normal(size=3) + 1j, RNG.normal(size=7))
    decoded = codec.decode(message.encode(), "snapshot", 2, SHAPES)
    assert same(decoded, message)
    assert codec.decode(SnapshotMessage(2, 4, _information(), np.zeros(3, complex)).encode(),
                        "snapshot", 2, SHAPES).tau is None


def test_round_trip_preserves_values_exactly():
    tau = RNG.normal(size=7)
    payload = EdgeMessage(1, 9, 2, 5, 0.1 + 0.2j, {"tau": tau, "eta": -tau}).encode()
    message = codec.decode(payload, "edge", 1, SHAPES)
    assert np.array_equal(message.values["tau"], tau)
    assert np.array_equal(message.values["eta"], -tau)
    assert message.centre == 0.1 + 0.2j and message.round == 2 and message.life == 5
    estimate = RNG.normal(size=3) + 1j * RNG.normal(size=3)
    state = codec.decode(StateMessage(0, 1, estimate, 0j, None).encode(), "state", 0, SHAPES)
    assert np.array_equal(state.estimate, estimate) and state.average is None
    assert state.counters == {} and state.final is False
    truth = codec.decode(TruthMessage(1, 0.1, np.zeros(4, complex), np.zeros(4),
                                      np.zeros(4, complex)).encode(), "truth", "world", SHAPES)
    assert truth.centralized is None and truth.input_sum is None


def test_the_edge_fields_are_the_consensus_methods():
    for method, fields in (("pi", {"tau": True, "eta": True}),
                           ("ratio", {"sigma": True, "omega": False}),
                           ("finite_time", {"x": True})):
        spec = load_spec("fig2", [f"consensus.method={method}"])
        shapes = codec.Shapes.of(spec)
        assert dict(shapes.fields) == fields
        assert (shapes.channels, shapes.basis, shapes.agents, shapes.filter_channels) == (
            75, 10, 12, 75)
        values = {name: (RNG.normal(size=75) if vector else 0.25)
                  for name, vector in fields.items()}
        payload = EdgeMessage(1, 0, 0, 1, 0j, values).encode()
        decoded = codec.decode(payload, "edge", 1, shapes)
        assert decoded.values.keys() == values.keys()
        assert all(np.array_equal(decoded.values[k], values[k]) for k in values)
        for name, vector in fields.items():
            assert isinstance(decoded.values[name], np.ndarray if vector else float)
        # a message of another method's fields is refused
        other = EdgeMessage(1, 0, 0, 1, 0j, {"y": np.zeros(75)}).encode()
        with pytest.raises(codec.WireError) as error:
            codec.decode(other, "edge", 1, shapes)
        assert error.value.reason == "field"
    consensus_law = codec.Shapes.of(load_spec("fig2", ["formation.law=consensus"]))
    assert consensus_law.channels == 77 and consensus_law.filter_channels == 75


def test_the_run_message_carries_a_whole_description():
    spec = load_spec("fig2", ["consensus.method=finite_time", "world.sigma=0.02",
                              "faults.fixes={loss=0.1}"], seed=3)
    decoded = codec.decode(RunMessage("0.1.0", spec.shared_dict()).encode(), "run", "world",
                           None)
    assert decoded.flowswarm == "0.1.0"
    assert spec_from_dict(decoded.run).shared_dict() == spec.shared_dict()
    bad = msgpack.packb({"v": codec.VERSION, "kind": "run", "from": "world", "step": 0,
                         "run": [1]})
    with pytest.raises(codec.WireError) as error:
        codec.decode(bad, "run", "world", None)
    assert error.value.reason == "field"


def _fix(**fields) -> bytes:
    base = {"v": codec.VERSION, "kind": "fix", "from": "world", "step": 4, "t": 0.4,
            "position": [0.0, 1.0], "heading": 0.3}
    base.update(fields)
    return msgpack.packb({k: v for k, v in base.items() if v is not ...}, use_bin_type=True)


def test_a_fix_says_whether_its_agent_restarted():
    fix = FixMessage(4, 0.4, 1j, 0.3).encode()
    assert codec.decode(fix, "fix", "world", SHAPES).restarted is False  # optional
    again = FixMessage(4, 0.4, 1j, 0.3, restarted=True).encode()
    assert codec.decode(again, "fix", "world", SHAPES).restarted is True
    for bad in (1, "yes", None):
        with pytest.raises(codec.WireError) as error:
            codec.decode(_fix(restarted=bad), "fix", "world", SHAPES)
        assert error.value.reason == "field"


def test_a_fix_names_the_agents_without_a_fix_this_step():
    fix = FixMessage(4, 0.4, 1j, 0.3).encode()
    assert codec.decode(fix, "fix", "world", SHAPES).no_fix == frozenset()  # optional
    some = FixMessage(4, 0.4, 1j, 0.3, no_fix=frozenset({0, 3})).encode()
    assert codec.decode(some, "fix", "world", SHAPES).no_fix == {0, 3}
    for bad in (3, [SHAPES.agents], [-1], [True], [0.0], list(range(SHAPES.agents)) + [0]):
        with pytest.raises(codec.WireError) as error:
            codec.decode(_fix(no_fix=bad), "fix", "world", SHAPES)
        assert error.value.reason == "field", bad


def test_a_fix_carries_the_fix_before_and_the_flow_sensor():
    decoded = codec.decode(_messages()["fix"][0].encode(), "fix", "world", SHAPES)
    assert decoded.previous_position == 1.4 + 2.4j and decoded.previous_heading == 0.2
    assert decoded.flow == 0.1 - 0.2j
    plain = codec.decode(_fix(), "fix", "world", SHAPES)
    assert plain.previous_position is None and plain.previous_heading is None
    assert plain.flow is None
    # a fix before without its heading is not a fix
    with pytest.raises(codec.WireError) as error:
        codec.decode(_fix(previous_position=[0.0, 0.5]), "fix", "world", SHAPES)
    assert error.value.reason == "field"
    with pytest.raises(codec.WireError) as error:
        codec.decode(_fix(flow=[float("inf"), 0.0]), "fix", "world", SHAPES)
    assert error.value.reason == "nonfinite"


def _raw(**fields) -> bytes:
    base = {"v": codec.VERSION, "kind": "edge", "from": 1, "step": 4, "round": 0, "life": 1,
            "tau": codec.pack_array(np.zeros(7)), "eta": codec.pack_array(np.zeros(7)),
            "centre": [1.0, 2.0]}
    base.update(fields)
    return msgpack.packb({k: v for k, v in base.items() if v is not ...}, use_bin_type=True)


def _array(values, dtype="<f8", shape=None) -> dict:
    data = np.asarray(values, dtype=np.dtype(dtype)).tobytes()
    return {"dtype": dtype, "shape": list(shape or np.shape(values)), "data": data}


HOSTILE = {
    "garbage": (b"\xc1\xc1\xc1 not msgpack", "msgpack"),
    "truncated": (_raw()[:-5], "msgpack"),
    "not a map": (msgpack.packb([1, 2, 3]), "msgpack"),
    "version 1": (_raw(v=1), "version"),
    "version 4": (_raw(v=4), "version"),
    "missing version": (_raw(v=...), "version"),
    "wrong kind": (_raw(kind="cmd"), "kind"),
    "impersonation": (_raw(**{"from": 2}), "sender"),
    "bool sender": (_raw(**{"from": True}), "sender"),
    "negative step": (_raw(step=-1), "field"),
    "float step": (_raw(step=1.5), "field"),
    "huge round": (_raw(round=10**6), "field"),
    "missing life": (_raw(life=...), "field"),
    "negative life": (_raw(life=-1), "field"),
    "missing field": (_raw(eta=...), "field"),
    "wrong shape": (_raw(tau=_array(np.zeros(6))), "shape"),
    "2d shape": (_raw(tau=_array(np.zeros((7, 1)))), "shape"),
    "lying shape": (_raw(tau={"dtype": "<f8", "shape": [7], "data": b"\x00" * 8}), "shape"),
    "wrong dtype": (_raw(tau=_array(np.zeros(7), dtype="<f4")), "dtype"),
    "big endian": (_raw(tau=_array(np.zeros(7), dtype=">f8")), "dtype"),
    "nan": (_raw(tau=_array(np.r_[np.zeros(6), np.nan])), "nonfinite"),
    "inf": (_raw(eta=_array(np.r_[np.inf, np.zeros(6)])), "nonfinite"),
    "huge value": (_raw(tau=_array(np.r_[1e300, np.zeros(6)])), "nonfinite"),
    "nan centre": (_raw(centre=[float("nan"), 0.0]), "nonfinite"),
    "centre not a pair": (_raw(centre=[1.0]), "field"),
    "bool in centre": (_raw(centre=[True, 0.0]), "field"),
    "array not a map": (_raw(tau=[0.0] * 7), "field"),
    "array with extra keys": (_raw(tau={**_array(np.zeros(7)), "x": 1}), "field"),
    "oversize": (b"\x00" * (codec.MAX_BYTES + 1), "oversize"),
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_hostile_input_is_rejected_with_its_reason(case):
    payload, reason = HOSTILE[case]
    with pytest.raises(codec.WireError) as error:
        codec.decode(payload, "edge", 1, SHAPES, allowed_senders=frozenset({1}))
    assert error.value.reason == reason
    assert reason in codec.REASONS


def test_a_peer_on_another_version_is_told_both_versions():
    with pytest.raises(codec.WireError, match="version 1.*speaks 3"):
        codec.decode(_raw(v=1), "edge", 1, SHAPES)


@pytest.mark.parametrize(
    ("kind", "sender", "fields", "reason"),
    [
        ("cmd", 2, {"u": float("nan")}, "nonfinite"),
        ("cmd", 2, {"u": "left"}, "field"),
        ("control", "world", {"command": "explode"}, "field"),
        ("state", 3, {"estimate": _array(np.zeros(3)), "centre": [0.0, 0.0]}, "dtype"),
        ("state", 3, {"estimate": _array(np.zeros(3, complex), "<c16"), "centre": [0.0, 0.0],
                      "counters": {"sent": -1}}, "field"),
        ("truth", "world", {"t": 0.1, "positions": _array(np.zeros(3, complex), "<c16"),
                            "headings": _array(np.zeros(4)),
                            "centres": _array(np.zeros(4, complex), "<c16")}, "shape"),
        ("fix", "world", {"t": 0.1, "position": [2e6, 0.0], "heading": 0.0}, "nonfinite"),
        # a snapshot a rejoining agent would adopt: a filter's information, or nothing
        ("snapshot", 2, {"information": _array(np.ones((3, 3)) + np.triu(np.ones((3, 3)))),
                         "vector": _array(np.zeros(3, complex), "<c16")}, "field"),  # asymmetric
        ("snapshot", 2, {"information": _array(-np.eye(3)),
                         "vector": _array(np.zeros(3, complex), "<c16")},
         "field"),  # no information on a diagonal
        ("snapshot", 2, {"information": _array(np.eye(4)),
                         "vector": _array(np.zeros(3, complex), "<c16")}, "shape"),
        ("snapshot", 2, {"information": _array(np.full((3, 3), np.inf)),
                         "vector": _array(np.zeros(3, complex), "<c16")}, "nonfinite"),
        ("snapshot", 2, {"information": _array(np.eye(3)), "vector": _array(np.zeros(3))},
         "dtype"),  # a real vector would drop the flow's second component
        ("snapshot", 2, {"information": _array(np.eye(3))}, "field"),
        ("snapshot", 2, {"information": _array(np.eye(3)),
                         "vector": _array(np.zeros(3, complex), "<c16"),
                         "tau": _array(np.zeros(5))}, "shape"),  # tau is one per channel
        ("snapshot", 2, {"information": _array(np.eye(3)),
                         "vector": _array(np.zeros(3, complex), "<c16"),
                         "tau": _array(np.full(7, np.nan))}, "nonfinite"),
    ],
)
def test_other_kinds_refuse_bad_fields(kind, sender, fields, reason):
    payload = msgpack.packb({"v": codec.VERSION, "kind": kind, "from": sender, "step": 1,
                             **fields},
                            use_bin_type=True)
    with pytest.raises(codec.WireError) as error:
        codec.decode(payload, kind, sender, SHAPES)
    assert error.value.reason == reason


def test_sender_that_is_not_an_in_neighbour_is_rejected():
    payload = EdgeMessage(3, 1, 0, 1, 0j, {"tau": np.zeros(7), "eta": np.zeros(7)}).encode()
    with pytest.raises(codec.WireError) as error:
        codec.decode(payload, "edge", 3, SHAPES, allowed_senders=frozenset({1, 2}))
    assert error.value.reason == "not_neighbour"
    # a command on another agent's key
    with pytest.raises(codec.WireError) as error:
        codec.decode(CommandMessage(2, 1, 0.1).encode(), "cmd", 3, SHAPES)
    assert error.value.reason == "sender"


def test_random_bytes_never_escape_as_anything_but_wire_error():
    rng = np.random.default_rng(7)
    good = _messages()["edge"][0].encode()
    for trial in range(500):
        if trial % 2:
            payload = rng.bytes(int(rng.integers(0, 200)))
        else:  # flip bytes of a valid message
            mutable = bytearray(good)
            for position in rng.integers(0, len(mutable), size=3):
                mutable[position] = int(rng.integers(0, 256))
            payload = bytes(mutable)
        try:
            message = codec.decode(payload, "edge", 1, SHAPES)
        except codec.WireError:
            continue
        assert np.all(np.isfinite(message.values["tau"]))
        assert np.all(np.isfinite(message.values["eta"]))


# ------------------------------------------------------------------ keys


def test_keys_layout_and_parsing():
    keys = Keys(default_prefix("r1"))
    assert keys.fix(3) == "flowswarm/r1/world/fix/3"
    assert keys.command(3) == "flowswarm/r1/agent/3/cmd"
    assert keys.edge(2, 5) == "flowswarm/r1/edge/2/5"
    assert keys.state(1) == "flowswarm/r1/agent/1/state"
    assert keys.truth == "flowswarm/r1/world/truth"
    assert keys.control == "flowswarm/r1/world/control"
    assert keys.run == "flowswarm/r1/world/run"
    assert keys.alive("agent", 4, 0x2A) == "flowswarm/r1/alive/agent/4/0000002a"
    assert keys.alive("world", "w", 0xDEADBEEF) == "flowswarm/r1/alive/world/w/deadbeef"
    assert keys.parse(keys.edge(2, 5)) == ("edge", (2, 5))
    assert keys.parse(keys.command(7)) == ("cmd", (7,))
    assert keys.parse(keys.state(7)) == ("state", (7,))
    assert keys.snapshot(7) == "flowswarm/r1/agent/7/snapshot"
    assert keys.parse(keys.snapshot(7)) == ("snapshot", (7,))
    assert keys.parse(keys.fix(0)) == ("fix", (0,))
    assert keys.parse(keys.truth) == ("truth", ())
    assert keys.parse(keys.control) == ("control", ())
    assert keys.parse(keys.run) == ("run", ())
    assert keys.parse(keys.alive("agent", 4, 0x2A)) == ("alive", (4, 0x2A))
    assert keys.parse("flowswarm/r1/edge/x/5") is None
    assert keys.parse("flowswarm/r2/edge/1/5") is None
    assert keys.parse("flowswarm/r1/edge/1/5/extra") is None
    assert keys.parse("flowswarm/r1/alive/agent/4") is None  # a token without its life
    assert keys.parse("flowswarm/r1/alive/agent/4/2a") is None  # life is 8 hex digits
    assert keys.parse("flowswarm/r1/alive/agent/4/zzzzzzzz") is None


def test_subscriber_patterns():
    keys = Keys(default_prefix("r1"))
    assert keys.all == "flowswarm/r1/**"
    assert keys.all_commands == "flowswarm/r1/agent/*/cmd"
    assert keys.all_states == "flowswarm/r1/agent/*/state"
    assert keys.edges_to(3) == "flowswarm/r1/edge/*/3"
    assert keys.alive_role("agent") == "flowswarm/r1/alive/agent/*/*"
    assert keys.alive_index_pattern("agent", 2) == "flowswarm/r1/alive/agent/2/*"


def test_liveliness_tokens_tell_lives_apart():
    keys = Keys(default_prefix("r1"))
    tokens = [keys.alive("agent", 1, 7), keys.alive("agent", 1, 9), keys.alive("agent", 2, 7),
              keys.edge(1, 2), "flowswarm/other/alive/agent/3/00000001"]
    assert keys.alive_lives(tokens) == {1: {7, 9}, 2: {7}}
    assert keys.alive_indices(tokens) == {1, 2}
    assert keys.alive_index(tokens[0]) == 1
    assert keys.alive_index(keys.edge(1, 2)) is None


@pytest.mark.parametrize("run_id", ["", "a/b", "x*", "a" * 65, "sp ace"])
def test_bad_run_ids_are_refused(run_id):
    with pytest.raises(ConfigError):
        default_prefix(run_id)


@pytest.mark.parametrize("prefix", ["a//b", "a/*", "a/**", "/a", "a/", "a b"])
def test_bad_prefixes_are_refused(prefix):
    with pytest.raises(ConfigError, match="prefix"):
        Keys(prefix)


def test_commands_name_what_was_measured_and_fixes_carry_the_membership():
    command = CommandMessage(2, 40, 0.1, measured=0b101, earlier=(3, 7))
    back = codec.decode(command.encode(), "cmd", 2, SHAPES)
    assert back.measured == 0b101 and back.earlier == (3, 7)
    from simworld.acknowledged import acknowledged_steps

    assert acknowledged_steps(40, back.measured, back.earlier) == [40, 38, 3, 7]
    fix = FixMessage(9, 0.9, 1j, 0.3, commanded=8, gone=frozenset({1}), epoch=6)
    parsed = codec.decode(fix.encode(), "fix", "world", SHAPES)
    assert (parsed.commanded, parsed.gone, parsed.epoch) == (8, frozenset({1}), 6)
    plain = codec.decode(FixMessage(9, 0.9, 1j, 0.3).encode(), "fix", "world", SHAPES)
    assert (parsed.commanded, plain.gone, plain.epoch) == (8, frozenset(), 0)
    for fields in ({"u": 0.1, "measured": 2**40}, {"u": 0.1, "earlier": list(range(65))},
                   {"u": 0.1, "earlier": [-1]}, {"u": 0.1, "earlier": "all"}):
        payload = msgpack.packb({"v": codec.VERSION, "kind": "cmd", "from": 2, "step": 1,
                                 **fields}, use_bin_type=True)
        with pytest.raises(codec.WireError) as error:
            codec.decode(payload, "cmd", 2, SHAPES)
        assert error.value.reason == "field", fields
    with pytest.raises(codec.WireError):
        codec.decode(_fix(gone=[SHAPES.agents]), "fix", "world", SHAPES)
