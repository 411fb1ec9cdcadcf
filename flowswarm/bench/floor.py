"""Bare Zenoh on this machine: the floors under the figures of ``flowswarm bench runtime``.

- :func:`bare_loop` -- flowswarm's lockstep message pattern with nothing else: ``N``
  agent processes and a world-like process, each a Zenoh peer on 127.0.0.1 (the
  demo's mesh: the world listens, every agent listens on a free port and connects to
  it, gossip does the rest). Per step the world puts one fix per agent; each agent,
  on its fix, runs ``p`` rounds: it puts one message of the edge size on each of its
  out-edges (the run's graph, ``spec.graph.out_neighbours``) and waits for that
  round's message of every in-neighbour before the next round; then it puts its
  command, and the world waits for all ``N`` commands before the next step. The keys
  are flowswarm's (:class:`agent.keys.Keys`), the publishers are the lockstep ones
  (:func:`agent.transport.publisher_options`), the callbacks fill the same
  :class:`agent.transport.Inbox`; there is no estimation, no decoding (a 16-byte
  header says kind, sender, step and round) and no bookkeeping. Its steps per
  second are what the runtime could reach if flowswarm itself cost nothing.
- :func:`ping_pong` -- the round trip of one message between two processes: the
  floor that one consensus round cannot beat.
- :func:`message_cost` -- the CPU Zenoh costs per message, sending and receiving:
  the floor under the CPU of an agent-round.

The child processes are this module run as ``python -m flowswarm.bench.floor ROLE``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from pathlib import Path

from agent.keys import Keys, default_prefix
from agent.transport import Endpoints, Inbox, open_session, publisher_options
from simworld.processes import die_with_parent, free_port, log_tail

#: Header of every bare-loop payload: kind, sender, step, round (the rest is padding).
HEADER = struct.Struct("<iiii")
FIX, EDGE, CMD, STOP = range(4)
#: Key prefix of the benchmark's own messages (ping-pong, message cost).
BENCH_PREFIX = "flowswarm-bench"


def _payload(kind: int, sender: int, step: int, rnd: int, size: int) -> bytes:
    head = HEADER.pack(kind, sender, step, rnd)
    return head + bytes(max(0, size - len(head)))


def _wait_matching(publishers: list, timeout: float, who: str) -> None:
    """Until every publisher has a subscriber (the routes are up)."""
    deadline = time.monotonic() + timeout
    while not all(p.matching_status.matching for p in publishers):
        if time.monotonic() > deadline:
            raise RuntimeError(f"{who}: routes not up within {timeout:.0f} s")
        time.sleep(0.01)


class _Pump:
    """Drains an inbox into what the bare loop keeps: edges heard, fixes, commands, stop."""

    def __init__(self, inbox: Inbox, timeout: float, who: str) -> None:
        self.inbox, self.timeout, self.who = inbox, timeout, who
        self.heard: dict[tuple[int, int], set[int]] = {}
        self.fixes: deque[int] = deque()
        self.commands: dict[int, set[int]] = {}
        self.stopped = False

    def until(self, condition) -> None:
        deadline = time.monotonic() + self.timeout
        while not condition():
            item = self.inbox.get(max(0.0, deadline - time.monotonic()))
            if item is None:
                raise RuntimeError(f"{self.who}: nothing came for {self.timeout:.0f} s")
            kind, sender, step, rnd = HEADER.unpack_from(item[1])
            if kind == EDGE:
                self.heard.setdefault((step, rnd), set()).add(sender)
            elif kind == FIX:
                self.fixes.append(step)
            elif kind == CMD:
                self.commands.setdefault(step, set()).add(sender)
            elif kind == STOP:
                self.stopped = True


# -- the bare loop: its two roles ------------------------------------------------------------


def _world(args: argparse.Namespace) -> None:
    n, options = args.agents, publisher_options("lockstep")
    keys, inbox = Keys(default_prefix(args.run_id)), Inbox()
    pump = _Pump(inbox, args.timeout, "floor world")
    with open_session(Endpoints(listen=(args.listen,))) as session:
        subscriber = session.declare_subscriber(keys.all_commands, inbox.callback)
        fixes = [session.declare_publisher(keys.fix(k), **options) for k in range(n)]
        print("ready", flush=True)
        pump.timeout = args.join_timeout
        pump.until(lambda: len(pump.commands.get(-1, ())) == n)  # every agent's routes are up
        _wait_matching(fixes, args.join_timeout, "floor world")
        pump.timeout = args.timeout
        durations: list[float] = []
        started = cpu = 0.0
        for step in range(args.warmup + args.steps):
            if step == args.warmup:
                started, cpu = time.perf_counter(), time.process_time()
            begun = time.perf_counter()
            payload = _payload(FIX, -1, step, 0, args.fix_bytes)
            for publisher in fixes:
                publisher.put(payload)
            pump.until(lambda s=step: len(pump.commands.get(s, ())) == n)
            pump.commands.pop(step)
            durations.append(time.perf_counter() - begun)
        elapsed, cpu = time.perf_counter() - started, time.process_time() - cpu
        stop = _payload(STOP, -1, -1, 0, HEADER.size)
        for publisher in fixes:
            publisher.put(stop)
        time.sleep(0.3)  # let the stops leave before the session closes
        subscriber.undeclare()
    timed = sorted(durations[args.warmup:])
    print(json.dumps({
        "steps": args.steps, "wall_s": elapsed, "cpu_s": cpu,
        "step_ms_median": 1e3 * statistics.median(timed),
        "step_ms_p90": 1e3 * timed[int(0.9 * (len(timed) - 1))],
    }), flush=True)


def _agent(args: argparse.Namespace) -> None:
    out_neighbours = json.loads(args.graph)
    k, n, options = args.id, len(out_neighbours), publisher_options("lockstep")
    awaited = {j for j in range(n) if k in out_neighbours[j]}
    keys, inbox = Keys(default_prefix(args.run_id)), Inbox()
    pump = _Pump(inbox, args.join_timeout, f"floor agent {k}")
    cpu = None
    with open_session(Endpoints(listen=("tcp/127.0.0.1:0",), connect=(args.connect,))) \
            as session:
        subscribers = [session.declare_subscriber(keys.fix(k), inbox.callback),
                       session.declare_subscriber(keys.edges_to(k), inbox.callback)]
        edges = [session.declare_publisher(keys.edge(k, d), **options)
                 for d in out_neighbours[k]]
        command = session.declare_publisher(keys.command(k), **options)
        _wait_matching([*edges, command], args.join_timeout, f"floor agent {k}")
        command.put(_payload(CMD, k, -1, 0, args.cmd_bytes))  # ready
        while True:
            pump.until(lambda: pump.fixes or pump.stopped)
            if not pump.fixes:
                break
            step = pump.fixes.popleft()
            pump.timeout = args.timeout
            if step == args.warmup:
                cpu = time.process_time()
            for rnd in range(args.rounds):
                payload = _payload(EDGE, k, step, rnd, args.edge_bytes)
                for publisher in edges:
                    publisher.put(payload)
                pump.until(lambda s=step, r=rnd: pump.heard.get((s, r), set()) >= awaited)
                pump.heard.pop((step, rnd), None)
            command.put(_payload(CMD, k, step, 0, args.cmd_bytes))
        cpu = None if cpu is None else time.process_time() - cpu
        for subscriber in subscribers:
            subscriber.undeclare()
    print(json.dumps({"agent": k, "cpu_s": cpu}), flush=True)


def _start(role: str, *arguments: str, log: Path) -> subprocess.Popen:
    with open(log, "wb") as handle:
        return subprocess.Popen(
            [sys.executable, "-m", "flowswarm.bench.floor", role, *arguments],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=handle, text=True,
            preexec_fn=die_with_parent,
        )


def bare_loop(out_neighbours, rounds: int, edge_bytes: int, fix_bytes: int, cmd_bytes: int,
              steps: int = 300, warmup: int = 20, timeout: float = 30.0,
              join_timeout: float = 180.0) -> dict:
    """Run the bare lockstep loop (module docstring) and measure its steady state.

    Parameters
    ----------
    out_neighbours : sequence of sequences of int
        Out-neighbours of every agent (``spec.graph.out_neighbours``); ``N`` is its length.
    rounds : int
        Rounds per step ``p``.
    edge_bytes, fix_bytes, cmd_bytes : int
        Payload sizes of one edge message, fix and command.
    steps, warmup : int
        Steps timed, after ``warmup`` steps that are not.

    Returns
    -------
    dict
        ``steps_per_s``, ``rounds_per_s``, ``cpu_ms_per_agent_round`` (all processes,
        over the timed steps), step-time median and p90, and what was run.
    """
    n = len(out_neighbours)
    listen = f"tcp/127.0.0.1:{free_port()}"
    run_id = f"floor-{listen.rsplit(':', 1)[1]}-{int(time.time())}"
    common = ("--run-id", run_id, "--warmup", str(warmup), "--timeout", str(timeout),
              "--join-timeout", str(join_timeout))
    graph = json.dumps([list(map(int, nbrs)) for nbrs in out_neighbours])
    processes: list[subprocess.Popen] = []
    with tempfile.TemporaryDirectory(prefix="flowswarm-floor-") as scratch:
        logs = Path(scratch)
        try:
            world = _start("world", "--listen", listen, "--agents", str(n), "--steps",
                           str(steps), "--fix-bytes", str(fix_bytes), *common,
                           log=logs / "world.log")
            processes.append(world)
            assert world.stdout is not None
            if world.stdout.readline().strip() != "ready":
                raise RuntimeError("the floor's world did not start: "
                                   f"{log_tail(logs / 'world.log')}")
            for k in range(n):
                processes.append(_start(
                    "agent", "--id", str(k), "--connect", listen, "--graph", graph,
                    "--rounds", str(rounds), "--edge-bytes", str(edge_bytes),
                    "--cmd-bytes", str(cmd_bytes), *common, log=logs / f"agent-{k}.log"))
            try:
                line, _ = world.communicate(timeout=join_timeout + (steps + warmup) * timeout)
            except subprocess.TimeoutExpired:
                raise RuntimeError("the floor's world did not finish") from None
            if world.returncode != 0 or not line.strip():
                raise RuntimeError(f"the floor's world failed ({world.returncode}): "
                                   f"{log_tail(logs / 'world.log')}")
            result = json.loads(line.strip().splitlines()[-1])
            agent_cpu = []
            for k, process in enumerate(processes[1:]):
                try:
                    text, _ = process.communicate(timeout=20)
                    agent_cpu.append(json.loads(text.strip().splitlines()[-1])["cpu_s"])
                except (subprocess.TimeoutExpired, ValueError, IndexError, KeyError):
                    agent_cpu.append(None)
                    print(f"bench floor: agent {k} did not report: "
                          f"{log_tail(logs / f'agent-{k}.log')}", file=sys.stderr)
        finally:
            for process in processes:
                if process.poll() is None:
                    process.kill()
                    process.wait()
    wall = result["wall_s"]
    cpu = None if None in agent_cpu else sum(agent_cpu) + result["cpu_s"]
    return {
        "agents": n,
        "rounds_per_step": rounds,
        "edge_bytes": edge_bytes,
        "edges": sum(len(nbrs) for nbrs in out_neighbours),
        "steps_timed": steps,
        "steps_per_s": steps / wall,
        "rounds_per_s": steps * rounds / wall,
        "step_ms_median": result["step_ms_median"],
        "step_ms_p90": result["step_ms_p90"],
        "cpu_ms_per_agent_round": None if cpu is None else 1e3 * cpu / (steps * rounds * n),
    }


# -- ping-pong and message cost ---------------------------------------------------------------


def ping_pong(rounds: int = 1000, size: int = 600) -> dict:
    """Median and p90 round trip of ``size``-byte messages between two processes."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory(prefix="flowswarm-pong-") as scratch:
        log = Path(scratch) / "pong.log"
        pong = _start("pong", endpoint, log=log)
        try:
            assert pong.stdout is not None
            if pong.stdout.readline().strip() != "ready":
                raise RuntimeError(f"the pong process did not start: {log_tail(log)}")
            inbox = Inbox()
            with open_session(Endpoints(connect=(endpoint,))) as session:
                subscriber = session.declare_subscriber(f"{BENCH_PREFIX}/pong", inbox.callback)
                publisher = session.declare_publisher(f"{BENCH_PREFIX}/ping", express=True)
                _wait_matching([publisher], 10.0, "ping")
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

    One process puts ``count`` messages of ``size`` bytes at ``rate`` per second,
    4 at a time (an agent-round of the fig2 ring puts 4 at once); another receives
    them with a callback that only counts. The CPU time of each process (all its
    threads) per message is the floor under every edge message of a consensus
    round, whatever the agent does with it.
    """
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory(prefix="flowswarm-sink-") as scratch:
        log = Path(scratch) / "sink.log"
        sink = _start("sink", endpoint, str(count), log=log)
        try:
            assert sink.stdout is not None
            if sink.stdout.readline().strip() != "ready":
                raise RuntimeError(f"the sink process did not start: {log_tail(log)}")
            with open_session(Endpoints(connect=(endpoint,))) as session:
                publisher = session.declare_publisher(f"{BENCH_PREFIX}/sink", express=True)
                _wait_matching([publisher], 10.0, "message cost")
                time.sleep(0.2)
                payload, burst = bytes(size), 4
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
        subscriber = session.declare_subscriber(f"{BENCH_PREFIX}/sink", count_only)
        print("ready", flush=True)
        done.wait(max(30.0, 4 * count / 1000))
        subscriber.undeclare()
    messages = state["messages"]
    cpu = (state["last"] - state["first"]) / max(1, messages - 1)
    print(json.dumps({"messages": messages, "cpu_us_per_message": 1e6 * cpu}), flush=True)


def _pong(endpoint: str) -> None:
    inbox = Inbox()
    with open_session(Endpoints(listen=(endpoint,))) as session:
        subscriber = session.declare_subscriber(f"{BENCH_PREFIX}/ping", inbox.callback)
        publisher = session.declare_publisher(f"{BENCH_PREFIX}/pong", express=True)
        print("ready", flush=True)
        while True:
            item = inbox.get(30.0)
            if item is None:
                break
            publisher.put(item[1])
        subscriber.undeclare()


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m flowswarm.bench.floor")
    roles = parser.add_subparsers(dest="role", required=True)
    for name in ("world", "agent"):
        role = roles.add_parser(name)
        role.add_argument("--run-id", required=True)
        role.add_argument("--warmup", type=int, required=True)
        role.add_argument("--timeout", type=float, required=True)
        role.add_argument("--join-timeout", type=float, required=True)
    world = roles.choices["world"]
    world.add_argument("--listen", required=True)
    world.add_argument("--agents", type=int, required=True)
    world.add_argument("--steps", type=int, required=True)
    world.add_argument("--fix-bytes", type=int, required=True)
    agent = roles.choices["agent"]
    agent.add_argument("--id", type=int, required=True)
    agent.add_argument("--connect", required=True)
    agent.add_argument("--graph", required=True, help="out-neighbours of every agent, JSON")
    agent.add_argument("--rounds", type=int, required=True)
    agent.add_argument("--edge-bytes", type=int, required=True)
    agent.add_argument("--cmd-bytes", type=int, required=True)
    pong = roles.add_parser("pong")
    pong.add_argument("endpoint")
    sink = roles.add_parser("sink")
    sink.add_argument("endpoint")
    sink.add_argument("count", type=int)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    if args.role == "world":
        _world(args)
    elif args.role == "agent":
        _agent(args)
    elif args.role == "pong":
        _pong(args.endpoint)
    else:
        _sink(args.endpoint, args.count)


if __name__ == "__main__":
    main()
