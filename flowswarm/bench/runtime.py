"""``flowswarm bench runtime``: the Zenoh runtime on this machine, in lockstep.

Cases (fig2 ring): 12 agents with pi (p = 10) and with finite_time (its rounds
come from the graph: 4 on the ring of 12), 6 and 24 agents with pi. Each case
launches the world and the agents as separate processes
(:func:`simworld.launcher.run_demo`, 15 s of sim time) and measures the run
between 20 % and 95 % of its steps (:func:`run_sampled`: start-up and the first
steps left out):

- world steps per second and consensus rounds per second;
- CPU seconds per agent-round, over all processes (world included);
- bytes of one edge message;

and, in the same benchmark run, the floor under those figures: the bare Zenoh
loop of :func:`flowswarm.bench.floor.bare_loop` with the same number of
processes, the same graph (``spec.graph.out_neighbours``), the same rounds and the
same message sizes, and flowswarm's steps per second as a fraction of it.

Then the round trip of a bare Zenoh ping-pong between two processes (the floor
of one consensus round) and the CPU Zenoh costs per message, sending and
receiving (:func:`flowswarm.bench.floor.message_cost`: the floor under the CPU
of an agent-round, 4 messages out and 4 in). Last, the targets: 12 agents
>= 30 steps/s with pi and >= 60 with finite_time, 24 agents >= 12 (pi), met or
missed. ``--quick`` runs 6 agents (pi, finite_time) for 3 s against a 30-step
floor; its targets are then "not measured".
"""

from __future__ import annotations

import json
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from agent import codec
from agent.codec import CommandMessage, EdgeMessage, FixMessage
from agent.keys import Keys, default_prefix
from agent.spec import RunSpec, load_spec
from agent.transport import Endpoints, Inbox, open_session
from flowswarm.bench.common import (
    children_cpu,
    descendants,
    machine,
    process_cpu,
    rounded,
    to_json,
    verdict,
)
from flowswarm.bench.floor import bare_loop, message_cost, ping_pong
from simworld.launcher import newest_truth, run_demo
from simworld.processes import free_port
from simworld.progress import CaseProgress

#: ``(agents, consensus method)`` of every case.
CASES = ((12, "pi"), (12, "finite_time"), (6, "pi"), (24, "pi"))
QUICK_CASES = ((6, "pi"), (6, "finite_time"))
#: Least world steps per second of a case.
TARGETS = {(12, "pi"): 30.0, (12, "finite_time"): 60.0, (24, "pi"): 12.0}
#: The part of a run measured: from this fraction of its steps to that one.
WINDOW = (0.2, 0.95)


def case_name(agents: int, method: str) -> str:
    return f"{agents} agents, {method}"


def message_sizes(spec: RunSpec) -> dict[str, int]:
    """Bytes of one edge message, fix and command of this run, as the processes encode them."""
    rng = np.random.default_rng(0)
    values = {name: rng.normal(size=spec.channels) if vector else float(rng.normal())
              for name, vector in spec.method.fields.items()}
    step = spec.steps // 2
    edge = EdgeMessage(0, step, spec.rounds - 1, 0x12345678, 5 + 5j, values).encode()
    fix = FixMessage(step, step * spec.dt, 5.1 + 4.9j, 1.234, 5.0 + 5.0j, 1.2,
                     no_fix=frozenset()).encode()
    command = CommandMessage(0, step, 0.987654321).encode()
    return {"edge": len(edge), "fix": len(fix), "cmd": len(command)}


def _wait_listening(port: int, stop: threading.Event, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not stop.is_set() and time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1.0):
                return
        except OSError:
            time.sleep(0.05)


