"""The swarm over Zenoh: real processes, real sessions on 127.0.0.1.

- a lockstep run of the world and 6 agent processes reproduces ``flowswarm sim``
  (``engine.kernel = "messages"``, the kernel that runs every round as the processes
  do) on the same run file and seed bit for bit, for every consensus method the
  processes run;
- an outside peer that connects to the world's endpoint hears consensus traffic
  only on ``edge/<src>/<dst>`` keys that are edges of the topology, each payload
  decodable by the documented codec.
"""

from __future__ import annotations

import json
import socket
import subprocess
import threading
import time

import numpy as np
import pytest

from agent import codec
from agent.keys import Keys
from agent.spec import load_spec
from agent.transport import Endpoints, Inbox, open_session
from tests.helpers import environment, finish_alongside, flowswarm, free_port

pytestmark = [pytest.mark.processes, pytest.mark.slow]

AGENTS = 6
DURATION = 4.0
#: What a lockstep run must reproduce bit for bit.
COMPARED = ("estimates", "positions", "headings", "commands", "estimate_centralized")


#: (consensus method, more settings): every method the processes run, and the note's direct
#: flow sensor with a different GPS noise on every vehicle (the fixes carry the reading)
RUNS = [("pi", ()), ("ratio", ()), ("finite_time", ()),
        ("pi", ("estimator.measurement=direct",
                "world.sigma=[0.01, 0.02, 0.01, 0.03, 0.01, 0.02]")),
        ("flooding", ()),
        # measurement items under loss and lost fixes: seeded, so still number for number
        ("flooding", ("faults.loss=0.3", "faults.fixes={loss=0.1}", "faults.commands={loss=0.2}"))]


@pytest.fixture(scope="module", params=RUNS, ids=["pi", "ratio", "finite_time", "direct",
                                                  "flooding", "flooding-faults"])
