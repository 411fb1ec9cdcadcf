"""Zenoh sessions and inboxes: the one place that configures Zenoh.

Every flowswarm process is a Zenoh *peer* by default. Discovery is by
explicit endpoints; multicast scouting is off unless asked for. Gossip
scouting is on, so peers that each listen on some endpoint and connect to one
common endpoint learn each other's locators and form a full mesh (in peer
mode a peer does not forward for others: every pair must be connected).
A ``mode`` given in a Zenoh configuration file (``--zenoh-config``) is
honoured: ``client`` sessions reach each other through a router
(``flowswarm router``).

Zenoh callbacks run on Zenoh's own threads and must never block: they only
append raw samples to an :class:`Inbox`, a bounded ring that the process's
own loop drains.
"""

from __future__ import annotations

import argparse
import heapq
import json
import logging
import os
import threading
import time
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import zenoh

from agent.auth import Credentials, apply_credentials
from agent.errors import ConfigError
from agent.keys import Keys, default_prefix
from agent.roles import TLS_PATH_KEYS, certificate_role

log = logging.getLogger("flowswarm.transport")


@dataclass(frozen=True)
class Endpoints:
    """Where a process listens and whom it connects to.

    Parameters
    ----------
    listen, connect : tuple of str
        Zenoh endpoints such as ``tcp/127.0.0.1:7447``.
    config_file : Path, optional
        A Zenoh JSON5 config file; ``listen``/``connect`` are applied on top.
    multicast : bool
        Enable multicast scouting (off by default: it sends traffic to the LAN).
    credentials : Credentials, optional
        User/password authentication (the run file's ``[auth]``, see :mod:`agent.auth`).
    """

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    multicast: bool = False
    credentials: Credentials | None = None
    mode: str | None = None

    def __post_init__(self) -> None:
        for endpoint in (*self.listen, *self.connect):
            check_endpoint(endpoint)


def check_endpoint(endpoint: str) -> str:
    """Refuse what is obviously not a Zenoh endpoint (``proto/address``)."""
    proto, sep, address = endpoint.partition("/")
    known = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")
    if not sep or proto not in known or not address:
        raise ConfigError(
            f"endpoint {endpoint!r} is not a Zenoh endpoint like tcp/127.0.0.1:7447"
        )
    return endpoint


def add_endpoint_options(parser: argparse.ArgumentParser) -> None:
    """The endpoint options every flowswarm process takes."""
    parser.add_argument(
        "--listen", action="append", default=[], metavar="ENDPOINT",
        help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    parser.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT",
        help="Zenoh endpoint of another peer to connect to (repeatable)",
    )
    parser.add_argument(
        "--zenoh-config", type=Path, metavar="FILE", help="a Zenoh JSON5 configuration file"
    )
    parser.add_argument(
        "--multicast-scouting", action="store_true",
        help="also discover peers by UDP multicast (off by default)",
    )


def endpoints_from_args(args: argparse.Namespace) -> Endpoints:
    """The endpoints of a process from its parsed ``--listen/--connect/...`` options."""
    return Endpoints(
        listen=tuple(args.listen),
        connect=tuple(args.connect),
        config_file=args.zenoh_config,
        multicast=args.multicast_scouting,
    )


def for_run(endpoints: Endpoints, spec: Any, role: str | None = None) -> Endpoints:
    """The endpoints with the run's ``[zenoh]`` defaults and ``[auth]`` credentials.

    Command-line endpoints win over the run file's; credentials always come
    from the run file, so every process of a run authenticates alike.

    With ``[auth] roles = true`` the process must be given its role's Zenoh
    configuration (``--zenoh-config DIR/<role>.json5``, :mod:`agent.roles`), whose
    certificate names ``role``, and every endpoint must be ``tls/``: the access
    control knows a peer only by its certificate.

    A peer given no ``--listen`` listens on ``tls/127.0.0.1:0`` then, as it would
    on ``tcp/127.0.0.1:0`` without roles (a role file itself listens nowhere).

    Raises
    ------
    ConfigError
        Roles on and no configuration file, another role's, one made for another
        run id, a TLS file missing, or a non-TLS endpoint.
    """
    if not endpoints.listen and not endpoints.connect:
        endpoints = replace(
            endpoints,
            listen=tuple(spec.zenoh.listen),
            connect=tuple(spec.zenoh.connect),
        )
    if spec.roles:
        _check_role(endpoints, role, default_prefix(spec.runtime.run_id))
        if not endpoints.listen and configured_mode(endpoints) == "peer":
            endpoints = replace(endpoints, listen=("tls/127.0.0.1:0",))
    return replace(endpoints, credentials=spec.credentials)


