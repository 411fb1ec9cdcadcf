"""Processes started by hand, as on several machines, that disagree, collide or lose the run.

- an agent whose run description differs from the world's (a gain, the swarm size, the
  topology) is refused before step 0, naming the first differing keys, and the world
  exits 3 with a summary that says the run never started, and why;
- a world speaking another protocol version is refused with both versions named;
- a second process claiming an agent index already up is refused, and the run completes;
- after ``kill -9`` of the world every agent exits on its own, saying why;
- an interrupted run keeps what it measured, marked incomplete, and a world that dies
  outright leaves a recent partial time series.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from agent import codec
from agent.join import LIFE_MODULUS, new_life, started_before
from agent.keys import Keys, default_prefix
from agent.transport import Endpoints, open_session
from tests.helpers import environment, flowswarm, free_port, kill_tree, wait_gone

pytestmark = [pytest.mark.processes, pytest.mark.slow]

AGENTS = 3


class Swarm:
    """A world and agents started one by one, each with its own log; all killed at the end."""

    def __init__(self, tmp_path: Path, *options: str) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.run_id = f"peers-{self.port}"
        self.options = ["--scenario", "fig2", "--agents", str(AGENTS),
                        "--set", f"runtime.run_id={self.run_id}", *options]
        self.tmp = tmp_path
        self.processes: list[subprocess.Popen] = []

    def start(self, argv: list[str], log: str) -> subprocess.Popen:
        handle = open(self.tmp / log, "wb")  # noqa: SIM115 - the child owns it
        process = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=handle,
                                   stderr=subprocess.STDOUT, env=environment())
        handle.close()
        self.processes.append(process)
        return process

    def world(self, *extra: str) -> subprocess.Popen:
        return self.start(flowswarm("world", *self.options, "--listen", self.endpoint,
                                     "--out", str(self.tmp / "run"), "--quiet", *extra),
                           "world.log")

    def agent(self, k: int, *extra: str, log: str | None = None) -> subprocess.Popen:
        return self.start(flowswarm("agent", "--id", str(k), *self.options,
                                     "--listen", "tcp/127.0.0.1:0", "--connect", self.endpoint,
                                     *extra), log or f"agent-{k}.log")

    def log(self, name: str) -> str:
        return (self.tmp / name).read_text(errors="replace")

    def wait_for(self, name: str, text: str, timeout: float = 60) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if (self.tmp / name).exists() and text in self.log(name):
                return
            time.sleep(0.1)
        pytest.fail(f"{name} never said {text!r}:\n{self.log(name)[-1500:]}")

    def close(self) -> None:
        for process in self.processes:
            if process.poll() is None:
                kill_tree(process)


@pytest.fixture
def swarm_factory(tmp_path):
    made: list[Swarm] = []

    def make(*options: str) -> Swarm:
        made.append(Swarm(tmp_path, *options))
        return made[-1]

    yield make
    for swarm in made:
        swarm.close()


@pytest.mark.parametrize("override, named", [
    (["--set", "consensus.k_p=30"], "consensus.k_p: 30.0 here, 5.0 in the world's run"),
    (["--agents", "4"], "run.agents: 4 here, 3 in the world's run"),
    (["--set", "topology.kind=complete"], "topology.kind: 'complete' here, 'ring'"),
])
def test_an_agent_with_another_run_is_refused_and_the_world_says_the_run_never_started(
        swarm_factory, override, named):
    swarm = swarm_factory("--duration", "5", "--set", "runtime.join_timeout=12")
    world = swarm.world()
    swarm.wait_for("world.log", "listening on")
    agents = [swarm.agent(k) for k in range(AGENTS - 1)]
    odd = swarm.start(flowswarm("agent", "--id", str(AGENTS - 1), *swarm.options, *override,
                                 "--listen", "tcp/127.0.0.1:0", "--connect", swarm.endpoint),
                       "odd.log")
    assert odd.wait(60) == 2
    log = swarm.log("odd.log")
    assert "is refused: its run description differs from the world's" in log and named in log
    assert "Traceback" not in log
    assert world.wait(60) == 3  # it waited for agent 2 until its join timeout, then gave up
    assert f"agents [{AGENTS - 1}] did not announce themselves" in swarm.log("world.log")
    # the summary says why the run never started, and nothing more
    summary = json.loads((swarm.tmp / "run" / "summary.json").read_text())
    assert summary["complete"] is False and summary["steps_done"] == 0
    assert f"agents [{AGENTS - 1}] did not announce themselves" in summary["reason"]
    assert [i["kind"] for i in summary["incidents"]] == ["aborted"]
    assert not (swarm.tmp / "run" / "timeseries.npz").exists()
    for agent in agents:  # the run is over for them: each ends, none hangs
        assert agent.wait(30) in (0, 3)


def test_a_world_on_another_protocol_version_is_refused_naming_both(swarm_factory):
    swarm = swarm_factory("--duration", "5")
    keys = Keys(default_prefix(swarm.run_id))
    old_reply = msgpack.packb({"v": 1, "kind": "run", "from": "world", "step": 0, "run": {}})
    with open_session(Endpoints(listen=(swarm.endpoint,))) as session:
        queryable = session.declare_queryable(
            keys.run, lambda query: query.reply(keys.run, old_reply))
        agent = swarm.agent(0)
        assert agent.wait(60) == 2
        queryable.undeclare()
    log = swarm.log("agent-0.log")
    assert f"protocol version 1, this process speaks {codec.VERSION}" in log


def test_a_second_process_for_an_index_already_up_is_refused_and_the_run_goes_on(
        swarm_factory):
    swarm = swarm_factory("--duration", "8", "--set", "runtime.clock=realtime")
    world = swarm.world()
    swarm.wait_for("world.log", "listening on")
    agents = [swarm.agent(k) for k in range(AGENTS)]
    swarm.wait_for("world.log", "agents are up")
    duplicate = swarm.agent(1, log="duplicate.log")
    assert duplicate.wait(60) == 2
    assert "another process already runs agent 1" in swarm.log("duplicate.log")
    assert world.wait(120) == 0
    assert all(agent.wait(30) == 0 for agent in agents)
    summary = json.loads((swarm.tmp / "run" / "summary.json").read_text())
    assert summary["complete"] is True and summary["network"]["agents_reporting"] == AGENTS


def test_the_world_names_the_missing_agent_not_the_ones_that_are_up_or_a_duplicate(
        swarm_factory):
    """Two processes say --id 1 and none --id 2: the second agent 1 is refused, and the
    world names agent 2 as missing, and agents 0 and 1 as joined but waiting for their
    routes to agent 2 (it once said that every agent from 1 on had not announced itself)."""
    # 20 s: the duplicate must be refused before the world gives up (under CI load its
    # start once took longer than 10 s, and it saw the run aborted instead: status 3)
    swarm = swarm_factory("--duration", "5", "--set", "runtime.join_timeout=20")
    world = swarm.world()
    swarm.wait_for("world.log", "listening on")
    agents = [swarm.agent(0), swarm.agent(1)]
    swarm.wait_for("agent-1.log", "no route yet", timeout=30)
    duplicate = swarm.agent(1, log="duplicate.log")
    assert duplicate.wait(60) == 2
    assert "another process already runs agent 1" in swarm.log("duplicate.log")
    assert world.wait(60) == 3
    log = swarm.log("world.log")
    assert "agents [2] did not announce themselves within 20 s (0 of 3 are up" in log
    assert "agents [0, 1] joined but are not ready: they wait for routes" in log
    assert all(agent.wait(30) in (0, 3) for agent in agents)


def test_agents_exit_on_their_own_when_the_world_is_killed(swarm_factory):
    swarm = swarm_factory("--duration", "600", "--set", "runtime.clock=realtime",
                          "--set", "runtime.world_timeout=15")
    world = swarm.world()
    swarm.wait_for("world.log", "listening on")
    agents = [swarm.agent(k) for k in range(AGENTS)]
    swarm.wait_for("world.log", "agents are up")
    time.sleep(5.0)  # partial outputs are written every 2 s
    world.send_signal(signal.SIGKILL)
    world.wait(10)
    killed = time.monotonic()
    for k, agent in enumerate(agents):
        assert agent.wait(max(1.0, 30 - (time.monotonic() - killed))) == 4, k
        assert "the world is gone" in swarm.log(f"agent-{k}.log")
    assert time.monotonic() - killed < 30
    # the world died outright: what it wrote as it went is there, and recent
    series = np.load(swarm.tmp / "run" / "timeseries.npz")
    summary = json.loads((swarm.tmp / "run" / "summary.json").read_text())
    assert summary["complete"] is False
    assert len(series["t"]) > 0 and np.all(np.isfinite(series["positions"]))
    assert series["t"][-1] > 5.0 - 3.0  # no older than a few seconds of simulated time


def test_an_interrupted_demo_keeps_what_it_measured_marked_incomplete(tmp_path):
    out = tmp_path / "run"
    process = subprocess.Popen(
        flowswarm("demo", "--rerun", "off", "--agents", "4", "--duration", "600",
                  "--clock", "realtime", "--out", str(out), "--quiet"),
        env=environment(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not (out / "world.log").exists() or "agents are up" not in \
                (out / "world.log").read_text():
            assert time.monotonic() < deadline and process.poll() is None
            time.sleep(0.1)
        time.sleep(4.0)  # about 40 steps of the run
        pids = [process.pid]
        process.send_signal(signal.SIGINT)
        _, stderr = process.communicate(timeout=60)
    except BaseException:
        kill_tree(process)
        raise
    assert process.returncode == 130
    assert "complete\": false" in stderr or "measured so far" in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is False and summary["reached_step"] > 10
    series = np.load(out / "timeseries.npz")
    every = json.loads((out / "summary.json").read_text())["config"]["output"]["metrics_every"]
    assert len(series["t"]) == summary["reached_step"] // every + 1
    assert series["t"][-1] == pytest.approx(summary["reached_step"] * 0.1)
    assert np.all(np.isfinite(series["estimates"]))
    assert wait_gone(pids, 10) == []


def test_lives_are_start_times_so_the_later_of_two_claims_steps_back():
    first = new_life()
    time.sleep(0.01)
    second = new_life()
    assert started_before(first, second) and not started_before(second, first)
    assert not started_before(first, first)
    # across the wrap of 2^32 ms (every 49.7 days) the order holds
    assert started_before(LIFE_MODULUS - 5, 3) and not started_before(3, LIFE_MODULUS - 5)


def test_two_worlds_on_one_run_id_both_refuse_the_run_and_say_why(swarm_factory, tmp_path):
    swarm = swarm_factory("--duration", "5")
    first = swarm.world()
    swarm.wait_for("world.log", "listening on")
    second = swarm.start(flowswarm("world", *swarm.options, "--listen",
                                    f"tcp/127.0.0.1:{free_port()}", "--connect", swarm.endpoint,
                                    "--out", str(tmp_path / "second"), "--quiet"), "second.log")
    started = time.monotonic()
    assert first.wait(60) == 3 and second.wait(60) == 3
    assert time.monotonic() - started < 60
    for out in (tmp_path / "run", tmp_path / "second"):
        summary = json.loads((out / "summary.json").read_text())
        assert summary["complete"] is False
        assert "another world" in summary["reason"]
        assert "refused" in [i["kind"] for i in summary["incidents"]]


_COUNT_LINK_THREADS = """
import os, sys, time
from agent.transport import Endpoints, LINK_THREADS, open_session
with open_session(Endpoints(listen=(sys.argv[1],))), \
        open_session(Endpoints(connect=(sys.argv[1],))):
    time.sleep(1)  # a link, hence the receive runtime, is up
    tasks = os.listdir("/proc/self/task")
    names = [open(f"/proc/self/task/{task}/comm").read().strip() for task in tasks]
    counts = [sum(name.startswith(f"{pool}-") for name in names) for pool in ("rx", "tx", "net")]
    print(*counts, LINK_THREADS, os.environ["ZENOH_RUNTIME"])
"""


@pytest.mark.parametrize("runtime, expected", [
    (None, "spare"),
    ("(rx: (worker_threads: 3), tx: (worker_threads: 3), net: (worker_threads: 3))", 3)])
def test_sessions_keep_link_threads_to_spare_for_links_that_close_slowly(runtime, expected):
    """A dead TCP link's close() blocks a Zenoh receive, transmit or network thread for
    10 s (SO_LINGER): a session has enough of each that a lost host's links do not stall
    the living ones; the user's own ZENOH_RUNTIME wins."""
    env = environment()
    env.pop("ZENOH_RUNTIME", None)
    if runtime is not None:
        env["ZENOH_RUNTIME"] = runtime
    result = subprocess.run(
        [sys.executable, "-c", _COUNT_LINK_THREADS, f"tcp/127.0.0.1:{free_port()}"],
        env=env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr[-2000:]
    receive, transmit, network, wanted, setting = result.stdout.split(maxsplit=4)
    for threads in (receive, transmit, network):  # a pool may start one more, never less
        if expected == "spare":
            assert int(threads) >= int(wanted), (receive, transmit, network)
        else:
            assert expected <= int(threads) <= expected + 1, (receive, transmit, network)
    assert int(wanted) >= 8 and "worker_threads" in setting
