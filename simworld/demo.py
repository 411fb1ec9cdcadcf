"""``flowswarm demo``: the world and N agents as separate OS processes on this machine.

Every process is a Zenoh peer on 127.0.0.1 (no router, multicast scouting
off): the world listens on ``--listen`` (a free port by default), every agent
listens on a free port of the same host and connects to the world; gossip
scouting completes the mesh. The launcher itself is one more peer: it
connects to the world's endpoint and follows the run on ``world/truth`` for
its progress display, as any outside viewer would.

Ctrl-C, or any child's death, stops every process and says why. Children get
``PR_SET_PDEATHSIG`` so that even a killed launcher leaves no orphans.
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent import codec
from agent.errors import ConfigError
from agent.keys import Keys, default_prefix
from agent.runconfig import RunConfig, dump
from agent.transport import Endpoints, Inbox, check_endpoint, for_run, open_session
from simworld.progress import ProgressLine
from simworld.scenario import build_scenario

_PR_SET_PDEATHSIG = 1
#: Seconds the viewer peer gets to finish after the run, and more when it saves a file.
VIEWER_GRACE = 15.0
VIEWER_SAVE_GRACE = 60.0


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as probe:
        probe.bind((host, 0))
        return probe.getsockname()[1]


def _host_and_port(endpoint: str) -> tuple[str, str]:
    """``tcp/[::1]:7447`` -> ``("::1", "7447")`` (the port as written, maybe empty)."""
    address = check_endpoint(endpoint).partition("/")[2]
    host, _, port = address.rpartition(":") if ":" in address else (address, "", "")
    return host.strip("[]"), port


def endpoint_host(endpoint: str) -> str:
    """``tcp/127.0.0.1:7447`` -> ``127.0.0.1``."""
    return _host_and_port(endpoint)[0]


@dataclass
class Child:
    name: str
    process: subprocess.Popen
    log: Path
    argv: list[str]
    crashed: bool = False  # killed on purpose by a fault plan

    def tail(self, lines: int = 3) -> str:
        try:
            text = self.log.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return " | ".join(text[-lines:])


def _lowest_priority_dying_with_parent() -> None:  # the viewer: the swarm comes first
    _die_with_parent()
    os.nice(19)


def _spawn(name: str, argv: list[str], log: Path, background: bool = False) -> Child:
    handle = open(log, "ab")  # noqa: SIM115 - the child owns it until it exits
    process = subprocess.Popen(
        argv, stdin=subprocess.DEVNULL, stdout=handle, stderr=subprocess.STDOUT,
        preexec_fn=_lowest_priority_dying_with_parent if background else _die_with_parent,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    handle.close()
    return Child(name, process, log, argv)


def stop_all(children: list[Child], grace: float = 5.0) -> None:
    """SIGTERM every live child, then SIGKILL what is left after ``grace`` seconds."""
    for child in children:
        if child.process.poll() is None:
            child.process.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace
    for child in children:
        remaining = max(0.0, deadline - time.monotonic())
        try:
            child.process.wait(remaining)
        except subprocess.TimeoutExpired:
            child.process.kill()
            child.process.wait()


def run_demo(
    config: RunConfig,
    out: Path,
    listen: str | None = None,
    progress: bool = True,
    report: bool = True,
    rerun: tuple[str, str | None] = ("off", None),
) -> int:
    """Launch world + agents (+ the Rerun viewer peer), follow the run, return a status.

    ``progress`` shows a live line; ``report`` prints the final summary;
    ``rerun`` is the viewer's ``(mode, target)`` (``("off", None)``: no viewer).
    """
    build_scenario(config)  # refuse a bad run before anything starts
    out.mkdir(parents=True, exist_ok=True)
    if listen is None:
        listen = f"tcp/127.0.0.1:{free_port()}"
    host = endpoint_host(listen)
    if config["runtime"]["run_id"] == "run":
        config["runtime"]["run_id"] = f"demo-{os.getpid()}-{int(time.time())}"
    run_file = out / "run.toml"
    run_file.write_text(dump(config))
    python = sys.executable
    children: list[Child] = []
    interrupted = False

    def on_signal(signum, _frame) -> None:
        nonlocal interrupted
        interrupted = True

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        children.append(_spawn("world", [
            python, "-m", "simworld.cli", "world", "--scenario", str(run_file), "--out", str(out),
            "--listen", listen,
        ], out / "world.log"))
        for k in range(config.agents):
            children.append(_spawn(f"agent {k}", [
                python, "-m", "agent", "--id", str(k), "--scenario", str(run_file),
                "--listen", f"tcp/{host}:0", "--connect", listen,
            ], out / f"agent-{k}.log"))
        viewer = None
        mode, target = rerun
        if mode != "off":
            viewer = _spawn("viz", [
                python, "-m", "simworld.cli", "viz", "--scenario", str(run_file), "--out", str(out),
                "--listen", f"tcp/{host}:0", "--connect", listen, "--rerun", mode,
                *([target] if target else []),
            ], out / "viz.log", background=True)
            children.append(viewer)
            where = target if mode == "save" else mode
            if mode == "serve":
                where = _viewer_url(target) or f"see {out / 'viz.log'} for the URL"
            print(f"flowswarm demo: Rerun viewer peer started ({mode}: {where}); "
                  f"its log is {out / 'viz.log'} (it runs at the lowest CPU priority and drops "
                  "frames rather than slow the swarm)", file=sys.stderr)
        status, reason = _follow(config, children, listen, progress, lambda: interrupted)
        if viewer is not None and status == 0:  # after a failure, stop everything now
            _wait_for_viewer(viewer, mode, out)
    finally:
        stop_all(children)
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    if status != 0:
        print(f"flowswarm demo: {reason}", file=sys.stderr)
        return status
    summary_path = out / "summary.json"
    if report and summary_path.exists():
        _print_summary(json.loads(summary_path.read_text()), out)
    return 0


def _exits_within(process: subprocess.Popen, seconds: float) -> bool:
    try:
        process.wait(seconds)
        return True
    except subprocess.TimeoutExpired:
        return False


def _wait_for_viewer(viewer: Child, mode: str, out: Path) -> None:
    """Give the viewer peer time to finish after the run, and say so if it did not.

    It stops by itself when the world says stop. At the lowest CPU priority on
    a busy machine it can lag far behind; when it is writing the recording
    (``save``) it gets up to a minute more, since that file is what it is for.
    """
    waited = VIEWER_GRACE
    if not _exits_within(viewer.process, VIEWER_GRACE) and mode == "save":
        print(f"flowswarm demo: the viewer is still writing {out / 'recording.rrd'} "
              f"(lowest CPU priority); waiting up to {VIEWER_SAVE_GRACE:.0f} s more",
              file=sys.stderr)
        waited += VIEWER_SAVE_GRACE
        _exits_within(viewer.process, VIEWER_SAVE_GRACE)
    code = viewer.process.poll()
    if code is None:
        incomplete = "its recording may be incomplete; " if mode == "save" else ""
        print(f"flowswarm demo: stopped the viewer, which had not finished "
              f"{waited:g} s after the run (it runs at the lowest CPU priority; "
              f"the machine was busy); {incomplete}its log is {out / 'viz.log'}",
              file=sys.stderr)
    elif code != 0:
        print(f"flowswarm demo: the viewer exited with {code}: {viewer.tail()}",
              file=sys.stderr)


def _follow(config, children, listen, progress, interrupted) -> tuple[int, str]:
    """Watch the run until the world exits; (status, reason).

    Also carries out the fault plan's crashes: agent k is killed (SIGKILL) when
    simulated time reaches ``at`` and started again at ``restart``.
    """
    from agent.plan import plan_swarm

    world = children[0]
    crashes = list(plan_swarm(config).faults.crashes)
    keys = Keys(default_prefix(config["runtime"]["run_id"]))
    inbox = Inbox(capacity=64)
    steps = config.steps
    line = ProgressLine(f"demo {config['run']['scenario']}") if progress else None
    shapes = codec.Shapes(1, 1, config.agents, 1)
    omega0 = float(config["formation"]["omega0"])
    with open_session(for_run(Endpoints(connect=(listen,)), config)) as session:
        subscriber = session.declare_subscriber(keys.truth, inbox.callback)
        while True:
            if interrupted():
                return 130, "interrupted; stopped every process"
            code = world.process.poll()
            if code is not None:
                if code == 0:
                    deadline = time.monotonic() + 15.0
                    for child in children[1 : 1 + config.agents]:
                        try:
                            child.process.wait(max(0.0, deadline - time.monotonic()))
                        except subprocess.TimeoutExpired:
                            pass
                    return 0, "done"
                return code, f"the world exited with status {code}: {world.tail()}"
            for child in children[1 : 1 + config.agents]:
                code = child.process.poll()
                # status 0 means the world told it to stop: the world is finishing
                if code is not None and code != 0 and not child.crashed:
                    return 1, (
                        f"{child.name} exited with status {code} before the run ended; "
                        f"stopped every process. Its log ({child.log}): {child.tail()}"
                    )
            message = _newest_truth(inbox, shapes)
            if message is not None:
                _carry_out_crashes(crashes, children, message["t"])
                if line is None:
                    continue
                centres = message["centres"]
                spread = float(np.max(np.abs(centres - centres.mean())))
                line(message["step"], steps, {"t": message["t"], "spread": spread,
                                              "radius": 1.0 / abs(omega0)})
        subscriber.undeclare()


def _viewer_url(target: str | None) -> str | None:
    """The web viewer's URL for ``--rerun serve [GRPC[:WEB]]`` when both ports are fixed."""
    from viz.sinks import DEFAULT_GRPC_PORT, DEFAULT_WEB_PORT

    grpc, web = DEFAULT_GRPC_PORT, DEFAULT_WEB_PORT
    if target:
        first, _, second = target.partition(":")
        grpc, web = int(first), int(second) if second else DEFAULT_WEB_PORT
    if not grpc or not web:
        return None
    return f"http://127.0.0.1:{web}/?url=rerun%2Bhttp://127.0.0.1:{grpc}/proxy"


