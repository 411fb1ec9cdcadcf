"""Filter snapshots: a restarted PI agent starts from a neighbour's ``I, i``.

The PI consensus tracks each step's inputs and every agent integrates
``I_k += N Cbar_k`` (``docs/method.md`` section 7); what the swarm measured lives
only in those integrals. A process that crashed and was restarted starts from the
prior: it would fly on an estimate missing everything measured before. So every
agent answers a query on ``<prefix>/agent/<k>/snapshot`` with its newest
``(step, I_k, i_k)`` (:class:`~agent.codec.SnapshotMessage`), and a restarted one
asks its in-neighbours and takes the newest valid answer. A malformed answer is
rejected and counted like any message; none at all leaves the agent as it was.

Cumulative methods (ratio, finite_time) rebuild ``I`` from the consensus of running
totals every step and flooding rebuilds it from the items, so only the PI takes one.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, cast

from agent import codec
from agent.arrays import ComplexArray, FloatArray
from agent.codec import Shapes, SnapshotMessage
from agent.keys import Keys

if TYPE_CHECKING:  # pragma: no cover - typing only
    import zenoh

log = logging.getLogger("flowswarm.agent")

#: How long a restarted agent waits for its neighbours' snapshots (it is behind anyway).
ASK_TIMEOUT = 1.0


class SnapshotServer:
    """Holds an agent's newest ``(step, I, i)`` and answers queries for it.

    :meth:`reply` runs on a Zenoh thread: it only encodes what :meth:`hold` left
    (new arrays every step, never changed in place) and replies.
    """

    def __init__(self, agent_id: int, key: str) -> None:
        self.agent_id, self.key = agent_id, key
        self._held: tuple[int, FloatArray, ComplexArray, FloatArray | None] | None = None
        self._lock = threading.Lock()
        self.served = 0

    def hold(self, step: int, information: FloatArray, vector: ComplexArray,
             tau: FloatArray | None = None) -> None:
        with self._lock:
            self._held = (int(step), information, vector, tau)

    def reply(self, query: zenoh.Query) -> None:
        with self._lock:
            held = self._held
        if held is None:
            return  # nothing yet: the asker tries another neighbour
        step, information, vector, tau = held
        query.reply(self.key, SnapshotMessage(self.agent_id, step, information,
                                              vector, tau).encode())
        self.served += 1


def ask_neighbours(session: zenoh.Session, keys: Keys, shapes: Shapes, neighbours: list[int],
                   reject: Callable[[str, str], None],
                   timeout: float = ASK_TIMEOUT) -> SnapshotMessage | None:
    """The newest valid snapshot among ``neighbours``' answers, or ``None``.

    ``reject(reason, detail)`` counts a malformed answer (a :class:`codec.WireError`).
    """
    newest: SnapshotMessage | None = None
    asked: list[tuple[int, zenoh.Handler[zenoh.Reply]]] = []
    for neighbour in neighbours:  # all asked at once: the wait is one timeout, not one each
        try:
            asked.append((neighbour, session.get(keys.snapshot(neighbour), timeout=timeout)))
        except Exception as error:  # a neighbour that cannot answer is no snapshot
            log.debug("snapshot query to agent %d failed: %s", neighbour, error)
    for neighbour, replies in asked:
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                message = cast(SnapshotMessage, codec.decode(
                    reply.ok.payload.to_bytes(), "snapshot", neighbour, shapes))
            except codec.WireError as error:
                reject(error.reason, f"snapshot of agent {neighbour}: {error}")
                continue
            if newest is None or message.step > newest.step:
                newest = message
    return newest
