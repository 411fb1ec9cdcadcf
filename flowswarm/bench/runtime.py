"""``flowswarm bench runtime``: the Zenoh runtime on this machine, in lockstep.

For N = 6, 12, 24 agents (fig2, p = 10) it launches the world and the agents as
separate processes (:func:`simworld.demo.run_demo`) twice, for a short and a
longer run, and reports from the difference (so start-up is left out):

- world steps per second and consensus rounds per second;
- CPU seconds per agent-round, over all processes (world included);
- bytes of one edge message;

the round-trip time of a bare Zenoh ping-pong between two Python processes on
127.0.0.1 — the floor that one consensus round cannot beat — and the CPU that
Zenoh costs per message, sending and receiving (:func:`message_cost`) — the
floor under the CPU of an agent-round, 4 messages out and 4 in.
"""

from __future__ import annotations

import json
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from agent.plan import plan_swarm
from agent.runconfig import load
from simworld.demo import free_port, run_demo

from agent import codec
from agent.transport import Endpoints, Inbox, open_session
from simworld.progress import CaseProgress


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _run(agents: int, duration: float, out: Path) -> tuple[float, float, dict]:
    config = load("fig2", agents=agents, duration=duration)
    cpu = _children_cpu()
    status = run_demo(config, out, progress=False, report=False)
    if status != 0:
        raise RuntimeError(f"the {agents}-agent run failed with status {status} (see {out})")
    summary = json.loads((out / "summary.json").read_text())
    return summary["wall_time_s"], _children_cpu() - cpu, summary


def _edge_bytes(agents: int) -> int:
    params = plan_swarm(load("fig2", agents=agents)).params
    tau = np.random.default_rng(0).normal(size=params.channels)
    return len(codec.encode("edge", 0, 1234, round=9, tau=tau, eta=tau, centre=5 + 5j))