def run_sampled(spec: RunSpec, out: Path, window: tuple[float, float] = WINDOW) -> dict:
    """Run the demo and measure it between two steps inside the run.

    A thread of this process follows ``world/truth`` (as the launcher does) and,
    when the world reaches ``window[0]`` and then ``window[1]`` of its steps, notes
    the time and the CPU so far of every process under this one (world and agents,
    from ``/proc``); the figures come from the difference, so start-up, the first
    steps and the writing of the outputs are left out.
    """
    port = free_port()
    listen = f"{'tls' if spec.roles else 'tcp'}/127.0.0.1:{port}"
    spec = spec.replace([f"runtime.run_id=bench-{port}-{int(time.time())}"])
    # roles on: this follower is one more launcher (the demo writes its file first)
    config = out / "credentials" / "launcher.json5" if spec.roles else None
    marks_at = [max(1, int(fraction * spec.steps)) for fraction in window]
    marks: list[tuple[int, float, float]] = []
    stop, errors = threading.Event(), []

    def follow() -> None:
        try:
            keys, shapes, inbox = Keys(default_prefix(spec.runtime.run_id)), \
                codec.Shapes.of(spec), Inbox(capacity=64)
            # Zenoh retries a refused connection after 1, 2, 4 s: connect once the world
            # listens, so that this peer is in the mesh before the run starts
            _wait_listening(port, stop)
            with open_session(Endpoints(connect=(listen,), config_file=config)) as session:
                subscriber = session.declare_subscriber(keys.truth, inbox.callback)
                while not stop.is_set() and len(marks) < len(marks_at):
                    message = newest_truth(inbox, shapes)
                    if message is not None and message.step >= marks_at[len(marks)] and (
                            not marks or message.step > marks[-1][0]):
                        marks.append((message.step, time.perf_counter(),
                                      process_cpu(descendants())))
                subscriber.undeclare()
        except Exception as error:  # reported below, the run goes on
            errors.append(error)

    thread = threading.Thread(target=follow, daemon=True)
    thread.start()
    whole_cpu = children_cpu()
    try:
        status = run_demo(spec, out, listen=listen, progress=False, report=False)
    finally:
        stop.set()
        thread.join(15)
    whole_cpu = children_cpu() - whole_cpu
    if status != 0:
        raise RuntimeError(f"the {spec.agents}-agent run failed with status {status} "
                           f"(see {out})")
    summary = json.loads((out / "summary.json").read_text())
    if len(marks) == len(marks_at):
        (step_a, time_a, cpu_a), (step_b, time_b, cpu_b) = marks
        return {"summary": summary, "steps": step_b - step_a, "wall_s": time_b - time_a,
                "cpu_s": cpu_b - cpu_a, "from_step": step_a, "to_step": step_b,
                "whole_run": False}
    print(f"bench runtime: could not follow the {spec.agents}-agent run inside "
          f"({errors[0] if errors else 'it ended first'}); figures of the whole run, "
          "start-up CPU included", file=sys.stderr)
    return {"summary": summary, "steps": spec.steps + 1, "wall_s": summary["wall_time_s"],
            "cpu_s": whole_cpu, "from_step": 0, "to_step": spec.steps, "whole_run": True}


def _case(agents: int, method: str, duration: float, floor_steps: int, floor_warmup: int,
          scratch: Path) -> dict:
    spec = load_spec("fig2", [f"consensus.method={method}"], agents=agents, duration=duration)
    rounds = spec.rounds
    measured = run_sampled(spec, scratch / f"{agents}-{method}")
    summary = measured["summary"]
    whole = (spec.steps + 1) / float(summary["wall_time_s"])
    steps, wall, cpu = measured["steps"], measured["wall_s"], measured["cpu_s"]
    steps_per_s = steps / wall
    sizes = message_sizes(spec)
    floor = bare_loop(spec.graph.out_neighbours, rounds, sizes["edge"], sizes["fix"],
                      sizes["cmd"], steps=floor_steps, warmup=floor_warmup)
    case = {
        "agents": agents,
        "consensus": method,
        "rounds_per_step": rounds,
        "duration_s": duration,
        "steps_measured": [measured["from_step"], measured["to_step"]],
        "measured_over_the_whole_run": measured["whole_run"],
        "world_steps_per_s": rounded(steps_per_s),
        "world_steps_per_s_whole_run": rounded(whole),
        "consensus_rounds_per_s": rounded(steps_per_s * rounds),
        "cpu_ms_per_agent_round": rounded(1e3 * cpu / (steps * rounds * agents)),
        "cpu_s_per_step_all_processes": rounded(cpu / steps),
        "edge_message_bytes": sizes["edge"],
        "fix_message_bytes": sizes["fix"],
        "command_message_bytes": sizes["cmd"],
        "edge_messages_per_step": spec.method.messages_per_step(spec.graph),
        "messages_sent": summary["network"]["sent"],
        "late": summary["network"]["late"],
        "center_spread_at_end": rounded(summary["final"]["center_spread"]),
        "floor": {key: rounded(value) if isinstance(value, float) else value
                  for key, value in floor.items()},
        "fraction_of_floor_steps_per_s": rounded(steps_per_s / floor["steps_per_s"], 3),
    }
    if case["cpu_ms_per_agent_round"] and floor["cpu_ms_per_agent_round"]:
        case["cpu_per_agent_round_over_floor"] = rounded(
            case["cpu_ms_per_agent_round"] / floor["cpu_ms_per_agent_round"], 3)
    return case


