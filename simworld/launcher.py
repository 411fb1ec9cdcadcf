"""``flowswarm demo``: the world and N agents (and a viewer) as separate processes here;
``flowswarm agents``: several agent processes of one host, supervised.

Every process is a Zenoh peer on this machine (no router, multicast scouting
off): the world listens on ``--listen`` (a free port by default), every agent
listens on a free port of the same host and connects to the world; gossip
scouting completes the mesh. The demo itself is one more peer: it follows the
run on ``world/truth`` for its progress display, as any outside viewer would.

Ctrl-C, or any child's death, stops every process and says why; on Ctrl-C
the world first writes what the run measured so far (marked incomplete).
Children get ``PR_SET_PDEATHSIG``, so even a killed launcher leaves no orphans.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent import codec
from agent.codec import TruthMessage
from agent.incidents import incidents_text
from agent.keys import Keys, default_prefix
from agent.roles import LAUNCHER, VIEWER, WORLD, agent_role, make_credentials
from agent.spec import RunSpec, dump
from agent.transport import Endpoints, Inbox, for_run, open_session
from simworld.processes import (
    Child,
    exits_within,
    first_death,
    flowswarm_argv,
    free_port,
    host_and_port,
    spawn,
    stop_all,
)
from simworld.progress import ProgressLine
from simworld.rundir import prepare_run_dir, write_atomically
from simworld.summary_text import behind_line, distributed_text
from simworld.truth import build_flow
from simworld.world import ENDPOINTS_FILE

#: Seconds the viewer peer gets to finish after the run, and more when it saves a file.
VIEWER_GRACE = 15.0
VIEWER_SAVE_GRACE = 60.0
#: Seconds the world gets to write its outputs after an interrupt.
WORLD_GRACE = 20.0


@dataclass(frozen=True)
class Viewer:
    """The viewer peer to start: its extra ``flowswarm viz`` arguments and a description."""

    arguments: tuple[str, ...]
    saves: bool
    where: str


class _Signals:
    """SIGINT/SIGTERM noted (not raised) while the launcher runs, restored after."""

    def __init__(self) -> None:
        self.seen = False

    def __enter__(self) -> _Signals:
        self.previous = {s: signal.signal(s, self._note) for s in (signal.SIGINT,
                                                                    signal.SIGTERM)}
        return self

    def _note(self, *_args) -> None:
        self.seen = True

    def __exit__(self, *_exc) -> None:
        for signum, handler in self.previous.items():
            signal.signal(signum, handler)


def run_demo(spec: RunSpec, out: Path, listen: str | None = None, progress: bool = True,
             report: bool = True, viewer: Viewer | None = None,
             log_options: Sequence[str] = ()) -> int:
    """Launch world + agents (+ the viewer peer), follow the run, return a status.

    ``log_options`` (``--log-level``, ``--log-format``) go to every process.
    """
    build_flow(spec)  # refuse a flow the vehicles cannot fly in before anything starts
    if listen is not None and listen.startswith("tls/") != spec.roles:
        raise ValueError(f"--listen {listen}: with [auth] roles = true the demo's endpoints are "
                         "tls/, otherwise tcp/")
    if not spec.method.in_processes:
        raise ValueError("consensus.method = centralized is a baseline of flowswarm sim; "
                         "the processes run pi, ratio, finite_time or flooding")
    if spec.runtime.run_id == "run":
        spec = spec.replace([f"runtime.run_id=demo-{free_port()}-{int(time.time())}"])
    note = prepare_run_dir(out, spec.runtime.run_id, for_world=True)
    if note:
        print(f"flowswarm demo: {note}", file=sys.stderr)
    # without a fixed endpoint the world takes a free port itself and says which (a port
    # picked here could be taken by another process before the world binds it)
    host = host_and_port(listen)[0] if listen else "127.0.0.1"
    run_file = out / "run.toml"
    write_atomically(run_file, dump(spec))
    children: list[Child] = []
    with _Signals() as signals:
        try:
            status, reason = _launch_and_follow(spec, out, run_file, listen, host, viewer,
                                                progress, children, lambda: signals.seen,
                                                list(log_options))
        finally:
            stop_all(children)
    if status != 0:
        print(f"flowswarm demo: {reason}", file=sys.stderr)
        summary_path = out / "summary.json"
        if summary_path.exists():
            try:
                incidents = json.loads(summary_path.read_text()).get("incidents", [])
            except (OSError, ValueError):
                incidents = []
            print(incidents_text(incidents), end="", file=sys.stderr)
        if status == 130 and (out / "summary.json").exists():
            print(f"flowswarm demo: the world wrote what the run measured so far to {out} "
                  "(summary.json says \"complete\": false)", file=sys.stderr)
        return status
    summary_path = out / "summary.json"
    if report and summary_path.exists():
        print(distributed_text(json.loads(summary_path.read_text()), out))
    return 0


def _launch_and_follow(spec: RunSpec, out: Path, run_file: Path, listen: str | None,
                       host: str, viewer: Viewer | None, progress: bool, children: list[Child],
                       interrupted, log_options: list[str]) -> tuple[int, str]:
    """Start the world, then the agents and the viewer once it listens; follow the run."""
    wait = ["--wait-for-viewer", str(VIEWER_GRACE)] if viewer is not None else []
    roles = _RoleFiles.made_for(spec, out)
    children.append(spawn("world", flowswarm_argv(
        "world", "--scenario", str(run_file), "--out", str(out),
        "--listen", listen or f"{roles.scheme}/{host}:0", "--quiet", *wait,
        *roles.option(WORLD), *log_options), out / "world.log"))
    try:
        listen = listen or _world_endpoint(children[0], out, f"{roles.scheme}/{host}:",
                                           interrupted)
    except RuntimeError as error:
        return (130, "interrupted") if interrupted() else (1, str(error))
    for k in range(spec.agents):
        children.append(spawn(f"agent {k}", flowswarm_argv(
            "agent", "--id", str(k), "--scenario", str(run_file),
            "--listen", f"{roles.scheme}/{host}:0", "--connect", listen,
            *roles.option(agent_role(k)), *log_options),
            out / f"agent-{k}.log", role="agent"))
    if viewer is not None:
        children.append(_start_viewer(viewer, run_file, out, f"{roles.scheme}/{host}", listen,
                                      [*roles.option(VIEWER), *log_options]))
    status, reason = _follow(spec, children, listen, progress, interrupted,
                             roles.config(LAUNCHER))
    if status == 130:
        _let_world_finish(children[0])
    elif viewer is not None and status == 0:  # after a failure, stop everything now
        wait_for_viewer(children[-1], viewer, out)
    return status, reason


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return "unknown"


@dataclass(frozen=True)
class _RoleFiles:
    """With ``[auth] roles = true``: the run's credentials in ``OUT/credentials``, made
    before the world starts, and ``tls/`` endpoints; otherwise nothing and ``tcp/``."""

    directory: Path | None

    @classmethod
    def made_for(cls, spec: RunSpec, out: Path) -> _RoleFiles:
        if not spec.roles:
            return cls(None)
        prefix = default_prefix(spec.runtime.run_id)
        made = make_credentials(out / "credentials", spec.agents, prefix)
        # every role is made and no process needs the CA's key: it does not stay behind
        made.ca_key.unlink()
        made.ca_key.parent.rmdir()
        print(f"flowswarm demo: roles on: one certificate per process in {made.directory} "
              "(tls/ endpoints, Zenoh access control; the CA's key deleted)", file=sys.stderr)
        return cls(made.directory)

    @property
    def scheme(self) -> str:
        return "tcp" if self.directory is None else "tls"

    def config(self, role: str) -> Path | None:
        return None if self.directory is None else self.directory / f"{role}.json5"

    def option(self, role: str) -> list[str]:
        config = self.config(role)
        return [] if config is None else ["--zenoh-config", str(config)]


def _world_endpoint(world: Child, out: Path, start: str, interrupted) -> str:
    """The endpoint the world listens on (the first that begins with ``start``), once it
    has written it (``world.endpoints``)."""
    path = out / ENDPOINTS_FILE
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        if interrupted():
            raise RuntimeError("interrupted")
        if path.exists():
            found = [e for e in json.loads(path.read_text()) if e.startswith(start)]
            if found:
                return found[0]
        if world.process.poll() is not None:
            raise RuntimeError(f"the world exited with status {world.process.poll()} before it "
                               f"listened: {world.tail()}")
        time.sleep(0.05)
    raise RuntimeError(f"the world did not say where it listens within 60 s: {world.tail()}")


def _start_viewer(viewer: Viewer, run_file: Path, out: Path, host: str, listen: str,
                  log_options: list[str]) -> Child:
    """The viewer peer; ``host`` is ``<scheme>/<address>``."""
    child = spawn("viz", flowswarm_argv(
        "viz", "--scenario", str(run_file), "--out", str(out), "--listen", f"{host}:0",
        "--connect", listen, *viewer.arguments, *log_options), out / "viz.log", role="viewer")
    print(f"flowswarm demo: Rerun viewer peer started ({viewer.where}); its log is "
          f"{out / 'viz.log'} (it runs at the lowest CPU priority and drops frames rather "
          "than slow the swarm)", file=sys.stderr)
    return child


def _let_world_finish(world: Child) -> None:
    """Interrupted: the world writes what it has (it got SIGTERM), then everyone stops."""
    if world.process.poll() is None:
        world.process.send_signal(signal.SIGTERM)
    exits_within(world.process, WORLD_GRACE)


def wait_for_viewer(child: Child, viewer: Viewer, out: Path) -> None:
    """Give the viewer peer time to finish after the run, and say so if it did not.

    It stops by itself when the world says stop. At the lowest CPU priority on
    a busy machine it can lag far behind; when it is writing the recording it
    gets up to a minute more, since that file is what it is for.
    """
    waited = VIEWER_GRACE
    if not exits_within(child.process, VIEWER_GRACE) and viewer.saves:
        print(f"flowswarm demo: the viewer is still writing its recording (lowest CPU "
              f"priority); waiting up to {VIEWER_SAVE_GRACE:.0f} s more", file=sys.stderr)
        waited += VIEWER_SAVE_GRACE
        exits_within(child.process, VIEWER_SAVE_GRACE)
    code = child.process.poll()
    if code is None:
        incomplete = "its recording may be incomplete; " if viewer.saves else ""
        print(f"flowswarm demo: stopped the viewer, which had not finished {waited:g} s after "
              f"the run (it runs at the lowest CPU priority; the machine was busy); "
              f"{incomplete}its log is {out / 'viz.log'}", file=sys.stderr)
    elif code != 0:
        print(f"flowswarm demo: the viewer exited with {code}: {child.tail()}",
              file=sys.stderr)


def _follow(spec: RunSpec, children: list[Child], listen: str, progress: bool,
            interrupted, config: Path | None = None) -> tuple[int, str]:
    """Watch the run until the world exits; ``(status, reason)``.

    Also carries out the fault plan's crashes: agent k is killed (SIGKILL) when
    simulated time reaches ``at`` and started again at ``restart``.
    """
    world, agents = children[0], children[1: 1 + spec.agents]
    crashes = list(spec.faults.crashes)
    keys = Keys(default_prefix(spec.runtime.run_id))
    inbox = Inbox(capacity=64)
    line = ProgressLine(f"demo {spec.scenario}") if progress else None
    shapes = codec.Shapes.of(spec)
    endpoints = for_run(Endpoints(connect=(listen,), config_file=config), spec, LAUNCHER)
    with open_session(endpoints) as session:
        subscriber = session.declare_subscriber(keys.truth, inbox.callback)
        try:
            while True:
                if interrupted():
                    return 130, "interrupted; stopped every process"
                code = world.process.poll()
                if code is not None:
                    if code == 0:
                        for child in agents:
                            exits_within(child.process, 15.0)
                        return 0, "done"
                    if code < 0:  # killed by a signal: a status a shell would show as 128+n
                        name = _signal_name(-code)
                        return 1, (f"the world was killed by signal {-code} ({name}) before "
                                   f"the run ended; stopped every process. {world.tail()}")
                    return code, f"the world exited with status {code}: {world.tail()}"
                dead = first_death(agents)
                if dead is not None:
                    return 1, (f"{dead.name} exited with status {dead.process.poll()} before "
                               f"the run ended; stopped every process. Its log ({dead.log}): "
                               f"{dead.tail()}")
                message = newest_truth(inbox, shapes)
                if message is not None:
                    carry_out_crashes(crashes, children, message.t)
                    if line is not None:
                        spread = float(np.max(np.abs(message.centres - message.centres.mean())))
                        line(message.step, spec.steps, {"t": message.t, "spread": spread})
        finally:
            subscriber.undeclare()


def newest_truth(inbox: Inbox, shapes: codec.Shapes) -> TruthMessage | None:
    """The newest well-formed truth message waiting (up to 0.1 s for one), or ``None``.

    Older ones are skipped: a launcher that fell behind acts on the time the
    world has reached, so a crash is carried out (and reported) at that time.
    """
    items = inbox.take(0.1)
    for _, payload in reversed(items):
        try:
            return codec.decode(payload, "truth", "world", shapes)
        except codec.WireError:
            continue
    return None


def carry_out_crashes(crashes: list, children: list[Child], sim_time: float) -> None:
    """Kill and restart agents as the fault plan's ``crashes`` say, at the time reached."""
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
            children[index] = child.restart()
            crashes.remove(crash)
            print(f"flowswarm demo: restarted {child.name} at t={sim_time:.1f} s",
                  file=sys.stderr)


