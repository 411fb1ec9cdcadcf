"""User/password authentication (agent.auth) with real Zenoh sessions on 127.0.0.1.

- authenticated peers exchange samples in both directions;
- a peer without credentials, with a wrong password or an unknown user that
  connects to an authenticated listener gets no session: over ~2 s it receives
  nothing from the swarm and nothing it publishes reaches the swarm;
- an authenticated peer does not join an unauthenticated listener;
- the run-file section is validated before Zenoh sees it.
"""

from __future__ import annotations

import json
import stat
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from agent.auth import (
    ACCEPTED_KEYS,
    Credentials,
    apply_credentials,
    credentials_from_section,
    read_dictionary,
    write_dictionary,
)
from agent.errors import ConfigError
from agent.transport import Endpoints, zenoh_config
from tests.helpers import free_port

zenoh = pytest.importorskip("zenoh")
pytestmark = pytest.mark.processes  # real Zenoh sessions

SWARM = "authtest/swarm"
INTRUDER = "authtest/intruder"
QUIET = 2.0  # seconds an outsider must see nothing


@pytest.fixture
def dictionary(tmp_path: Path) -> Path:
    return write_dictionary(tmp_path / "users.txt", {"alice": "a-secret", "bob": "b-secret"})


def creds(dictionary: Path, user: str, password: str) -> Credentials:
    return credentials_from_section(
        {"user": user, "password": password, "dictionary_file": str(dictionary)}
    )


@contextmanager
def peer(
    port: int, connect: tuple[int, ...] = (), credentials: Credentials | None = None
) -> Iterator:
    """A Zenoh peer listening on ``port``; the session is closed on exit."""
    endpoints = Endpoints(
        listen=(f"tcp/127.0.0.1:{port}",),
        connect=tuple(f"tcp/127.0.0.1:{p}" for p in connect),
    )
    config = zenoh_config(endpoints)
    apply_credentials(config, credentials)
    session = zenoh.open(config)
    try:
        yield session
    finally:
        session.close()