def _check_role(endpoints: Endpoints, role: str | None, prefix: str) -> None:
    what = f"{role}'s" if role else "its role's"
    config_file = endpoints.config_file
    if config_file is None:
        raise ConfigError(f"the run has [auth] roles = true: give this process {what} Zenoh "
                          f"configuration with --zenoh-config DIR/{role or '<role>'}.json5 "
                          "(flowswarm credentials makes them)")
    plain = [e for e in (*endpoints.listen, *endpoints.connect) if not e.startswith("tls/")]
    if plain:
        raise ConfigError(f"the run has [auth] roles = true, so every endpoint is tls/ (the "
                          f"access control knows peers by their certificates); got "
                          f"{', '.join(plain)}")
    tls, acl = _role_sections(config_file)
    _check_tls_files(config_file, tls)
    _check_covers(config_file, acl, prefix)
    if role is not None:
        value = tls.get("listen_certificate")
        if not isinstance(value, str) or not value:
            raise ConfigError(f"{config_file} names no TLS certificate (transport/link/tls/"
                              "listen_certificate): not a file of flowswarm credentials")
        certificate = _tls_path(config_file, value)
        found = certificate_role(certificate)
        if found != role:
            raise ConfigError(f"{config_file} is the credential of {found!r}, not of "
                              f"{role!r} (certificate {certificate})")


