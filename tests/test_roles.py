"""Roles on: a certificate per process and Zenoh access control, so that one leaked
credential cannot speak as the world or as another agent (docs/wire.md, "Security").

Every session here is a real Zenoh peer over mutual TLS on 127.0.0.1; the
certificates live in the test's temporary folder, which pytest removes.
"""

from __future__ import annotations

import json
import shutil
import stat
import time
from pathlib import Path

import numpy as np
import pytest

from agent import roles
from agent.errors import ConfigError
from agent.flooding import item_dtype
from agent.roles import agent_role, make_credentials
from agent.signing import load_signer, load_verifier
from agent.transport import Endpoints, Inbox, open_session
from tests.helpers import free_port

PREFIX = "flowswarm/roles-test"


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    folder = tmp_path_factory.mktemp("credentials")
    yield make_credentials(folder, 4, PREFIX)
    shutil.rmtree(folder)  # private keys do not outlive the test


@pytest.fixture(autouse=True)
def _remove_certificates(tmp_path):
    """Every test's certificates (and its runs' ``credentials/``) go with it."""
    yield
    shutil.rmtree(tmp_path, ignore_errors=True)


def test_credentials_are_one_key_and_certificate_per_role(made):
    expected = ["world", "agent-0", "agent-1", "agent-2", "agent-3", "viewer", "launcher"]
    assert list(made.roles) == expected
    for role in expected:
        assert roles.certificate_role(made.directory / f"{role}.pem") == role
        assert stat.S_IMODE((made.directory / f"{role}.key").stat().st_mode) == 0o600
        assert made.config(role).is_file()
    for k in range(4):
        key = made.directory / f"{agent_role(k)}.signing.key"
        assert stat.S_IMODE(key.stat().st_mode) == 0o600
    assert stat.S_IMODE(made.ca_key.stat().st_mode) == 0o600
    assert made.ca_key.parent != made.directory  # no process's folder holds it
    assert "ca/ca.key" in (made.directory / "README.txt").read_text()
    public = json.loads((made.directory / roles.PUBLIC_KEYS_FILE).read_text())
    assert sorted(public) == [agent_role(k) for k in range(4)]


def test_credentials_refuse_a_bad_agent_count(tmp_path):
    for bad in (0, -1, True, 1.5):
        with pytest.raises(ConfigError, match="agents must be an integer"):
            make_credentials(tmp_path, bad)


def test_the_access_control_admits_each_role_on_its_own_keys_only():
    acl = roles.access_control(3, PREFIX)
    assert acl["default_permission"] == "deny" and acl["enabled"] is True
    puts = {rule["id"].split(":")[0]: rule["key_exprs"] for rule in acl["rules"]
            if rule["messages"] == ["put"] and rule["flows"] == ["ingress"]}
    assert puts == {"world": [f"{PREFIX}/world/**"],
                    **{agent_role(k): [f"{PREFIX}/agent/{k}/**", f"{PREFIX}/edge/{k}/*"]
                       for k in range(3)}}
    queryables = [rule for rule in acl["rules"] if rule["messages"] == ["declare_queryable"]]
    assert {rule["id"] for rule in queryables} == {"world:declare_queryable"} | {
        f"{agent_role(k)}:declare_queryable" for k in range(3)}
    world_queryable = next(r for r in queryables if r["id"] == "world:declare_queryable")
    assert world_queryable["key_exprs"] == [f"{PREFIX}/world/run"]


def _session(made, role: str, listen: str | None = None, connect: str | None = None,
             config: Path | None = None):
    return open_session(Endpoints(listen=(listen,) if listen else (),
                                  connect=(connect,) if connect else (),
                                  config_file=config or made.config(role)))


def _without_access_control(made, role: str, where: Path) -> Path:
    """``role``'s own file with the access control switched off, as an attacker would."""
    text = made.config(role).read_text()
    config = json.loads(text[text.index("\n") + 1:])
    config["access_control"]["enabled"] = False
    for key, value in config["transport"]["link"]["tls"].items():
        if isinstance(value, str):
            config["transport"]["link"]["tls"][key] = str(made.directory / value)
    where.write_text(json.dumps(config))
    return where


