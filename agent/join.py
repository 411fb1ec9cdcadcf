"""How an agent process joins a run: session, agreement with the world, its index, its routes.

1. Open the session and declare every subscriber and publisher of the agent.
2. Ask the world for its run description (the queryable ``world/run``) and
   compare it with this process's own; a difference is refused before step 0,
   naming the first differing keys, and so is a world on another protocol
   version.
3. Check that no other process holds this agent index (liveliness tokens
   carry the process's life), then wait until every edge and the command have
   a subscriber, so that no message of a lockstep run is lost, and announce
   this agent with its token. A second process that claims the index is
   refused. If two claim it at the same moment, or the claim check missed the
   other (it asks only the peers this session reaches yet), the one that started
   later steps back as soon as it sees the other (:func:`rival_lives`; lives are
   start times).

A link that gossip failed to open (seen with authentication, when two peers
dial each other at once) is not retried by Zenoh, so after a while the
session is opened again.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, cast

from agent import codec
from agent.codec import RunMessage
from agent.errors import ConfigError
from agent.keys import Keys, default_prefix
from agent.peer import Peer
from agent.snapshot import SnapshotServer
from agent.spec import RunSpec, differences
from agent.transport import Endpoints, open_session, publisher_options, undeclare_all

if TYPE_CHECKING:  # pragma: no cover - typing only
    import zenoh

log = logging.getLogger("flowswarm.agent")


class RunMismatchError(ConfigError):
    """This process's run description, version or agent index disagrees with the run's."""


class WorldGoneError(RuntimeError):
    """The world left before this agent could join."""


#: Lives are 32-bit: milliseconds of Unix time, modulo this.
LIFE_MODULUS = 2**32


def new_life() -> int:
    """This process's incarnation: its start in milliseconds of Unix time, mod 2^32.

    Time-ordered, so that of two processes claiming one agent index the one
    that started later can be told apart and steps back (:func:`started_before`);
    a restart always gets a new life.
    """
    return int(time.time() * 1000) % LIFE_MODULUS


def started_before(life: int, other: int) -> bool:
    """Whether ``life`` started before ``other`` (serial-number order: lives wrap every
    49.7 days, and two lives compared are at most a few weeks apart)."""
    return life != other and (other - life) % LIFE_MODULUS < LIFE_MODULUS // 2


def fetch_run(session: zenoh.Session, keys: Keys, deadline: float,
              interrupted: threading.Event) -> RunMessage | None:
    """The world's run description, asking until ``deadline``; ``None`` if no world answered.

    Raises
    ------
    RunMismatchError
        The world speaks another protocol version (both are named).
    """
    while time.monotonic() < deadline and not interrupted.is_set():
        for reply in session.get(keys.run, timeout=2.0):
            if reply.ok is None:
                continue
            try:
                message = cast(RunMessage, codec.decode(reply.ok.payload.to_bytes(), "run",
                                                        "world", None))
            except codec.WireError as error:
                if error.reason == "version":
                    raise RunMismatchError(f"the world {error}; run both from the same "
                                           "flowswarm version") from None
                log.warning("ignored a malformed run description: %s", error)
                continue
            return message
        time.sleep(0.2)
    return None


def check_agreement(spec: RunSpec, world: RunMessage, who: str) -> None:
    """Refuse a run description that differs from the world's, naming the first keys."""
    found = differences(spec.shared_dict(), world.run)
    if found:
        pairs = "; ".join(item.replace(" | ", " here, ", 1) + " in the world's run"
                          for item in found)
        raise RunMismatchError(
            f"{who} is refused: its run description differs from the world's: {pairs}. "
            "Start every process from the same run file (run.toml of the world's run "
            "directory), or pass --run-from-world"
        )