def run_agents(ids: list[int], arguments: list[str], log_dir: Path,
               credentials: Path | None = None) -> int:
    """``flowswarm agents``: start agents ``ids`` here, each its own process; supervise them.

    The demo's rules: every child dies with the supervisor, and the first one
    that exits with an error stops the rest and is reported with the end of
    its log. Returns 0 when every agent ended because the world said stop.
    With ``credentials`` (roles on), agent k takes ``credentials/agent-<k>.json5``.
    """
    roles = _RoleFiles(credentials)
    for k in ids:
        config = roles.config(agent_role(k))
        if config is None:
            continue
        for path in (config, config.with_name(f"{agent_role(k)}.signing.key")):
            if not path.is_file():
                raise ValueError(f"{path} does not exist (flowswarm credentials makes one per "
                                 "agent)")
    log_dir.mkdir(parents=True, exist_ok=True)
    # agents of their own host: nothing to yield to, they keep the launcher's priority
    children = [spawn(f"agent {k}", flowswarm_argv("agent", "--id", str(k), *arguments,
                                                   *roles.option(agent_role(k))),
                      log_dir / f"agent-{k}.log") for k in ids]
    print(f"flowswarm agents: started agents {ids} (logs in {log_dir})", file=sys.stderr)
    with _Signals() as signals:
        try:
            while True:
                if signals.seen:
                    print("flowswarm agents: interrupted; stopped every agent", file=sys.stderr)
                    return 130
                dead = first_death(children)
                if dead is not None:
                    print(f"flowswarm agents: {dead.name} exited with status "
                          f"{dead.process.poll()}; stopped the others. Its log ({dead.log}): "
                          f"{dead.tail()}", file=sys.stderr)
                    return 1
                if all(child.process.poll() == 0 for child in children):
                    print(f"flowswarm agents: agents {ids} finished", file=sys.stderr)
                    return 0
                time.sleep(0.2)
        finally:
            stop_all(children)


__all__ = ["Viewer", "behind_line", "run_agents", "run_demo"]