class Heard:
    """Thread-safe record of the payloads a subscriber received."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.items: list[tuple[str, bytes]] = []

    def callback(self, sample) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def count(self) -> int:
        with self._lock:
            return len(self.items)


def publish_until(
    session, key: str, done: Callable[[], bool], timeout: float, payload: bytes = b"x"
) -> bool:
    """Publish every 20 ms until ``done()`` or ``timeout``; whether ``done()`` came."""
    publisher = session.declare_publisher(key)
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            publisher.put(payload)
            if done():
                return True
            time.sleep(0.02)
        return done()
    finally:
        publisher.undeclare()


def assert_shut_out(swarm_sessions: list, outsider) -> None:
    """For QUIET seconds: swarm and outsider publish; neither side hears the other."""
    outsider_heard = Heard()
    swarm_heard = Heard()
    subscribers = [outsider.declare_subscriber(SWARM, outsider_heard.callback)]
    subscribers += [
        s.declare_subscriber(INTRUDER, swarm_heard.callback) for s in swarm_sessions
    ]
    stop = threading.Event()

    def outsider_publishes() -> None:
        publish_until(outsider, INTRUDER, stop.is_set, QUIET + 1.0, b"intruder")

    thread = threading.Thread(target=outsider_publishes, daemon=True)
    thread.start()
    try:
        publish_until(swarm_sessions[0], SWARM, lambda: False, QUIET, b"swarm")
    finally:
        stop.set()
        thread.join(timeout=5)
        for subscriber in subscribers:
            subscriber.undeclare()
    assert outsider_heard.items == []
    assert swarm_heard.items == []
    assert list(outsider.info.peers_zid()) == []


def authenticated_pair(dictionary: Path):
    """Ports and credentials of two authenticated peers (A listens, B connects to A)."""
    return (
        free_port(),
        free_port(),
        creds(dictionary, "alice", "a-secret"),
        creds(dictionary, "bob", "b-secret"),
    )


def assert_exchange(a, b) -> None:
    """Samples published by ``a`` reach ``b`` and vice versa, within 10 s."""
    for source, sink in ((a, b), (b, a)):
        heard = Heard()
        subscriber = sink.declare_subscriber(SWARM, heard.callback)
        try:
            assert publish_until(source, SWARM, lambda h=heard: h.count() > 0, 10.0)
        finally:
            subscriber.undeclare()


def test_authenticated_peers_exchange_samples(dictionary: Path) -> None:
    port_a, port_b, alice, bob = authenticated_pair(dictionary)
    with peer(port_a, credentials=alice) as a, peer(port_b, (port_a,), bob) as b:
        assert_exchange(a, b)


@pytest.mark.parametrize(
    "outsider",
    [None, ("bob", "wrong-password"), ("mallory", "m-secret")],
    ids=["no-credentials", "wrong-password", "unknown-user"],
)
def test_outsider_cannot_read_or_publish(tmp_path: Path, dictionary: Path, outsider) -> None:
    port_a, port_b, alice, bob = authenticated_pair(dictionary)
    outsider_credentials = None
    if outsider is not None:
        # the outsider's own (self-consistent) dictionary; the swarm's does not match it
        own = write_dictionary(tmp_path / "outsider.txt", dict([outsider]))
        outsider_credentials = creds(own, *outsider)
    with peer(port_a, credentials=alice) as a, peer(port_b, (port_a,), bob) as b:
        assert_exchange(a, b)  # the swarm itself works
        with peer(free_port(), (port_a, port_b), outsider_credentials) as intruder:
            assert_shut_out([a, b], intruder)
        assert len(list(a.info.peers_zid())) == 1  # only bob


def test_authenticated_peer_does_not_join_open_listener(dictionary: Path) -> None:
    open_port = free_port()
    alice = creds(dictionary, "alice", "a-secret")
    with peer(open_port) as open_peer, peer(free_port(), (open_port,), alice) as a:
        assert_shut_out([a], open_peer)


# --- configuration --------------------------------------------------------------------


def test_section_gives_credentials(dictionary: Path) -> None:
    found = credentials_from_section(
        {"user": "bob", "password": "b-secret", "dictionary_file": dictionary.name},
        base_dir=dictionary.parent,
    )
    assert found == Credentials("bob", "b-secret", dictionary.resolve())
    assert "b-secret" not in repr(found)
    assert credentials_from_section(None) is None
    assert credentials_from_section({}) is None


def test_unknown_key_names_accepted_ones(dictionary: Path) -> None:
    section = {"user": "bob", "password": "b-secret", "dictionary_file": str(dictionary)}
    with pytest.raises(ConfigError) as raised:
        credentials_from_section({**section, "passwd": "x"})
    assert "passwd" in str(raised.value)
    for key in ACCEPTED_KEYS:
        assert key in str(raised.value)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"dictionary_file": "/nonexistent/users.txt"}, "does not exist"),
        ({"password": "nope"}, "another password"),
        ({"user": "carol"}, "does not list"),
        ({"user": "bo:b"}, "':'"),
        ({"password": ""}, "non-empty"),
        ({"user": 3}, "non-empty string"),
    ],
)
def test_invalid_sections(dictionary: Path, change: dict, message: str) -> None:
    section = {"user": "bob", "password": "b-secret", "dictionary_file": str(dictionary)}
    with pytest.raises(ConfigError, match=message):
        credentials_from_section({**section, **change})


def test_missing_key(dictionary: Path) -> None:
    with pytest.raises(ConfigError, match="missing: password"):
        credentials_from_section({"user": "bob", "dictionary_file": str(dictionary)})


def test_malformed_dictionary(tmp_path: Path) -> None:
    bad = tmp_path / "bad.txt"
    bad.write_text("alice:a-secret\nbob\n")
    with pytest.raises(ConfigError, match="line 2"):
        read_dictionary(bad)
    with pytest.raises(ConfigError):
        write_dictionary(tmp_path / "x.txt", {"a:b": "pw"})
    with pytest.raises(ConfigError):
        write_dictionary(tmp_path / "x.txt", {})


def test_dictionary_round_trip(dictionary: Path) -> None:
    assert read_dictionary(dictionary) == {"alice": "a-secret", "bob": "b-secret"}
    assert stat.S_IMODE(dictionary.stat().st_mode) == 0o600
    assert dictionary.read_text() == "alice:a-secret\nbob:b-secret\n"


def test_apply_credentials_sets_zenoh_keys(dictionary: Path) -> None:
    config = zenoh_config(Endpoints())
    apply_credentials(config, creds(dictionary, "alice", "a-secret"))
    usrpwd = json.loads(config.get_json("transport/auth/usrpwd"))
    assert usrpwd == {
        "user": "alice",
        "password": "a-secret",
        "dictionary_file": str(dictionary.resolve()),
    }
    untouched = zenoh_config(Endpoints())
    apply_credentials(untouched, None)
    assert json.loads(untouched.get_json("transport/auth/usrpwd/user")) is None