def ping_pong(rounds: int = 1000, size: int = 600) -> dict:
    """Median and p90 round trip of ``size``-byte messages between two processes."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    pong = subprocess.Popen(
        [sys.executable, "-m", "simworld.bench_runtime", "pong", endpoint],
        stdout=subprocess.PIPE, text=True,
    )
    try:
        assert pong.stdout is not None
        if pong.stdout.readline().strip() != "ready":
            raise RuntimeError("the pong process did not start")
        inbox = Inbox()
        with open_session(Endpoints(connect=(endpoint,))) as session:
            subscriber = session.declare_subscriber("flowswarm-bench/pong", inbox.callback)
            publisher = session.declare_publisher("flowswarm-bench/ping", express=True)
            deadline = time.monotonic() + 10
            while not publisher.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)
            payload = bytes(size)
            times = []
            for index in range(rounds + 100):
                started = time.perf_counter()
                publisher.put(payload)
                if inbox.get(2.0) is None:
                    raise RuntimeError("ping-pong lost a message")
                if index >= 100:  # warm-up
                    times.append(time.perf_counter() - started)
            subscriber.undeclare()
    finally:
        pong.terminate()
        pong.wait(10)
    times_us = sorted(1e6 * t for t in times)
    return {
        "bytes": size,
        "rounds": rounds,
        "median_us": round(statistics.median(times_us), 1),
        "p90_us": round(times_us[int(0.9 * len(times_us))], 1),
    }


def message_cost(count: int = 8000, rate: float = 4000.0, size: int = 1323) -> dict:
    """CPU per message that Zenoh itself costs here, send side and receive side.

    One process puts ``count`` messages of ``size`` bytes at ``rate`` per second;
    another receives them with a callback that only counts. The CPU time of each
    process (all its threads) per message is the floor under every edge message
    of a consensus round, whatever the agent does with it.
    """
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sink = subprocess.Popen(
        [sys.executable, "-m", "simworld.bench_runtime", "sink", endpoint, str(count)],
        stdout=subprocess.PIPE, text=True,
    )
    try:
        assert sink.stdout is not None
        if sink.stdout.readline().strip() != "ready":
            raise RuntimeError("the sink process did not start")
        with open_session(Endpoints(connect=(endpoint,))) as session:
            publisher = session.declare_publisher("flowswarm-bench/sink", express=True)
            deadline = time.monotonic() + 10
            while not publisher.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(0.2)
            payload, burst = bytes(size), 4  # an agent-round puts 4 at once
            started_cpu, next_burst = time.process_time(), time.monotonic()
            for index in range(count):
                publisher.put(payload)
                if index % burst == burst - 1:
                    next_burst += burst / rate
                    time.sleep(max(0.0, next_burst - time.monotonic()))
            send_cpu = time.process_time() - started_cpu
            received = json.loads(sink.stdout.readline())
    finally:
        sink.terminate()
        sink.wait(10)
    if received["messages"] < count // 2:
        raise RuntimeError(f"the sink received {received['messages']} of {count} messages")
    send_us, receive_us = 1e6 * send_cpu / count, received["cpu_us_per_message"]
    return {
        "bytes": size, "messages": count, "rate_per_s": rate,
        "send_cpu_us": round(send_us, 1), "receive_cpu_us": round(receive_us, 1),
        "cpu_us_per_message": round(send_us + receive_us, 1),
    }


def _sink(endpoint: str, count: int) -> None:
    state = {"messages": 0, "first": 0.0, "last": 0.0}
    done = threading.Event()

    def count_only(_sample) -> None:
        state["messages"] += 1
        if state["messages"] == 1:
            state["first"] = time.process_time()
        state["last"] = time.process_time()
        if state["messages"] >= count:
            done.set()

    with open_session(Endpoints(listen=(endpoint,))) as session:
        subscriber = session.declare_subscriber("flowswarm-bench/sink", count_only)
        print("ready", flush=True)
        done.wait(max(30.0, 4 * count / 1000))
        subscriber.undeclare()
    messages = state["messages"]
    cpu = (state["last"] - state["first"]) / max(1, messages - 1)
    print(json.dumps({"messages": messages, "cpu_us_per_message": 1e6 * cpu}), flush=True)


def _pong(endpoint: str) -> None:
    inbox = Inbox()
    with open_session(Endpoints(listen=(endpoint,))) as session:
        subscriber = session.declare_subscriber("flowswarm-bench/ping", inbox.callback)
        publisher = session.declare_publisher("flowswarm-bench/pong", express=True)
        print("ready", flush=True)
        while True:
            item = inbox.get(30.0)
            if item is None:
                break
            publisher.put(item[1])
        subscriber.undeclare()


def bench_runtime(quick: bool = False, sizes: tuple[int, ...] = (6, 12, 24)) -> dict:
    """The figures described in the module docstring, as a dict."""
    short, long = (1.0, 3.0) if quick else (2.0, 12.0)
    rounds = load("fig2")["consensus"]["rounds"]
    report: dict = {"clock": "lockstep", "scenario": "fig2", "rounds_per_step": rounds,
                    "cases": {}}
    announce = CaseProgress("bench runtime", len(sizes) + 1)
    with tempfile.TemporaryDirectory(prefix="flowswarm-bench-") as scratch:
        for agents in sizes:
            announce(f"{agents} agents in lockstep, {short:g} s and {long:g} s")
            wall_a, cpu_a, _ = _run(agents, short, Path(scratch) / f"{agents}-a")
            wall_b, cpu_b, summary = _run(agents, long, Path(scratch) / f"{agents}-b")
            steps = round((long - short) / 0.1)
            wall, cpu = wall_b - wall_a, cpu_b - cpu_a
            report["cases"][str(agents)] = {
                "world_steps_per_s": round(steps / wall, 2),
                "consensus_rounds_per_s": round(steps * rounds / wall, 1),
                "cpu_ms_per_agent_round": round(1e3 * cpu / (steps * rounds * agents), 3),
                "cpu_s_per_step_all_processes": round(cpu / steps, 4),
                "edge_message_bytes": _edge_bytes(agents),
                "messages_sent_in_long_run": summary["network"]["sent"],
                "center_spread_at_end": summary["final"]["center_spread"],
            }
    announce("Zenoh ping-pong and message cost between two processes")
    report["zenoh_ping_pong"] = ping_pong(rounds=300 if quick else 1000)
    report["zenoh_message_cost"] = message_cost(count=2000 if quick else 8000)
    return report


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "pong":
        _pong(sys.argv[2])
    elif len(sys.argv) == 4 and sys.argv[1] == "sink":
        _sink(sys.argv[2], int(sys.argv[3]))