def _fixes_heard_from_each_role(made, endpoint: str, where: Path,
                                sink_listens: bool) -> dict[str, int]:
    """How many of three puts on ``world/fix/0`` agent 0 hears from a peer of each role
    (each with its own access control switched off, as an attacker would)."""
    inbox = Inbox()
    heard: dict[str, int] = {}
    place = {"listen": endpoint} if sink_listens else {"connect": endpoint}
    with _session(made, "agent-0", **place) as sink:
        subscriber = sink.declare_subscriber(f"{PREFIX}/world/fix/0", inbox.callback)
        for role in ("world", "agent-3", "viewer"):
            config = _without_access_control(made, role, where / f"{role}-open.json5")
            with _session(made, role, connect=endpoint, config=config) as sender:
                deadline = time.monotonic() + 10
                while not list(sender.info.peers_zid()) and time.monotonic() < deadline:
                    time.sleep(0.05)
                time.sleep(0.8)  # the sink's subscription reaches the sender
                for index in range(3):
                    sender.put(f"{PREFIX}/world/fix/0", f"{role} {index}".encode())
                time.sleep(0.5)
            heard[role] = len(inbox.drain())
        subscriber.undeclare()
    return heard


@pytest.mark.processes
def test_zenoh_drops_a_put_on_the_world_keys_from_anyone_but_the_world(made, tmp_path):
    endpoint = f"tls/127.0.0.1:{free_port()}"
    heard = _fixes_heard_from_each_role(made, endpoint, tmp_path, sink_listens=True)
    assert heard == {"world": 3, "agent-3": 0, "viewer": 0}


@pytest.mark.processes
def test_a_peer_of_another_runs_ca_gets_no_session(made, tmp_path):
    stranger = make_credentials(tmp_path / "other", 4, PREFIX)
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    with _session(made, "world", listen=endpoint) as world:
        # the stranger's certificate names a real role, but another CA signed it
        with _session(stranger, "agent-0", connect=endpoint) as outsider:
            time.sleep(2.0)
            assert list(outsider.info.peers_zid()) == []
            assert list(world.info.peers_zid()) == []


def test_a_signed_item_verifies_and_a_changed_one_does_not(made):
    signer = load_signer(made.directory, 2, PREFIX)
    verifier = load_verifier(made.directory, 4, PREFIX)
    items = np.zeros(3, dtype=item_dtype(False, signed=True))
    items["origin"], items["step"], items["gap"] = 2, [5, 6, 7], 1
    items["ftilde"] = [0.1 + 0.2j, 0.3, -0.1j]
    signed = signer.sign(items)
    assert verifier.valid(signed).tolist() == [True, True, True]
    forged = signed.copy()
    forged["ftilde"][1] += 1.0          # another value under the origin's signature
    forged["origin"][2] = 1              # another origin
    assert verifier.valid(forged).tolist() == [True, False, False]
    assert verifier.valid(signed[:0]).tolist() == []
    other_run = load_verifier(made.directory, 4, "flowswarm/another-run")
    assert not other_run.valid(signed).any()  # no replay into another run


def test_signing_files_missing_or_short_are_refused(made, tmp_path):
    with pytest.raises(ConfigError, match="signing key"):
        load_signer(tmp_path, 0, PREFIX)
    with pytest.raises(ConfigError, match="no public key of agent-4"):
        load_verifier(made.directory, 5, PREFIX)


# -- a running swarm under attack -----------------------------------------------------------

AGENTS = 4
#: lockstep, so two runs of one description are equal bit for bit
RUN = ("--rerun", "off", "--agents", str(AGENTS), "--duration", "8", "--quiet",
       "--clock", "lockstep", "--set", "topology.offsets=[-1, 1]", "--set", "auth.roles=true",
       "--set", "output.metrics_every=1")
COMPARED = ("positions", "estimates", "commands", "coef_rmse", "center_spread")