def _newest_truth(inbox: Inbox, shapes: codec.Shapes) -> dict | None:
    """The newest well-formed truth message waiting (up to 0.1 s for one), or ``None``.

    Older ones are skipped: a launcher that fell behind acts on the time the
    world has reached, so a crash is carried out (and reported) at that time.
    """
    first = inbox.get(0.1)
    if first is None:
        return None
    for _, payload in reversed([first, *inbox.drain()]):
        try:
            return codec.decode(payload, "truth", "world", shapes)
        except codec.WireError:
            continue
    return None


def _carry_out_crashes(crashes: list, children: list[Child], sim_time: float) -> None:
    for crash in list(crashes):
        index = 1 + crash.agent
        child = children[index]
        if not child.crashed and sim_time >= crash.at:
            child.crashed = True
            child.process.kill()
            child.process.wait()
            print(f"flowswarm demo: killed {child.name} at t={sim_time:.1f} s (fault plan)",
                  file=sys.stderr)
            if crash.restart is None:
                crashes.remove(crash)
        elif child.crashed and crash.restart is not None and sim_time >= crash.restart:
            children[index] = _spawn(child.name, child.argv, child.log)
            crashes.remove(crash)
            print(f"flowswarm demo: restarted {child.name} at t={sim_time:.1f} s",
                  file=sys.stderr)


