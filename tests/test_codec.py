"""Wire codec and key layout: round trips, and every malformed input refused by reason."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from agent import codec
from agent.errors import ConfigError
from agent.keys import Keys, default_prefix

SHAPES = codec.Shapes(channels=7, basis=3, agents=4, filter_channels=5)
RNG = np.random.default_rng(0)


def _messages() -> dict[str, tuple[bytes, str | int]]:
    return {
        "fix": (codec.encode("fix", "world", 4, t=0.4, position=1.5 + 2.5j, heading=0.3),
                "world"),
        "cmd": (codec.encode("cmd", 2, 4, u=-0.7), 2),
        "edge": (codec.encode("edge", 1, 4, round=3, tau=RNG.normal(size=7),
                              eta=RNG.normal(size=7), centre=5 + 5j), 1),
        "state": (codec.encode("state", 3, 4, estimate=RNG.normal(size=3) + 1j,
                               centre=4 + 4j, tau=RNG.normal(size=5),
                               counters={"sent": 3, "late": 1}, final=True), 3),
        "truth": (codec.encode("truth", "world", 4, t=0.4,
                               positions=RNG.normal(size=4) + 1j * RNG.normal(size=4),
                               headings=RNG.normal(size=4), centres=np.ones(4) * (5 + 5j)),
                  "world"),
        "control": (codec.encode("control", "world", 4, command="stop", reason="done"),
                    "world"),
    }


@pytest.mark.parametrize("kind", codec.KINDS)
def test_round_trip_of_every_kind(kind):
    payload, sender = _messages()[kind]
    allowed = frozenset({1}) if kind == "edge" else None
    message = codec.decode(payload, kind, sender, SHAPES, allowed_senders=allowed)
    assert message["kind"] == kind and message["from"] == sender and message["step"] == 4


def test_round_trip_preserves_values_exactly():
    tau = RNG.normal(size=7)
    payload = codec.encode("edge", 1, 9, round=2, tau=tau, eta=-tau, centre=0.1 + 0.2j)
    message = codec.decode(payload, "edge", 1, SHAPES)
    assert np.array_equal(message["tau"], tau) and np.array_equal(message["eta"], -tau)
    assert message["centre"] == 0.1 + 0.2j and message["round"] == 2
    estimate = RNG.normal(size=3) + 1j * RNG.normal(size=3)
    state = codec.decode(
        codec.encode("state", 0, 1, estimate=estimate, centre=0j, tau=None, counters={}),
        "state", 0, SHAPES,
    )
    assert np.array_equal(state["estimate"], estimate) and state["tau"] is None


def test_a_fix_says_whether_its_agent_restarted():
    fix = codec.encode("fix", "world", 4, t=0.4, position=1j, heading=0.3)
    assert codec.decode(fix, "fix", "world", SHAPES)["restarted"] is False  # optional
    again = codec.encode("fix", "world", 4, t=0.4, position=1j, heading=0.3, restarted=True)
    assert codec.decode(again, "fix", "world", SHAPES)["restarted"] is True
    for bad in (1, "yes", None):
        payload = msgpack.packb({"v": 1, "kind": "fix", "from": "world", "step": 4, "t": 0.4,
                                 "position": [0.0, 1.0], "heading": 0.3, "restarted": bad})
        with pytest.raises(codec.WireError) as error:
            codec.decode(payload, "fix", "world", SHAPES)
        assert error.value.reason == "field"


def test_a_fix_names_the_agents_without_a_fix_this_step():
    fix = codec.encode("fix", "world", 4, t=0.4, position=1j, heading=0.3)
    assert codec.decode(fix, "fix", "world", SHAPES)["no_fix"] == frozenset()  # optional
    some = codec.encode("fix", "world", 4, t=0.4, position=1j, heading=0.3, no_fix=[0, 3])
    assert codec.decode(some, "fix", "world", SHAPES)["no_fix"] == {0, 3}
    for bad in (3, [SHAPES.agents], [-1], [True], [0.0], list(range(SHAPES.agents)) + [0]):
        payload = msgpack.packb({"v": 1, "kind": "fix", "from": "world", "step": 4, "t": 0.4,
                                 "position": [0.0, 1.0], "heading": 0.3, "no_fix": bad})
        with pytest.raises(codec.WireError) as error:
            codec.decode(payload, "fix", "world", SHAPES)
        assert error.value.reason == "field", bad


def _raw(**fields) -> bytes:
    base = {"v": 1, "kind": "edge", "from": 1, "step": 4, "round": 0,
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
    "wrong version": (_raw(v=2), "version"),
    "missing version": (_raw(v=...), "version"),
    "wrong kind": (_raw(kind="cmd"), "kind"),
    "impersonation": (_raw(**{"from": 2}), "sender"),
    "bool sender": (_raw(**{"from": True}), "sender"),
    "negative step": (_raw(step=-1), "field"),
    "float step": (_raw(step=1.5), "field"),
    "huge round": (_raw(round=10**6), "field"),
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
    "array not a map": (_raw(tau=[0.0] * 7), "field"),
    "oversize": (b"\x00" * (codec.MAX_BYTES + 1), "oversize"),
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_hostile_input_is_rejected_with_its_reason(case):
    payload, reason = HOSTILE[case]
    with pytest.raises(codec.WireError) as error:
        codec.decode(payload, "edge", 1, SHAPES, allowed_senders=frozenset({1}))
    assert error.value.reason == reason
    assert reason in codec.REASONS


def test_sender_that_is_not_an_in_neighbour_is_rejected():
    payload = codec.encode("edge", 3, 1, round=0, tau=np.zeros(7), eta=np.zeros(7), centre=0j)
    with pytest.raises(codec.WireError) as error:
        codec.decode(payload, "edge", 3, SHAPES, allowed_senders=frozenset({1, 2}))
    assert error.value.reason == "not_neighbour"


def test_random_bytes_never_escape_as_anything_but_wire_error():
    rng = np.random.default_rng(7)
    good = _messages()["edge"][0]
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
        assert np.all(np.isfinite(message["tau"])) and np.all(np.isfinite(message["eta"]))


def test_keys_layout_and_parsing():
    keys = Keys(default_prefix("r1"))
    assert keys.fix(3) == "flowswarm/r1/world/fix/3"
    assert keys.command(3) == "flowswarm/r1/agent/3/cmd"
    assert keys.edge(2, 5) == "flowswarm/r1/edge/2/5"
    assert keys.state(1) == "flowswarm/r1/agent/1/state"
    assert keys.truth == "flowswarm/r1/world/truth"
    assert keys.alive("agent", 4) == "flowswarm/r1/alive/agent/4"
    assert keys.parse(keys.edge(2, 5)) == ("edge", (2, 5))
    assert keys.parse(keys.command(7)) == ("cmd", (7,))
    assert keys.parse(keys.fix(0)) == ("fix", (0,))
    assert keys.parse("flowswarm/r1/edge/x/5") is None
    assert keys.parse("flowswarm/r2/edge/1/5") is None
    assert keys.parse("flowswarm/r1/edge/1/5/extra") is None


@pytest.mark.parametrize("run_id", ["", "a/b", "x*", "a" * 65, "sp ace"])
def test_bad_run_ids_are_refused(run_id):
    with pytest.raises(ConfigError):
        default_prefix(run_id)
