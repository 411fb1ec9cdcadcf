"""The swarm on several "machines": three network namespaces joined by a bridge.

The world runs in namespace W, agents 0-2 in namespace A and agents 3-5 in
namespace B; each namespace has its own address on one TEST-NET-1 segment
(192.0.2.0/24, which exists only inside the namespaces this test creates) and
reaches the others only over veth links to a bridge in a fourth namespace.
The processes are launched exactly as README "On several machines" says:
the world listens on its host's address, every agent listens on its own host's
address (port 0) and connects to the world; gossip scouting completes the mesh
across the namespaces. A fault-free lockstep run must reproduce ``flowswarm
sim`` on the same options.

Needs root (CAP_SYS_ADMIN and CAP_NET_ADMIN) and iproute2; skipped otherwise.
"""

from __future__ import annotations

import ctypes
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import REPO, environment

pytestmark = pytest.mark.processes

AGENTS = 6
DURATION = 6.0
SEED = 2
PORT = 7447
WORLD_TIMEOUT = 150.0  # the run takes ~15 s; the whole test stays bounded
SUBNET = "192.0.2"  # TEST-NET-1, only ever inside our own namespaces
HOSTS = {"w": f"{SUBNET}.1", "a": f"{SUBNET}.2", "b": f"{SUBNET}.3"}
AGENT_HOST = {k: ("a" if k < 3 else "b") for k in range(AGENTS)}

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # in the child between fork and exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except OSError:
        pass


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    result = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)
    if check and result.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {result.stderr.strip()}")
    return result


class Namespaces:
    """Namespaces ``fs-<role>-<pid>`` for w, a, b and the bridge ``br``."""

    def __init__(self) -> None:
        pid = os.getpid()
        self.names = {role: f"fs-{role}-{pid}" for role in ("w", "a", "b", "br")}
        self.created: list[str] = []

    def __getitem__(self, role: str) -> str:
        return self.names[role]

    def exec(self, role: str, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.names[role], *argv]

    def add_all(self) -> None:
        for name in self.names.values():
            _ip("netns", "add", name)
            self.created.append(name)

    def wire(self) -> None:
        """A bridge in ``br``; one veth per host (``eth0`` inside, ``p-<role>`` on the bridge)."""
        br = self.names["br"]
        _ip("-n", br, "link", "set", "lo", "up")
        _ip("-n", br, "link", "add", "br0", "type", "bridge")
        _ip("-n", br, "link", "set", "br0", "up")
        for role, address in HOSTS.items():
            ns = self.names[role]
            # created inside the bridge namespace, the peer moved straight into the host:
            # nothing ever appears in the machine's own namespace
            _ip("-n", br, "link", "add", f"p-{role}", "type", "veth", "peer", "name", "eth0",
                "netns", ns)
            _ip("-n", br, "link", "set", f"p-{role}", "master", "br0", "up")
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "addr", "add", f"{address}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")

    def pids(self) -> list[int]:
        found: list[int] = []
        for name in self.created:
            result = _ip("netns", "pids", name, check=False)
            found.extend(int(p) for p in result.stdout.split() if p.isdigit())
        return found

    def destroy(self) -> list[str]:
        """Kill whatever still runs inside our namespaces, then delete them; returns leftovers."""
        for pid in self.pids():
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + 10
        while self.pids() and time.monotonic() < deadline:
            time.sleep(0.05)
        # deleting a namespace deletes its end of every veth, hence the links too
        for name in reversed(self.created):
            _ip("netns", "del", name, check=False)
        listed = _ip("netns", "list", check=False).stdout
        return [name for name in self.created if name in listed.split()]


@pytest.fixture
def namespaces():
    if sys.platform != "linux":
        pytest.skip("network namespaces need Linux")
    if os.geteuid() != 0:
        pytest.skip("needs root: the test creates network namespaces, veth links and a bridge")
    if shutil.which("ip") is None:
        pytest.skip("needs iproute2 (`ip`): apt-get install -y iproute2")
    spaces = Namespaces()
    try:
        try:
            spaces.add_all()
        except (RuntimeError, subprocess.TimeoutExpired) as error:
            pytest.skip(f"cannot create network namespaces (no CAP_SYS_ADMIN?): {error}")
        try:
            spaces.wire()
        except (RuntimeError, subprocess.TimeoutExpired) as error:
            pytest.skip(f"cannot create a bridge and veth links (no CAP_NET_ADMIN?): {error}")
        yield spaces
    finally:
        leftovers = spaces.destroy()
        assert not leftovers, f"namespaces left behind: {leftovers}"