@dataclass
class JoinedSession:
    """An agent's open session with everything declared, closed on exit."""

    session: zenoh.Session
    peer: Peer
    life: int
    edge_publishers: dict[int, zenoh.Publisher]
    command_publisher: zenoh.Publisher
    state_publisher: zenoh.Publisher
    subscribers: list[zenoh.Subscriber[None] | zenoh.Queryable[None]]
    world_timeout: float
    #: the final state's publisher: it never drops (the state publisher does in realtime)
    final_state_publisher: zenoh.Publisher | None = None
    token: zenoh.LivelinessToken | None = None
    claim: zenoh.LivelinessToken | None = None
    #: this agent's filter snapshot, answered on its snapshot key (``agent.snapshot``)
    snapshots: SnapshotServer | None = None
    world_gone_since: float | None = field(default=None)

    def world_lost(self) -> bool:
        """Whether the world's liveliness token has been gone for ``world_timeout``."""
        present = bool(self.peer.keys.alive_indices(self.peer.inbox.alive(), role="world"))
        now = time.monotonic()
        if present:
            self.world_gone_since = None
            return False
        if self.world_gone_since is None:
            self.world_gone_since = now
        return now - self.world_gone_since >= self.world_timeout

    def close(self) -> None:
        undeclare_all([*self.subscribers, self.claim, self.token])
        self.session.close()  # type: ignore[no-untyped-call]  # (zenoh's stub: no annotation)

    def __enter__(self) -> JoinedSession:
        return self

    def __exit__(self, *_exc: object) -> None:
        time.sleep(0.2)  # let the final state leave before the session closes
        self.close()


def _declare(session: zenoh.Session, spec: RunSpec, agent_id: int,
             life: int) -> JoinedSession:
    keys = Keys(default_prefix(spec.runtime.run_id))
    peer = Peer(keys, codec.Shapes.of(spec, signed=spec.roles), f"agent {agent_id}", log)
    inbox = peer.inbox
    subscribers: list[zenoh.Subscriber[None] | zenoh.Queryable[None]] = [
        # fixes are stamped on arrival: a realtime step's deadline counts from then
        session.declare_subscriber(keys.fix(agent_id), inbox.stamping_callback),
        session.declare_subscriber(keys.control, inbox.callback),
        # one subscriber for all in-edges: one callback thread, not one per neighbour;
        # a sender that is not an in-neighbour is rejected (and counted) on receipt
        session.declare_subscriber(keys.edges_to(agent_id), inbox.callback),
        # neighbours that die are not waited for; a world that dies ends the run
        session.liveliness().declare_subscriber(keys.alive_role("agent"),
                                                inbox.liveliness_callback, history=True),
        session.liveliness().declare_subscriber(keys.alive_role("world"),
                                                inbox.liveliness_callback, history=True),
        session.liveliness().declare_subscriber(keys.claims_of(agent_id),
                                                inbox.liveliness_callback, history=True),
    ]
    snapshots = SnapshotServer(agent_id, keys.snapshot(agent_id))
    subscribers.append(session.declare_queryable(keys.snapshot(agent_id), snapshots.reply))
    options = publisher_options(spec.runtime.clock)
    edges = {dst: session.declare_publisher(keys.edge(agent_id, dst), **options)
             for dst in spec.graph.out_neighbours[agent_id]}
    command = session.declare_publisher(keys.command(agent_id), **options)
    # the world's metrics need every state: in lockstep none is dropped; in realtime a
    # blocked put would stall a healthy agent while another host's link is down (measured:
    # agents on the healthy host 6 s behind), so only the final state blocks there
    state = session.declare_publisher(keys.state(agent_id), **options)
    final_state = session.declare_publisher(keys.state(agent_id), **publisher_options("lockstep"))
    return JoinedSession(session, peer, life, edges, command, state, subscribers,
                         float(spec.runtime.world_timeout), final_state, snapshots=snapshots)


def _claimed_by_others(session: zenoh.Session, keys: Keys, agent_id: int,
                       life: int) -> set[int]:
    """Lives of other processes holding a claim on ``agent_id``."""
    found = [str(reply.ok.key_expr) for reply in
             session.liveliness().get(keys.claims_of(agent_id), timeout=2.0)
             if reply.ok is not None]
    return keys.claim_lives(found).get(agent_id, set()) - {life}