def bench_runtime(quick: bool = False, cases: tuple[tuple[int, str], ...] | None = None) -> dict:
    """The figures described in the module docstring, as a dict."""
    cases = cases or (QUICK_CASES if quick else CASES)
    duration = 3.0 if quick else 15.0
    floor_steps, floor_warmup = (30, 5) if quick else (300, 20)
    report: dict = {
        "machine": machine(), "clock": "lockstep", "scenario": "fig2", "quick": quick,
        "floor": "bare Zenoh loop, same processes, graph, rounds and message sizes "
                 "(flowswarm.bench.floor)",
        "cases": {},
    }
    announce = CaseProgress("bench runtime", len(cases) + 2)
    with tempfile.TemporaryDirectory(prefix="flowswarm-bench-") as scratch:
        for agents, method in cases:
            announce(f"{case_name(agents, method)} in lockstep, {duration:g} s, then the "
                     f"bare Zenoh loop ({floor_steps} steps)")
            report["cases"][case_name(agents, method)] = _case(
                agents, method, duration, floor_steps, floor_warmup, Path(scratch))
    announce("Zenoh ping-pong and message cost between two processes")
    edge = message_sizes(load_spec("fig2"))["edge"]
    report["zenoh_ping_pong"] = ping_pong(rounds=300 if quick else 1000, size=edge)
    report["zenoh_message_cost"] = message_cost(count=2000 if quick else 8000, size=edge)
    announce("roles on against off")
    report["roles"] = roles_cost(quick)
    report["targets"] = []
    for (agents, method), least in TARGETS.items():
        case = report["cases"].get(case_name(agents, method))
        measured = None if case is None else case["world_steps_per_s"]
        report["targets"].append({
            "case": case_name(agents, method),
            "world_steps_per_s_at_least": least,
            "world_steps_per_s": measured,
            "floor_steps_per_s": None if case is None else case["floor"]["steps_per_s"],
            "fraction_of_floor": None if case is None else case["fraction_of_floor_steps_per_s"],
            "verdict": verdict(measured, least, at_most=False),
        })
    return report


#: ``(agents, consensus method)`` of the roles comparison (off, then on).
ROLES_CASES = ((12, "pi"), (12, "flooding"))


def roles_cost(quick: bool = False) -> dict:
    """Steps per second with ``[auth] roles`` off and on (mutual TLS, access control, and
    under flooding signed items), lockstep fig2, and what one signature costs: two runs
    of each (one with ``quick``), off-on-on-off, and their means."""
    cases = ((6, "pi"), (6, "flooding")) if quick else ROLES_CASES
    duration = 3.0 if quick else 10.0
    report: dict = {"cases": {}, "signing": signing_cost(200 if quick else 2000)}
    # off, on, on, off: a machine that drifts over the four runs favours neither
    order = (False, True) if quick else (False, True, True, False)
    with tempfile.TemporaryDirectory(prefix="flowswarm-bench-roles-") as scratch:
        for agents, method in cases:
            rates: dict[bool, list[float]] = {False: [], True: []}
            for run, roles in enumerate(order):
                spec = load_spec("fig2", [f"consensus.method={method}",
                                          f"auth.roles={'true' if roles else 'false'}"],
                                 agents=agents, duration=duration)
                measured = run_sampled(spec, Path(scratch) / f"{agents}-{method}-{run}")
                rates[roles].append(measured["steps"] / measured["wall_s"])
            off, on = float(np.mean(rates[False])), float(np.mean(rates[True]))
            report["cases"][case_name(agents, method)] = {
                "world_steps_per_s_roles_off": rounded(off),
                "world_steps_per_s_roles_on": rounded(on),
                "runs_off": [rounded(r) for r in rates[False]],
                "runs_on": [rounded(r) for r in rates[True]],
                "on_over_off": rounded(on / off, 3)}
    return report


def signing_cost(count: int) -> dict:
    """Microseconds to sign one flooding item and to verify one (Ed25519, ``cryptography``),
    and per step of a 12-agent flood: each agent signs 1 item and verifies the 11 others'
    (a relayed copy already verified is not verified again)."""
    from cryptography.hazmat.primitives.asymmetric import ed25519

    from agent.flooding import item_dtype
    from agent.signing import ItemSigner, ItemVerifier

    key = ed25519.Ed25519PrivateKey.generate()
    items = np.zeros(count, dtype=item_dtype(False, signed=True))
    items["step"] = np.arange(count)
    signer = ItemSigner(key, "flowswarm/bench")
    start = time.perf_counter()
    signed = signer.sign(items)
    sign_us = 1e6 * (time.perf_counter() - start) / count
    verifier = ItemVerifier([key.public_key()], "flowswarm/bench")
    start = time.perf_counter()
    valid = verifier.valid(signed)
    verify_us = 1e6 * (time.perf_counter() - start) / count
    if not valid.all():
        raise RuntimeError("signing benchmark: a signature did not verify")
    return {"items": count, "sign_us_per_item": rounded(sign_us),
            "verify_us_per_item": rounded(verify_us),
            "ms_per_agent_step_12_agents": rounded((sign_us + 11 * verify_us) / 1e3),
            "signed_item_bytes": int(items.dtype.itemsize),
            "unsigned_item_bytes": int(item_dtype(False).itemsize)}


def bench(repeat: int = 3, quick: bool = False) -> str:
    """``flowswarm bench runtime``: the report as JSON (each case is one long run, so
    ``repeat`` is not used)."""
    return to_json(bench_runtime(quick=quick))