def _print_summary(summary: dict, out: Path) -> None:
    final, network = summary["final"], summary.get("network", {})
    coef = final["coef_rmse"]
    ratio = summary["ratios"]["coef_rmse_worst"]
    print(
        f"{summary['scenario']} ({summary['mode']}, {summary.get('clock')}): "
        f"N={summary['agents']} T={summary['duration']:g}s\n"
        f"  centre spread {final['center_spread']:.4g}, radius error {final['radius_error']:.4g}\n"
        f"  coef RMSE worst agent {max(coef) if coef else float('nan'):.4g}, ratio to "
        f"centralized {ratio if ratio is not None else float('nan'):.4g}\n"
        f"  network: sent {network.get('sent')}, received {network.get('received')}, "
        f"late {network.get('late')}, missing {network.get('missing')}, "
        f"rejected {network.get('rejected')}, dropped {network.get('dropped')}\n"
        f"{_behind(summary)}"
        f"  run directory {out} (summary.json, timeseries.npz, one log per process)"
    )


def _behind(summary: dict) -> str:
    """A line saying how far realtime agents fell behind, or nothing if they kept up."""
    network = summary.get("network", {})
    skipped, done = network.get("skipped_step_fraction"), network.get("rounds_done_per_step")
    if not network.get("skipped_steps") and not network.get("rounds_cut"):
        return ""
    line = (f"  behind: the agents skipped {100 * skipped:.1f} % of the steps (their fixes "
            f"folded in) and ran {done:.1f} consensus rounds per step on average")
    if skipped > 0.05 or done < 5:
        line += "; this machine does not keep up with this speed: lower --speed"
        if summary.get("config", {}).get("consensus", {}).get("method") == "pi":
            line += (" (or use --set consensus.method=ratio, which tolerates cut rounds "
                     "far better than the PI consensus)")
    return line + "\n"


def check_listen(listen: str | None) -> str | None:
    """Refuse a ``--listen`` the demo cannot use, before any process starts.

    A numeric address is bound for a moment (nothing is sent): an address that
    is not this machine's, or a port in use, is then one clear error instead of
    every child failing to open its session.
    """
    if listen is None:
        return None
    if not listen.startswith("tcp/"):
        raise ConfigError(f"--listen for the demo must be a tcp endpoint, got {listen!r}")
    host, port_text = _host_and_port(listen)
    if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        # port 0 too: the agents must be told the world's port, so it must be fixed
        raise ConfigError(f"--listen {listen}: expected tcp/ADDRESS:PORT with a port in "
                          "[1, 65535], like tcp/0.0.0.0:7447 (leave --listen out for a "
                          "free port on 127.0.0.1)")
    try:
        family = socket.getaddrinfo(host, None, flags=socket.AI_NUMERICHOST)[0][0]
    except (socket.gaierror, UnicodeError):
        return listen  # a host name: Zenoh resolves it and says what is wrong
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, int(port_text)))
        except OSError as error:
            raise ConfigError(
                f"--listen {listen}: cannot listen there on this machine ({error.strerror}); "
                "give an address of this machine and a free port, e.g. tcp/0.0.0.0:7447"
            ) from None
    return listen