def distributed_run(tmp_path_factory, request):
    """One lockstep demo run per case, with an outside peer on every key."""
    method, settings = request.param
    out = tmp_path_factory.mktemp(f"distributed-{method}")
    port = free_port()
    run_id = f"test-{port}"
    listen = f"tcp/127.0.0.1:{port}"
    args = flowswarm(
        "demo", "--scenario", "fig2", "--agents", str(AGENTS), "--duration", str(DURATION),
        "--seed", "3", "--out", str(out / "dist"), "--listen", listen, "--quiet",
        "--set", f"runtime.run_id={run_id}", "--set", f"consensus.method={method}",
        "--set", "output.metrics_every=1",  # every step compared
        *[item for setting in settings for item in ("--set", setting)],
        # the launcher's default viewer (no display: it saves a recording) once is enough
        *([] if method == "pi" and not settings else ["--rerun", "off"]),
    )
    inbox = Inbox(capacity=1_000_000)
    keys = Keys(f"flowswarm/{run_id}")
    stop = threading.Event()
    ready = threading.Event()

    def listener() -> None:
        # open the session once the world's port accepts connections: Zenoh waits 1, 2,
        # then 4 s before it tries a refused endpoint again, and the run could be over
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not stop.is_set():
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.02)
        while time.monotonic() < deadline and not stop.is_set():
            try:
                with open_session(Endpoints(connect=(listen,))) as session:
                    subscriber = session.declare_subscriber(keys.all, inbox.callback)
                    ready.set()
                    stop.wait(120)
                    subscriber.undeclare()
                return
            except Exception:
                time.sleep(0.2)

    process = subprocess.Popen(
        args, env=environment(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    stdout, stderr = finish_alongside(process, listener, stop, 240, "the distributed run")
    assert process.returncode == 0, f"demo failed: {stderr[-2000:]}"
    sim = subprocess.run(
        flowswarm("sim", "--scenario", str(out / "dist" / "run.toml"), "--out",
                  str(out / "sim"), "--quiet", "--set", "engine.kernel=messages"),
        env=environment(), capture_output=True, text=True, timeout=120,
    )
    assert sim.returncode == 0, sim.stderr
    return {"out": out, "inbox": inbox, "keys": keys, "ready": ready.is_set(), "stdout": stdout,
            "method": method, "viewer": method == "pi" and not settings,
            "faults": any(setting.startswith("faults.") for setting in settings)}


def test_distributed_lockstep_equals_in_process_engine(distributed_run):
    out = distributed_run["out"]
    dist = np.load(out / "dist" / "timeseries.npz")
    sim = np.load(out / "sim" / "timeseries.npz")
    steps = int(round(DURATION / 0.1)) + 1
    for name in COMPARED:
        a, b = dist[name], sim[name]
        assert a.shape == b.shape, name
        assert a.shape[0] == steps, name
        assert np.array_equal(a, b), f"{name} differs by up to {np.max(np.abs(a - b)):.3g}"
    summary = json.loads((out / "dist" / "summary.json").read_text())
    assert summary["mode"] == "distributed" and summary["complete"] is True
    assert summary["consensus"] == distributed_run["method"]
    assert summary["agents"] == AGENTS
    # the wire counted: the engine sizes the messages the processes put, with the same
    # codec, so both count the same edge bytes (the seeded faults drop the same ones)
    sim_summary = json.loads((out / "sim" / "summary.json").read_text())
    assert summary["wire"]["edge_bytes"] == sim_summary["wire"]["edge_bytes"] > 0
    assert summary["wire"]["edge_messages"] == sim_summary["wire"]["edge_messages"]
    assert summary["wire"]["bytes_sent"] > summary["wire"]["edge_bytes"]
    assert "wire:" in distributed_run["stdout"]
    if distributed_run["faults"]:
        return
    network = summary["network"]
    # lockstep without faults loses nothing: every fix, command, edge and state sent
    # is received exactly once
    assert network["sent"] > 0 and network["received"] == network["sent"]
    assert network["late"] == 0 and network["missing"] == 0 and network["rejected"] == 0
    assert network["agents_reporting"] == AGENTS
    # one log per process, and the launcher's default viewer recorded the run (no display)
    logs = sorted(p.name for p in (out / "dist").glob("*.log"))
    viewer = ["viz.log"] if distributed_run["viewer"] else []
    assert logs == sorted(["world.log", *viewer, *[f"agent-{k}.log" for k in range(AGENTS)]])
    if viewer:
        assert (out / "dist" / "recording.rrd").stat().st_size > 10_000


def test_outside_peer_sees_consensus_only_on_topology_edges(distributed_run):
    if not distributed_run["viewer"]:
        # the key layout does not depend on the method, and the faster methods' runs can
        # end before the outside peer has subscribed
        pytest.skip("checked on the first PI run")
    assert distributed_run["ready"], "the outside peer never connected"
    keys: Keys = distributed_run["keys"]
    spec = load_spec(str(distributed_run["out"] / "dist" / "run.toml"))
    shapes = codec.Shapes.of(spec)
    edges = set(spec.graph.edges)
    seen_edges: set[tuple[int, int]] = set()
    kinds: set[str] = set()
    for key, payload in distributed_run["inbox"].drain():
        parsed = keys.parse(key)
        assert parsed is not None, f"unexpected key {key}"
        kind, ids = parsed
        kinds.add(kind)
        if kind == "edge":
            assert ids in edges, f"consensus traffic on {key}, not an edge of the topology"
            message = codec.decode(payload, "edge", ids[0], shapes,
                                   allowed_senders=frozenset({ids[0]}))
            assert 0 <= message.round < spec.rounds
            assert set(message.values) == set(spec.method.fields)
            seen_edges.add(ids)
        elif kind in ("cmd", "state"):
            codec.decode(payload, kind, ids[0], shapes)
        elif kind in ("fix", "truth", "control"):
            codec.decode(payload, kind, "world", shapes)
    assert seen_edges == edges, f"edges never heard: {sorted(edges - seen_edges)}"
    assert {"edge", "cmd", "fix", "truth"} <= kinds