def _demo(out: Path, port: int, run_id: str, *settings: str, attackers=()) -> dict:
    """A roles-on demo on ``tls/127.0.0.1:port``; each attacker runs beside it in a
    thread, from when the world listens until the demo ends."""
    import subprocess
    import threading

    from tests.helpers import environment, finish_alongside, flowswarm

    process = subprocess.Popen(
        flowswarm("demo", *RUN, "--listen", f"tls/127.0.0.1:{port}", "--out", str(out),
                  "--set", f"runtime.run_id={run_id}",
                  *[item for setting in settings for item in ("--set", setting)]),
        env=environment(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stop = threading.Event()

    def run_attackers() -> None:
        threads = [threading.Thread(target=attack, args=(stop,), daemon=True)
                   for attack in attackers]
        for thread in threads:
            thread.start()
        stop.wait(240)
        for thread in threads:
            thread.join(10)

    stdout, stderr = finish_alongside(process, run_attackers, stop, 240, "the roles-on demo")
    assert process.returncode == 0, stderr[-3000:]
    with np.load(out / "timeseries.npz") as series:
        arrays = {name: series[name] for name in COMPARED}
    return {"summary": json.loads((out / "summary.json").read_text()), "series": arrays,
            "stdout": stdout, "stderr": stderr}


def _connect_when_listening(port: int, stop) -> bool:
    import socket

    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not stop.is_set():
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return True
        except OSError:
            time.sleep(0.02)
    return False


class Insider:
    """A peer holding ``role``'s credential, its own access control switched off, that
    forges what the issue measured: the world's fixes moved by (50, 50) one step ahead,
    ``edge/1/0`` as agent 1 with every value + 1e3, and a stop on ``world/control``.
    With ``relay`` (flooding) it also relays, as itself, its in-neighbours' items one
    step ahead with another ``ftilde``: items their origins have not signed."""

    def __init__(self, credentials: Path, role: str, port: int, run_id: str,
                 where: Path, relay: bool = False,
                 forgeries: tuple[str, ...] = ("fix", "edge", "stop")) -> None:
        self.credentials, self.where, self.relay = credentials, where, relay
        self.forgeries = forgeries
        self.role, self.port = role, port
        self.prefix = f"flowswarm/{run_id}"
        self.forged = {"fix": 0, "edge": 0, "stop": 0, "item": 0}
        self.heard = {"fix": 0, "edge": 0}

    def __call__(self, stop) -> None:
        from agent import codec
        from agent.keys import Keys
        from agent.roles import Made
        from agent.spec import load_spec

        if not _connect_when_listening(self.port, stop):
            return
        # the demo wrote its credentials and its run description before its world listened
        made = Made(self.credentials, (), self.credentials / "ca" / "ca.key")
        config = _without_access_control(made, self.role, self.where / f"{self.role}-in.json5")
        spec = load_spec(self.credentials.parent / "run.toml")
        keys = Keys(self.prefix)
        self.spec = spec
        self.shapes = codec.Shapes.of(spec, signed=spec.roles)
        inbox = Inbox(capacity=100_000)
        endpoints = Endpoints(connect=(f"tls/127.0.0.1:{self.port}",), config_file=config)
        with open_session(endpoints) as session:
            subscribers = []
            if self.role.startswith("agent-"):
                k = self.agent = int(self.role.removeprefix("agent-"))
                # what agent k may subscribe to: its own fixes and in-edges
                subscribers = [session.declare_subscriber(keys.fix(k), inbox.callback),
                               session.declare_subscriber(keys.edges_to(k), inbox.callback)]
            stop_message = codec.ControlMessage(0, "stop", "forged by an insider").encode()
            while not stop.is_set():
                for key, payload in inbox.take(0.05):
                    kind, ids = keys.parse(key) or ("", ())
                    try:
                        self.forge(session, keys, kind, ids, payload)
                    except codec.WireError:
                        continue  # its own forgeries, moved out of range
                if "stop" in self.forgeries:
                    session.put(keys.control, stop_message)
                    self.forged["stop"] += 1
            for subscriber in subscribers:
                subscriber.undeclare()

    def forge(self, session, keys, kind: str, ids: tuple[int, ...], payload: bytes) -> None:
        from dataclasses import replace

        from agent import codec

        if kind not in self.forgeries and not self.relay:
            return
        if kind == "fix":
            self.heard["fix"] += 1
            fix = codec.decode(payload, "fix", "world", self.shapes)
            if abs(fix.position) > 40:
                return  # one of its own forgeries (a session hears its own puts)
            forged = replace(fix, step=fix.step + 1, position=fix.position + 50 + 50j)
            for agent in range(AGENTS):
                session.put(keys.fix(agent), forged.encode())
                self.forged["fix"] += 1
        elif kind == "edge":
            self.heard["edge"] += 1
            edge = codec.decode(payload, "edge", ids[0], self.shapes)
            if self.relay:
                self.relay_unsigned(session, keys, edge)
                return
            values = {name: value + 1e3 for name, value in edge.values.items()}
            session.put(keys.edge(1, 0), replace(edge, sender=1, values=values).encode())
            self.forged["edge"] += 1

    def relay_unsigned(self, session, keys, edge) -> None:
        from dataclasses import replace

        from agent.codec import FLOOD

        if edge.step > self.spec.steps // 2:
            # its messages displace the real agent's (it may speak as itself): stop in
            # time for the flood to deliver every real item again by the end, so that
            # what is left at the end is what a forged item would have done
            return
        packet = edge.values[FLOOD]
        items = packet.items[packet.items["origin"] != self.agent].copy()
        if not len(items):
            return
        items["step"] += 1  # an item its origin has not made yet, so it would come first
        items["ftilde"] += 0.5
        life = self.life_of(session, keys)
        for destination in self.spec.graph.out_neighbours[self.agent]:
            forged = replace(edge, sender=self.agent, life=life,
                             values={FLOOD: replace(packet, items=items)})
            session.put(keys.edge(self.agent, destination), forged.encode())
            self.forged["item"] += len(items)

    def life_of(self, session, keys) -> int:
        """The real agent's life (its liveliness token): a message of another is dropped
        before its items are looked at."""
        if not hasattr(self, "life"):
            replies = session.liveliness().get(keys.alive_index_pattern("agent", self.agent),
                                               timeout=2.0)
            found = [str(r.ok.key_expr) for r in replies if r.ok is not None]
            self.life = int(found[0].rsplit("/", 1)[1], 16) if found else 0
        return self.life


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory):
    """A roles-on run nobody attacks (lockstep: an attacked run must equal it)."""
    folder = tmp_path_factory.mktemp("clean")
    run = _demo(folder / "run", free_port(), "roles-clean")
    assert run["summary"]["complete"] is True
    assert run["series"]["positions"].shape[0] == 81
    yield run
    shutil.rmtree(folder)


@pytest.mark.processes
@pytest.mark.slow
@pytest.mark.parametrize("forgery", ["fix", "edge", "stop"])
def test_an_insider_with_one_agents_credential_cannot_fly_the_swarm(clean_run, tmp_path,
                                                                    forgery):
    """One run per forgery the issue measured: the world's fixes one step ahead and moved
    by (50, 50), ``edge/1/0`` as agent 1 with every value + 1e3, and a stop (from
    ``agent-3``'s and from the viewer's credential)."""
    port, run_id = free_port(), f"roles-attacked-{forgery}"
    credentials = tmp_path / "attacked" / "credentials"
    insiders = [Insider(credentials, "agent-3", port, run_id, tmp_path, forgeries=(forgery,))]
    if forgery == "stop":
        insiders.append(Insider(credentials, "viewer", port, run_id, tmp_path,
                                forgeries=("stop",)))
    attacked = _demo(tmp_path / "attacked", port, run_id, attackers=insiders)
    # the demo made every role and kept no CA key: no process needs it
    assert (credentials / "ca.pem").is_file() and not (credentials / "ca").exists()
    # the attack ran: agent 3's credential heard what it forged from, and forged it
    for insider in insiders:
        assert insider.forged[forgery] > 10, insider.forged
        if forgery != "stop":
            assert insider.heard[forgery] > 10, insider.heard
    summary = attacked["summary"]
    assert summary["complete"] is True
    logs = " ".join(path.read_text() for path in (tmp_path / "attacked").glob("*.log"))
    assert "forged by an insider" not in logs  # no process heard a forged stop
    for name in COMPARED:
        assert np.array_equal(clean_run["series"][name], attacked["series"][name]), name
    # what Zenoh dropped never reached a process: nothing was rejected
    assert summary["network"]["rejected"] == 0


@pytest.mark.processes
@pytest.mark.slow
def test_a_relayed_item_its_origin_did_not_sign_is_dropped_and_counted(tmp_path):
    port, run_id = free_port(), "roles-flooding"
    credentials = tmp_path / "run" / "credentials"
    insider = Insider(credentials, "agent-3", port, run_id, tmp_path, relay=True)
    run = _demo(tmp_path / "run", port, run_id, "consensus.method=\"flooding\"",
                attackers=(insider,))
    assert insider.forged["item"] > 10, insider.forged
    summary = run["summary"]
    assert summary["complete"] is True
    rejected = summary["network"]["rejected_by_reason"]
    assert rejected.get("signature", 0) > 0, rejected
    # the run says it was attacked: in its incidents and in the closing print
    assert any(incident["kind"] == "rejected" and "signature" in incident["detail"]
               for incident in summary["incidents"]), summary["incidents"]
    assert f"signature {rejected['signature']}" in run["stdout"]
    # flooding is exact: no forged item got into any agent's sums (one that had would stay
    # there: an item is write-once; measured without the check, the gap was 1.1 and 10.4)
    assert summary["final"]["estimate_gap"] < 1e-9, summary["final"]["estimate_gap"]


@pytest.mark.processes
def test_through_a_router_its_access_control_drops_what_a_client_may_not_say(tmp_path):
    import threading

    from agent.router import run_router

    made = make_credentials(tmp_path / "routed", 4, PREFIX, router=True)
    assert json.loads(made.config("world").read_text().split("\n", 1)[1])["mode"] == "client"
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    stop = threading.Event()
    router = threading.Thread(target=run_router, args=(Endpoints(
        listen=(endpoint,), config_file=made.config("router")), stop), daemon=True)
    router.start()
    try:
        _connect_when_listening(port, stop)
        heard = _fixes_heard_from_each_role(made, endpoint, tmp_path, sink_listens=False)
    finally:
        stop.set()
        router.join(10)
    # only the router's access control stands between the clients (theirs admits the router)
    assert heard == {"world": 3, "agent-3": 0, "viewer": 0}


def test_an_agent_whose_roles_differ_from_the_worlds_is_refused_at_join():
    from agent.codec import RunMessage
    from agent.join import RunMismatchError, check_agreement
    from agent.spec import load_spec

    with_roles = load_spec("fig2", ["auth.roles=true"])
    without = load_spec("fig2")
    assert without.shared_dict() == load_spec("fig2").shared_dict()  # roles off: no [auth]
    with pytest.raises(RunMismatchError, match="auth.roles"):
        check_agreement(without, RunMessage("0", with_roles.shared_dict()), "agent 3")
    with pytest.raises(RunMismatchError, match="auth.roles"):
        check_agreement(with_roles, RunMessage("0", without.shared_dict()), "agent 3")
    check_agreement(with_roles, RunMessage("0", with_roles.shared_dict()), "agent 3")


def test_a_process_refuses_role_files_it_cannot_use(tmp_path):
    from agent.spec import load_spec
    from agent.transport import for_run

    spec = load_spec("fig2", ["auth.roles=true", "runtime.run_id=run-a"])
    made = make_credentials(tmp_path / "a", 2, "flowswarm/run-a")
    endpoints = for_run(Endpoints(config_file=made.config("agent-1")), spec, "agent-1")
    assert endpoints.listen == ("tls/127.0.0.1:0",)  # as tcp/127.0.0.1:0 without roles
    other_run = make_credentials(tmp_path / "b", 2, "flowswarm/run-b")
    with pytest.raises(ConfigError, match="not for this run's flowswarm/run-a"):
        for_run(Endpoints(config_file=other_run.config("agent-1")), spec, "agent-1")
    (made.directory / "agent-1.key").unlink()
    with pytest.raises(ConfigError, match="agent-1.key, which does not exist"):
        for_run(Endpoints(config_file=made.config("agent-1")), spec, "agent-1")
    with pytest.raises(ConfigError, match="credential of 'agent-0', not of 'agent-1'"):
        for_run(Endpoints(config_file=made.config("agent-0")), spec, "agent-1")
    with pytest.raises(ConfigError, match="every endpoint is tls/"):
        for_run(Endpoints(listen=("tcp/127.0.0.1:0",), config_file=made.config("agent-0")),
                spec, "agent-0")
    with pytest.raises(ConfigError, match="--zenoh-config DIR/agent-0.json5"):
        for_run(Endpoints(), spec, "agent-0")


def test_the_command_line_refuses_to_replace_credentials_or_start_without_a_key(tmp_path):
    import subprocess

    from tests.helpers import environment, flowswarm

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(flowswarm(*args), env=environment(), capture_output=True,
                              text=True, timeout=60)

    first = run("credentials", "--agents", "2", "--out", str(tmp_path / "c"))
    assert first.returncode == 0, first.stderr
    again = run("credentials", "--agents", "2", "--out", str(tmp_path / "c"))
    assert again.returncode == 2 and "holds credentials already" in again.stderr
    (tmp_path / "c" / "agent-1.signing.key").unlink()
    agents = run("agents", "--ids", "0-1", "--credentials", str(tmp_path / "c"),
                 "--set", "auth.roles=true", "--agents", "2", "--log-dir", str(tmp_path / "l"))
    assert agents.returncode == 2, agents.stderr
    assert agents.stderr.count("\n") == 1 and "agent-1.signing.key does not exist" in \
        agents.stderr