def _role_sections(config_file: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """``transport/link/tls`` and ``access_control`` of a Zenoh configuration file."""
    if not config_file.is_file():
        raise ConfigError(f"Zenoh config file {config_file} does not exist")
    try:
        config = zenoh.Config.from_file(str(config_file))
        tls = json.loads(config.get_json("transport/link/tls"))
        acl = json.loads(config.get_json("access_control"))
    except Exception as error:  # zenoh raises its own ZError
        raise ConfigError(f"Zenoh config file {config_file}: {error}") from None
    return (tls if isinstance(tls, dict) else {}), (acl if isinstance(acl, dict) else {})


def _tls_path(config_file: Path, value: str) -> Path:
    """A TLS file path of a configuration: a relative one is taken from its own folder."""
    path = Path(value)
    return path if path.is_absolute() else config_file.parent / path


def _check_tls_files(config_file: Path, tls: dict[str, Any]) -> None:
    """Every TLS file the configuration names exists (Zenoh's own error names none)."""
    for key in TLS_PATH_KEYS:
        value = tls.get(key)
        if not isinstance(value, str) or not value:
            continue
        path = _tls_path(config_file, value)
        if not path.is_file():
            raise ConfigError(f"{config_file} names {key} {path}, which does not exist (keep "
                              "a role's files together in one folder, as flowswarm "
                              "credentials wrote them)")


def _check_covers(config_file: Path, acl: dict[str, Any], prefix: str) -> None:
    """The access control of the file admits this run's keys (made for its run id)."""
    if not acl.get("enabled"):
        return  # the process's own file: its access control guards only what it hears
    keys = [key for rule in acl.get("rules") or [] if isinstance(rule, dict)
            for key in rule.get("key_exprs") or [] if isinstance(key, str)]
    probe = zenoh.KeyExpr(Keys(prefix).run)
    if keys and not any(zenoh.KeyExpr(key).intersects(probe) for key in keys):
        raise ConfigError(f"{config_file} was made for the keys {keys[0]}, not for this run's "
                          f"{prefix}/**: make the credentials with --run-id of this run (or "
                          "without --run-id, for any)")


def configured_mode(endpoints: Endpoints) -> str:
    """``peer``, ``client`` or ``router``: the ``mode`` asked for, else the config file's."""
    if endpoints.mode is not None:
        return endpoints.mode
    if endpoints.config_file is None:
        return "peer"
    try:
        mode = json.loads(zenoh.Config.from_file(str(endpoints.config_file)).get_json("mode"))
    except Exception:  # the file's errors are reported by zenoh_config
        return "peer"
    return mode if mode in ("peer", "client", "router") else "peer"


def zenoh_config(endpoints: Endpoints) -> zenoh.Config:
    """A ``zenoh.Config`` for a peer with these endpoints."""
    if endpoints.config_file is not None:
        if not endpoints.config_file.exists():
            raise ConfigError(f"Zenoh config file {endpoints.config_file} does not exist")
        try:
            config = zenoh.Config.from_file(str(endpoints.config_file))
        except Exception as error:  # zenoh raises its own ZError
            raise ConfigError(f"Zenoh config file {endpoints.config_file}: {error}") from None
    else:
        config = zenoh.Config()
    mode = configured_mode(endpoints)
    try:
        config.insert_json5("mode", json.dumps(mode))
        # the admin space tells this process where it really listens (port 0 picks one)
        config.insert_json5("adminspace/enabled", "true")
        if mode == "client":
            pass  # a client listens nowhere: it reaches everyone through its router
        elif endpoints.listen or endpoints.config_file is None:
            # without a listener nobody can reach us; port 0 picks a free one
            config.insert_json5(
                "listen/endpoints", json.dumps(list(endpoints.listen) or ["tcp/127.0.0.1:0"])
            )
        if endpoints.connect:
            config.insert_json5("connect/endpoints", json.dumps(list(endpoints.connect)))
        config.insert_json5(
            "scouting/multicast/enabled", json.dumps(bool(endpoints.multicast))
        )
        if mode == "peer":
            config.insert_json5("scouting/gossip/enabled", "true")
    except Exception as error:
        raise ConfigError(f"invalid Zenoh endpoint configuration: {error}") from None
    if endpoints.config_file is not None:
        _resolve_tls_paths(config, endpoints.config_file)
    apply_credentials(config, endpoints.credentials)
    return config


def _resolve_tls_paths(config: zenoh.Config, config_file: Path) -> None:
    """Relative TLS file paths are taken from the configuration file's folder, so a folder
    of role files works wherever it is copied (Zenoh would take them from the cwd)."""
    for key in TLS_PATH_KEYS:
        try:
            value = json.loads(config.get_json(f"transport/link/tls/{key}"))
        except Exception:  # not set: nothing to resolve
            continue
        if isinstance(value, str) and value and not Path(value).is_absolute():
            config.insert_json5(f"transport/link/tls/{key}",
                                json.dumps(str(_tls_path(config_file, value).resolve())))


def publisher_options(clock: str) -> dict[str, Any]:
    """Options for the publishers of the step loop (fixes, edges, commands).

    ``lockstep`` blocks rather than drops when Zenoh's queue is full: under CPU
    load the default (drop after about 1 ms) silently loses messages that a
    lockstep run then waits for. ``realtime`` keeps dropping: a late value is
    useless there, and a blocked sender would fall further behind.
    """
    congestion = (
        zenoh.CongestionControl.BLOCK if clock == "lockstep" else zenoh.CongestionControl.DROP
    )
    return {"express": True, "congestion_control": congestion}


def listening_on(session: zenoh.Session, mode: str = "peer") -> list[str]:
    """The endpoints this session really listens on (from Zenoh's admin space)."""
    try:
        replies = session.get(f"@/{session.zid()}/{mode}", timeout=1.0)
        for reply in replies:
            if reply.ok is not None:
                return list(json.loads(reply.ok.payload.to_bytes()).get("locators", []))
    except Exception:  # an answer is a courtesy: never fail a run for it
        return []
    return []


#: Zenoh's threads: Zenoh closes a dead TCP link with SO_LINGER = 10 s, a close() that
#: blocks the thread that drops the link (a receive, transmit or network one) for those
#: 10 s. With Zenoh's defaults (two receive threads, one of each other kind) a host whose
#: link went down (three or more of its agents' links closing at once) stalled every
#: other link of a healthy peer for 10-30 s: measured with a cut between network
#: namespaces, gdb showing the threads in close(), the healthy host's agents got no fix
#: and lost their own leases. Enough threads for a whole lost host's links leave the
#: living ones served. ``ZENOH_RUNTIME`` set by the user wins.
LINK_THREADS = 16
ZENOH_RUNTIME = "(" + ", ".join(f"{pool}: (worker_threads: {LINK_THREADS})"
                                for pool in ("rx", "tx", "net", "acc")) + ")"


def spare_link_threads() -> str:
    """Ask Zenoh for :data:`LINK_THREADS` receive, transmit, network and accept threads
    unless the user's ``ZENOH_RUNTIME`` already says; read once, when the first session
    opens."""
    return os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)


