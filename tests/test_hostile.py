"""A hostile peer inside the swarm: garbage, impersonation, NaN, huge values, replays and a
flood. No process crashes or hangs, nothing non-finite reaches an estimate, and every
rejection is counted by reason."""

from __future__ import annotations

import json
import subprocess
import threading
import time

import msgpack
import numpy as np
import pytest

from agent.codec import CommandMessage, EdgeMessage, FixMessage, _pack
from agent.keys import Keys
from agent.spec import load_spec
from agent.transport import Endpoints, open_session
from tests.helpers import environment, finish_alongside, flowswarm, free_port

pytestmark = [pytest.mark.processes, pytest.mark.slow]


def _edge(sender: int, step: int, tau: np.ndarray, eta: np.ndarray) -> bytes:
    return EdgeMessage(sender, step, 0, 1, 0j, {"tau": tau, "eta": eta}).encode()


def _attacks(keys: Keys, channels: int) -> list[tuple[str, bytes]]:
    zeros = np.zeros(channels)
    nan = zeros.copy()
    nan[3] = np.nan
    return [
        (keys.edge(0, 1), b"\x00garbage\xff"),                                  # msgpack
        (keys.edge(0, 1), msgpack.packb({"v": 99, "kind": "edge"})),             # version
        (keys.edge(0, 1), _edge(2, 5, zeros, zeros)),                            # sender
        (keys.edge(3, 1), _edge(3, 5, zeros, zeros)),                            # not_neighbour
        (keys.edge(0, 1), _edge(0, 5, nan, zeros)),                              # nonfinite
        (keys.edge(0, 1), _edge(0, 5, zeros + 1e300, zeros)),                    # nonfinite
        (keys.edge(0, 1), _edge(0, 5, np.zeros(3), zeros)),                      # shape
        (keys.edge(0, 1), _edge(0, 0, zeros, zeros)),                            # replay
        (keys.fix(2), _pack("fix", "world", 10**9, {"t": 1.0, "position": [np.nan, 0.0],
                                                    "heading": 0.0})),           # fix NaN
        (keys.command(4), _pack("cmd", 4, 10**9, {"u": float("inf")})),          # cmd inf
        (keys.command(4), CommandMessage(5, 3, 0.0).encode()),                  # sender
        (keys.control, _pack("control", "world", 0, {"command": "selfdestruct"})),  # field
        (keys.edge(0, 1), _edge(0, 10**6, zeros, zeros)),                        # future
        (keys.fix(2), FixMessage(10**6, 1.0, 5 + 5j, 0.0).encode()),             # future
        (keys.command(4), CommandMessage(4, 10**6, 0.3).encode()),               # future
    ]


def test_hostile_peer_cannot_crash_hang_or_poison_the_swarm(tmp_path):
    port = free_port()
    run_id = f"hostile-{port}"
    listen = f"tcp/127.0.0.1:{port}"
    args = ["--agents", "6", "--duration", "10", "--set", "topology.offsets=[-1, 1]",
            "--set", f"runtime.run_id={run_id}"]
    spec = load_spec("fig2", [a for a in args[4:] if a != "--set"], agents=6, duration=10.0)
    channels = spec.channels
    keys = Keys(f"flowswarm/{run_id}")
    process = subprocess.Popen(
        flowswarm("demo", "--rerun", "off", "--quiet", "--listen", listen,
                  "--out", str(tmp_path / "run"), *args),
        env=environment(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    stop = threading.Event()
    sent = []

    def attacker() -> None:
        time.sleep(0.5)
        with open_session(Endpoints(connect=(listen,))) as session:
            # attack once connected to the world and every agent (gossip completes the mesh)
            deadline = time.monotonic() + 30
            while len(list(session.info.peers_zid())) < 7 and time.monotonic() < deadline:
                time.sleep(0.05)
            publishers: dict[str, object] = {}
            while not stop.is_set():
                for key, payload in _attacks(keys, channels):
                    if key not in publishers:
                        publishers[key] = session.declare_publisher(key)
                    publishers[key].put(payload)
                    sent.append(key)
                for _ in range(200):  # a flood on one edge
                    publishers[keys.edge(0, 1)].put(b"\x00flood")
                stop.wait(0.05)

    _, stderr = finish_alongside(process, attacker, stop, 240, "the swarm under attack")
    assert process.returncode == 0, stderr[-2000:]
    assert sent, "the attacker never ran"
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    reasons = summary["network"]["rejected_by_reason"]
    for reason in ("msgpack", "version", "sender", "not_neighbour", "nonfinite", "shape",
                   "field", "future"):
        assert reasons.get(reason, 0) > 0, f"no rejection counted for {reason}: {reasons}"
    series = np.load(tmp_path / "run" / "timeseries.npz")
    assert np.all(np.isfinite(series["estimates"]))
    assert np.all(np.isfinite(series["positions"]))
    # logged once per reason per interval, not once per message
    log = (tmp_path / "run" / "agent-1.log").read_text()
    assert 0 < log.count("rejected a message") < 50
