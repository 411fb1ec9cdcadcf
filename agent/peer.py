"""The message loop every process shell shares: inbox in, decoded messages out, counted.

A :class:`Peer` owns an :class:`agent.transport.Inbox` that Zenoh callbacks
fill (they never block), an :class:`agent.transport.Outbox` for messages
held back by injected delay, and the counters. :meth:`Peer.pump` takes
samples off the inbox on the process's own thread, parses the key, decodes
and validates the payload (:func:`agent.codec.decode`) and hands the typed
message to the handler registered for its kind; anything invalid is dropped
and counted by reason, never raised.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from agent import codec
from agent.keys import Keys
from agent.transport import Inbox, Outbox, Rejections

#: ``handler(message, ids)`` for a decoded message; ``ids`` are the key's indices. The
#: message is of its kind's class (:data:`agent.codec.MESSAGES`), which only the kind it is
#: registered for says: hence ``Any``.
Handler = Callable[[Any, tuple[int, ...]], None]


@dataclass
class Peer:
    """Decoding and dispatch of one process's incoming samples.

    Parameters
    ----------
    keys : Keys
    shapes : codec.Shapes
    who : str
        Name in log lines (``"agent 3"``, ``"world"``).
    logger : logging.Logger
    """

    keys: Keys
    shapes: codec.Shapes
    who: str
    logger: logging.Logger
    inbox: Inbox = field(default_factory=Inbox)
    outbox: Outbox = field(default_factory=Outbox)
    counters: Counter[str] = field(default_factory=Counter)
    handlers: dict[str, Handler] = field(default_factory=dict)
    #: per kind: the senders allowed (edge messages: the in-neighbours)
    allowed: dict[str, frozenset[int]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.reject = Rejections(self.counters, self.logger, self.who)
        # a process hears the same few keys again
        self._parsed: dict[str, tuple[str, tuple[int, ...]]] = {}

    def on(self, kind: str, handler: Handler, allowed: frozenset[int] | None = None) -> None:
        """Call ``handler`` for every valid message of ``kind``."""
        self.handlers[kind] = handler
        if allowed is not None:
            self.allowed[kind] = allowed

    def handle(self, key: str, payload: bytes) -> None:
        """Decode one sample and dispatch it, or count why it was dropped."""
        parsed = self._parsed.get(key)
        if parsed is None:
            parsed = self.keys.parse(key)
            if parsed is not None and len(self._parsed) < 10_000:  # a flood of odd keys
                self._parsed[key] = parsed                         # must not grow it
        if parsed is None or parsed[0] not in self.handlers:
            self.reject("key", f"unexpected key {key}")
            return
        kind, ids = parsed
        self.counters[f"bytes_received_{kind}"] += len(payload)
        sender: int | str = ids[0] if kind in ("edge", "cmd", "state") else "world"
        try:
            message = codec.decode(payload, kind, sender, self.shapes,
                                   allowed_senders=self.allowed.get(kind))
        except codec.WireError as error:
            self.reject(error.reason, str(error))
            return
        self.handlers[kind](message, ids)

    def pump(self, until: float, done: Callable[[], bool]) -> bool:
        """Handle samples until ``done()`` or the monotonic deadline ``until``.

        Past the deadline what already waits is still handled (it may complete
        the condition), so a process that runs late still hears its peers.
        """
        while True:
            self.outbox.flush()
            if done():
                return True
            remaining = until - time.monotonic()
            if remaining <= 0:
                self.drain()
                return done()
            for key, payload in self.inbox.take(min(self.outbox.wait_bound(until), 0.5)):
                self.handle(key, payload)

    def drain(self) -> None:
        """Handle every sample already waiting, without waiting for more."""
        self.outbox.flush()
        for key, payload in self.inbox.drain():
            self.handle(key, payload)