class Processes:
    """Every process the test starts; all killed at teardown, whatever happened."""

    def __init__(self) -> None:
        self.started: list[tuple[str, subprocess.Popen, Path]] = []

    def start(self, name: str, argv: list[str], log: Path) -> subprocess.Popen:
        with open(log, "wb") as handle:
            process = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=handle, stderr=subprocess.STDOUT,
                env={**environment(), "PYTHONUNBUFFERED": "1"}, cwd=REPO,
                start_new_session=True, preexec_fn=_die_with_parent,
            )
        self.started.append((name, process, log))
        return process

    def kill_all(self) -> None:
        for _, process, _ in self.started:
            if process.poll() is None:
                try:
                    os.killpg(process.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        for _, process, _ in self.started:
            try:
                process.wait(10)
            except subprocess.TimeoutExpired:
                pass


@pytest.fixture
def processes(namespaces):  # torn down before the namespaces go
    procs = Processes()
    try:
        yield procs
    finally:
        procs.kill_all()


def _tail(log: Path, lines: int = 15) -> str:
    try:
        return "\n".join(log.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


_SERVER = """
import socket, sys
s = socket.socket()
s.bind((sys.argv[1], 0))
s.listen(4)
s.settimeout(15)
print(s.getsockname()[1], flush=True)
for _ in range(int(sys.argv[2])):
    c, _ = s.accept()
    c.sendall(b"ok")
    c.close()
"""

_CLIENT = """
import socket, sys, time
deadline = time.monotonic() + 10
while True:
    try:
        with socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=2) as c:
            assert c.recv(2) == b"ok"
        break
    except OSError:
        if time.monotonic() > deadline:
            raise
        time.sleep(0.1)
"""


def _check_connectivity(spaces: Namespaces, processes: Processes, tmp: Path) -> None:
    """TCP from every host to every other host's address, each bounded by a timeout."""
    for server in HOSTS:
        clients = [role for role in HOSTS if role != server]
        log = tmp / f"tcp-server-{server}.log"
        listener = processes.start(
            f"tcp server {server}",
            spaces.exec(server, [sys.executable, "-c", _SERVER, HOSTS[server],
                                 str(len(clients))]),
            log,
        )
        deadline = time.monotonic() + 10
        while not log.read_text().strip():
            assert listener.poll() is None, f"listener in {server} died: {_tail(log)}"
            assert time.monotonic() < deadline, f"no TCP listener in namespace {server}"
            time.sleep(0.02)
        port = log.read_text().split()[0]
        for client in clients:
            result = subprocess.run(
                spaces.exec(client, [sys.executable, "-c", _CLIENT, HOSTS[server], port]),
                capture_output=True, text=True, timeout=20,
            )
            assert result.returncode == 0, (
                f"no TCP from namespace {client} to {HOSTS[server]} in {server}: "
                f"{result.stderr[-800:]}"
            )
        assert listener.wait(20) == 0, _tail(log)


def _flowswarm(*args: str) -> list[str]:
    return [sys.executable, "-m", "flowswarm", *args]


def _run_and_compare(spaces: Namespaces, processes: Processes, tmp_path: Path,
                     world: tuple[str, list[str]], agent_groups: list[tuple[str, str, list[str]]],
                     ) -> dict:
    """Start the world and the ``flowswarm agents`` supervisors, wait for the end, and
    check the run against ``flowswarm sim`` on the same options; returns the summary."""
    run_id = f"mh-{os.getpid()}-{len(processes.started)}"
    options = ["--scenario", "fig2", "--agents", str(AGENTS), "--duration", str(DURATION),
               "--seed", str(SEED), "--set", f"runtime.run_id={run_id}",
               "--set", "output.metrics_every=1"]  # every step compared
    multi = tmp_path / "multi"
    logs = tmp_path / "logs"
    logs.mkdir(exist_ok=True)
    started = time.monotonic()
    world_host, world_args = world
    world_process = processes.start("world", spaces.exec(world_host, _flowswarm(
        "world", *options, *world_args, "--out", str(multi), "--quiet")), logs / "world.log")
    supervisors = {
        host: processes.start(f"agents on {host}", spaces.exec(host, _flowswarm(
            "agents", "--ids", ids, *options, *args, "--log-dir", str(logs / host))),
            logs / f"agents-{host}.log")
        for host, ids, args in agent_groups
    }
    deadline = started + WORLD_TIMEOUT
    while world_process.poll() is None:
        if time.monotonic() > deadline:
            pytest.fail(f"the world did not finish within {WORLD_TIMEOUT:.0f} s:\n"
                        f"{_tail(logs / 'world.log')}")
        for host, supervisor in supervisors.items():
            code = supervisor.poll()
            if code is not None and code != 0:
                pytest.fail(f"the agents on {host} stopped with status {code}:\n"
                            f"{_tail(logs / f'agents-{host}.log')}")
        time.sleep(0.1)
    assert world_process.returncode == 0, f"world failed:\n{_tail(logs / 'world.log', 40)}"
    assert re.search(r"listening on tcp/|is a Zenoh client", (logs / "world.log").read_text())
    for host, supervisor in supervisors.items():
        try:
            code = supervisor.wait(30)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the agents on {host} did not stop after the world:\n"
                        f"{_tail(logs / f'agents-{host}.log')}")
        assert code == 0, f"agents on {host} exited {code}:\n{_tail(logs / f'agents-{host}.log')}"
        assert "finished" in (logs / f"agents-{host}.log").read_text()
    assert time.monotonic() - started < WORLD_TIMEOUT

    sim = subprocess.run(
        _flowswarm("sim", *options, "--out", str(tmp_path / "sim"), "--quiet",
                   "--set", "engine.kernel=messages"),
        env=environment(), cwd=REPO, capture_output=True, text=True, timeout=60,
    )
    assert sim.returncode == 0, sim.stderr[-2000:]
    dist_summary = json.loads((multi / "summary.json").read_text())
    assert dist_summary["mode"] == "distributed" and dist_summary["clock"] == "lockstep"
    network = dist_summary["network"]
    assert network["sent"] > 0 and network["received"] == network["sent"]
    assert network["agents_reporting"] == AGENTS
    # checked before the series: a message lost between hosts (counted as missing by
    # the agent that waited round_timeout for it) is the cause when the series differ
    for counter in ("missing", "late", "rejected", "dropped", "agent_states_missing"):
        assert network[counter] == 0, f"network {counter} = {network[counter]}: {network}"
    dist_series = np.load(multi / "timeseries.npz")
    sim_series = np.load(tmp_path / "sim" / "timeseries.npz")
    steps = int(round(DURATION / 0.1)) + 1
    for name in ("estimates", "positions", "commands", "estimate_centralized"):
        a, b = dist_series[name], sim_series[name]
        assert a.shape == b.shape and a.shape[0] == steps, f"{name}: {a.shape} != {b.shape}"
        assert np.array_equal(a, b), f"{name} differs from the sim by {np.max(np.abs(a - b)):g}"
    return dist_summary


@pytest.mark.processes
@pytest.mark.slow
def test_world_and_agents_on_three_hosts_reproduce_the_sim(namespaces, processes, tmp_path):
    """Peer mode, as the README's several-machines section says: the world listens on its
    host's address; each host's agents are started by one `flowswarm agents` and listen
    on their host's address (port 0), connecting to the world; gossip completes the mesh."""
    _check_connectivity(namespaces, processes, tmp_path)
    world_endpoint = f"tcp/{HOSTS['w']}:{PORT}"
    _run_and_compare(namespaces, processes, tmp_path, ("w", ["--listen", world_endpoint]), [
        (host, ids, ["--listen", f"tcp/{HOSTS[host]}:0", "--connect", world_endpoint])
        for host, ids in (("a", "0-2"), ("b", "3-5"))])


@pytest.mark.processes
@pytest.mark.slow
def test_a_fleet_in_client_mode_runs_through_a_router(namespaces, processes, tmp_path):
    """A router on one host (`flowswarm router`), the world on a second and every agent on
    a third, all in client mode (a Zenoh configuration file that says so): the run is the
    one-host run, bit for bit."""
    _check_connectivity(namespaces, processes, tmp_path)
    router_endpoint = f"tcp/{HOSTS['w']}:{PORT + 1}"
    client = tmp_path / "client.json5"
    client.write_text(json.dumps({"mode": "client",
                                  "connect": {"endpoints": [router_endpoint]},
                                  "scouting": {"multicast": {"enabled": False}}}))
    logs = tmp_path / "logs"
    logs.mkdir()
    router = processes.start("router", namespaces.exec("w", _flowswarm(
        "router", "--listen", router_endpoint)), logs / "router.log")
    deadline = time.monotonic() + 30
    while "listening on" not in (logs / "router.log").read_text():
        assert router.poll() is None, f"the router died:\n{_tail(logs / 'router.log')}"
        assert time.monotonic() < deadline, "the router never listened"
        time.sleep(0.1)
    summary = _run_and_compare(namespaces, processes, tmp_path,
                               ("a", ["--zenoh-config", str(client)]),
                               [("b", "0-5", ["--zenoh-config", str(client)])])
    assert summary["final"]["center_spread"] is not None
    assert router.poll() is None  # it routes for whoever comes next


@pytest.mark.processes
@pytest.mark.slow
def test_a_host_cut_off_for_40_s_comes_back_and_the_others_never_waited(
        namespaces, processes, tmp_path):
    """Realtime flooding, world on W, agents 0-2 on A, 3-5 on B; B's link down for 40 s.
    The agents on A never stall (a dead link's slow close must not hold the living links:
    no `stalled` incident of theirs), B's agents ride the outage out (world_timeout 60 s)
    and come back, and the swarm ends agreeing on every measurement made."""
    _check_connectivity(namespaces, processes, tmp_path)
    endpoint = f"tcp/{HOSTS['w']}:{PORT + 2}"
    options = ["--scenario", "fig2", "--agents", str(AGENTS), "--duration", "90",
               "--seed", str(SEED), "--set", f"runtime.run_id=cut-{os.getpid()}",
               "--set", "runtime.clock=realtime", "--set", "consensus.method=flooding"]
    run, logs = tmp_path / "run", tmp_path / "logs"
    logs.mkdir()
    world = processes.start("world", namespaces.exec("w", _flowswarm(
        "world", *options, "--listen", endpoint, "--out", str(run), "--quiet")),
        logs / "world.log")
    supervisors = [processes.start(f"agents on {host}", namespaces.exec(host, _flowswarm(
        "agents", "--ids", ids, *options, "--listen", f"tcp/{HOSTS[host]}:0",
        "--connect", endpoint, "--log-dir", str(logs / host))), logs / f"agents-{host}.log")
        for host, ids in (("a", "0-2"), ("b", "3-5"))]
    deadline = time.monotonic() + 60
    while "agents are up" not in (logs / "world.log").read_text():
        assert world.poll() is None, _tail(logs / "world.log")
        assert time.monotonic() < deadline, "the agents never came up"
        time.sleep(0.2)
    time.sleep(15)
    _ip("-n", namespaces["br"], "link", "set", "p-b", "down")
    time.sleep(40)
    _ip("-n", namespaces["br"], "link", "set", "p-b", "up")
    try:
        assert world.wait(180) == 0, _tail(logs / "world.log", 40)
        for supervisor, host in zip(supervisors, "ab", strict=True):
            assert supervisor.wait(60) == 0, _tail(logs / f"agents-{host}.log")
    except subprocess.TimeoutExpired:
        pytest.fail(f"the run did not end:\n{_tail(logs / 'world.log', 40)}")
    summary = json.loads((run / "summary.json").read_text())
    incidents = [(i["kind"], i.get("agent")) for i in summary["incidents"]]
    assert {("gone", k) for k in (3, 4, 5)} <= set(incidents)
    assert {("back", k) for k in (3, 4, 5)} <= set(incidents)
    assert not [i for i in incidents if i[0] == "stalled" and i[1] in (0, 1, 2)], incidents
    assert summary["complete"] is True
    assert summary["final"]["estimate_disagreement"] <= 1e-6
    assert summary["ratios"]["flow_rmse_path_worst"] <= 1.05