def undeclare_all(declared: Sequence[Any]) -> None:
    """Undeclare Zenoh entities (subscribers, publishers, queryables, tokens), newest first.

    One owner closes in order, before its session closes. An entity that Zenoh has
    already dropped (its session gone, e.g. after a signal) raises ``zenoh.ZError``:
    that is logged, and the rest are still undeclared; anything else is a bug and
    propagates.
    """
    for item in reversed(list(declared)):
        if item is None:
            continue
        try:
            item.undeclare()
        except zenoh.ZError as error:
            log.debug("undeclaring a %s: %s", type(item).__name__, error)


def open_session(endpoints: Endpoints) -> zenoh.Session:
    """``zenoh.open`` with a clear error when an endpoint cannot be used."""
    spare_link_threads()
    zenoh.init_log_from_env_or("error")
    try:
        return zenoh.open(zenoh_config(endpoints))
    except ConfigError:
        raise
    except Exception as error:
        raise ConfigError(
            f"cannot open a Zenoh session (listen {list(endpoints.listen)}, connect "
            f"{list(endpoints.connect)}): {error}"
        ) from None


@dataclass
class Inbox:
    """A bounded ring of ``(key, payload)`` pairs filled by Zenoh callbacks.

    ``put`` never blocks (it takes an uncontended lock for a few
    microseconds); when the ring is full the oldest item is dropped and
    counted in ``overflow``.
    """

    capacity: int = 65536
    overflow: int = 0
    _items: deque[tuple[str, bytes]] = field(init=False)
    _ready: threading.Condition = field(init=False)
    _alive: set[str] = field(init=False)
    _changes: list[tuple[str, bool]] = field(init=False)

    def __post_init__(self) -> None:
        self._items = deque(maxlen=self.capacity)
        self._ready = threading.Condition(threading.Lock())
        self._alive = set()
        self._changes = []
        self.generation = 0  # bumped at every liveliness change, for callers' caches
        self.last_arrival = 0.0

    def liveliness_callback(self, sample: zenoh.Sample) -> None:
        """A liveliness subscriber callback: track which tokens exist, wake the loop."""
        try:
            key, gone = str(sample.key_expr), sample.kind == zenoh.SampleKind.DELETE
        except Exception:
            return
        with self._ready:
            if gone:
                self._alive.discard(key)
            else:
                self._alive.add(key)
            self._changes.append((key, not gone))
            self.generation += 1
            self._ready.notify()

    def alive(self) -> set[str]:
        """The liveliness tokens currently seen."""
        with self._ready:
            return set(self._alive)

    def liveliness_changes(self) -> list[tuple[str, bool]]:
        """``(key, alive)`` events since the last call, oldest first."""
        with self._ready:
            changes, self._changes = self._changes, []
            return changes

    def callback(self, sample: zenoh.Sample) -> None:
        """A Zenoh subscriber callback: copy the key and bytes, wake the loop."""
        try:
            item = (str(sample.key_expr), sample.payload.to_bytes())
        except Exception:  # never let anything escape into Zenoh's thread
            return
        with self._ready:
            if len(self._items) == self.capacity:
                self.overflow += 1
            self._items.append(item)
            self._ready.notify()

    def stamping_callback(self, sample: zenoh.Sample) -> None:
        """:meth:`callback` that also notes the arrival time in ``last_arrival``
        (monotonic seconds): when the newest sample came, not when it was handled."""
        self.last_arrival = time.monotonic()
        self.callback(sample)

    def get(self, timeout: float) -> tuple[str, bytes] | None:
        """The oldest item, waiting up to ``timeout`` seconds; ``None`` if none came."""
        with self._ready:
            if not self._items:
                self._ready.wait(timeout)
            return self._items.popleft() if self._items else None

    def take(self, timeout: float) -> list[tuple[str, bytes]]:
        """Everything waiting, after waiting up to ``timeout`` s for the first item."""
        with self._ready:
            if not self._items:
                self._ready.wait(timeout)
            items = list(self._items)
            self._items.clear()
            return items

    def drain(self) -> list[tuple[str, bytes]]:
        with self._ready:
            items = list(self._items)
            self._items.clear()
            return items

    def reset(self) -> None:
        """Forget everything, liveliness too: for a session opened again, whose own
        liveliness subscriber reports the tokens that exist now."""
        with self._ready:
            self._items.clear()
            self._alive.clear()
            self._changes.clear()
            self.generation += 1