def _routes_up(joined: JoinedSession, deadline: float,
              interrupted: threading.Event) -> list[zenoh.Publisher]:
    """Publishers still without a subscriber at ``deadline`` (empty when all are matched).

    Gives up early when the world's token goes away: the run it agreed to is over.
    """
    waiting = [*joined.edge_publishers.values(), joined.command_publisher]
    keys, inbox = joined.peer.keys, joined.peer.inbox
    seen = False  # a session opened again hears the world's token only after a moment
    while waiting and time.monotonic() < deadline and not interrupted.is_set():
        present = bool(keys.alive_indices(inbox.alive(), role="world"))
        if seen and not present:
            raise WorldGoneError("the world's liveliness token went away while this agent "
                                 "waited for routes to its neighbours")
        seen = seen or present
        # (zenoh's stub types matching_status as a bool; it is a MatchingStatus)
        waiting = [p for p in waiting
                   if not p.matching_status.matching]  # type: ignore[attr-defined]
        time.sleep(0.01)
    return waiting


def join(spec: RunSpec, agent_id: int, endpoints: Endpoints,
         interrupted: threading.Event) -> JoinedSession | None:
    """Join the run as agent ``agent_id``; ``None`` if it could not in ``join_timeout``.

    Raises
    ------
    RunMismatchError
        The run description or protocol version differs from the world's, or
        another process holds this agent index.
    """
    keys = Keys(default_prefix(spec.runtime.run_id))
    who = f"agent {agent_id}"
    timeout = float(spec.runtime.join_timeout)
    deadline = time.monotonic() + timeout
    retry_after = min(5.0, timeout / 2)
    life = new_life()
    agreed, previous = False, None
    while True:
        joined = _declare(open_session(endpoints), spec, agent_id, life)
        try:
            if not agreed:
                world = fetch_run(joined.session, keys, deadline, interrupted)
                if world is None:
                    log.error("%s: no world answered on %s within %.0f s (a world of another "
                              "flowswarm version may not answer: check both)", who, keys.run,
                              timeout)
                    joined.close()
                    return None
                check_agreement(spec, world, who)
                agreed = True
            _claim(joined, keys, agent_id, life, who, first=previous is None)
            if previous is not None:
                # the new session holds the claim now: another process asking meanwhile
                # always found one of them
                previous.close()
                previous = None
            try:
                waiting = _routes_up(joined, min(deadline, time.monotonic() + retry_after),
                                     interrupted)
            except WorldGoneError as error:
                log.error("%s: %s; exiting", who, error)
                joined.close()
                return None
            if not waiting:
                return _announce(joined, keys, agent_id, life, who)
        except BaseException:
            joined.close()
            if previous is not None:
                previous.close()
            raise
        names = ", ".join(str(p.key_expr) for p in waiting)
        if time.monotonic() >= deadline or interrupted.is_set():
            joined.close()
            log.error("%s: no subscriber for %s after %.0f s", who, names, timeout)
            return None
        log.warning("%s: no route yet to %s; opening the session again", who, names)
        previous = joined


def _claim(joined: JoinedSession, keys: Keys, agent_id: int, life: int, who: str,
           first: bool) -> None:
    """Take the agent index (refused if another process holds it) with a claim token."""
    if first and _claimed_by_others(joined.session, keys, agent_id, life):
        raise RunMismatchError(f"{who} is refused: another process already runs agent "
                               f"{agent_id} in run {keys.prefix}")
    joined.claim = joined.session.liveliness().declare_token(keys.claim(agent_id, life))


def _announce(joined: JoinedSession, keys: Keys, agent_id: int, life: int,
              who: str) -> JoinedSession:
    joined.token = joined.session.liveliness().declare_token(keys.alive("agent", agent_id,
                                                                        life))
    return joined


def rival_lives(joined: JoinedSession, agent_id: int) -> set[int]:
    """Other lives holding this agent's index, as this process's liveliness view has them
    (two processes that claimed it at the same moment see each other here)."""
    keys = joined.peer.keys
    lives = keys.claim_lives(joined.peer.inbox.alive()).get(agent_id, set())
    return lives - {joined.life}