class Rejections:
    """Counts refused messages by reason and logs each reason at most every ``interval`` s.

    A flood of bad messages then costs a counter increment each, not a log line each.
    """

    def __init__(self, counters: Counter[str], logger: logging.Logger, who: str,
                 interval: float = 10.0) -> None:
        self.counters, self.logger, self.who, self.interval = counters, logger, who, interval
        self._reported: dict[str, float] = {}

    def __call__(self, reason: str, detail: str) -> None:
        self.counters["rejected"] += 1
        self.counters[f"rejected_{reason}"] += 1
        now = time.monotonic()
        if now - self._reported.get(reason, -1e9) > self.interval:
            self._reported[reason] = now
            self.logger.warning(
                "%s rejected a message (%s); counted, logged at most every %.0f s",
                self.who, detail, self.interval,
            )


class Outbox:
    """Messages held back by injected delay, put when due (see :mod:`agent.faults`).

    The owning loop calls :meth:`flush` whenever it wakes and bounds its waits
    by :meth:`next_due`, so a delayed message leaves on time without a thread.
    """

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, zenoh.Publisher, bytes]] = []
        self._sequence = 0
        #: payload bytes put, by kind (``bytes_sent_<kind>``), counted as they are given
        self.bytes_sent: Counter[str] = Counter()

    def send(self, publisher: zenoh.Publisher, payload: bytes, delays: list[float],
             kind: str = "other") -> int:
        """Put now (delay 0) or schedule each copy; returns the number of copies."""
        now = time.monotonic()
        self.bytes_sent[f"bytes_sent_{kind}"] += len(payload) * len(delays)
        for delay in delays:
            if delay <= 0:
                publisher.put(payload)
            else:
                self._sequence += 1
                heapq.heappush(self._heap, (now + delay, self._sequence, publisher, payload))
        return len(delays)

    def put(self, publisher: zenoh.Publisher, payload: bytes, kind: str) -> None:
        """Put one copy now, counted."""
        self.bytes_sent[f"bytes_sent_{kind}"] += len(payload)
        publisher.put(payload)

    def flush(self) -> None:
        now = time.monotonic()
        while self._heap and self._heap[0][0] <= now:
            _, _, publisher, payload = heapq.heappop(self._heap)
            publisher.put(payload)

    def next_due(self) -> float | None:
        return self._heap[0][0] if self._heap else None

    def wait_bound(self, until: float) -> float:
        """Seconds to wait at most: up to ``until`` or the next due message."""
        due = self.next_due()
        horizon = until if due is None else min(until, due)
        return max(0.0, horizon - time.monotonic())
