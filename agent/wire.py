"""The wire, counted: what the edge messages of a run weigh (``docs/metrics.md``).

Agent processes count the payload bytes they put, by kind (counters
``bytes_sent_<kind>``, ``bytes_received_<kind>``, ``edge_messages_sent``); the
in-process engine counts the encoded size of every edge message the
processes would put (:func:`agent.codec.edge_message_size`, the same codec),
so a fault-free lockstep run and the sim of its ``run.toml`` report the
same ``edge_bytes``. :func:`wire_summary` is the ``"wire"`` block of
``summary.json`` in both.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from agent.arrays import AnyArray, FloatArray, IntArray
from agent.codec import Shapes, edge_message_size


class EdgeWire:
    """The edge bytes and messages of a run, round by round."""

    def __init__(self, shapes: Shapes) -> None:
        self.shapes = shapes
        self.bytes = 0
        self.messages = 0

    def count(self, step: int, rnd: int, values: Mapping[str, AnyArray],
              copies: IntArray) -> None:
        """Add one round: agent ``a`` sends ``copies[a]`` messages of ``values[...][a]``."""
        senders = np.flatnonzero(copies)
        if not len(senders):
            return
        if "flood" not in values:
            # fixed-size fields: one size per sender width class, never per message
            size = self._fixed_size(step, rnd)
            total = int(copies.sum())
            self.bytes += size * total + self._wide_senders(senders, copies, size, step, rnd)
            self.messages += total
            return
        for agent in senders:
            one = {name: value[agent] for name, value in values.items()}
            size = edge_message_size(int(agent), step, rnd, one, self.shapes)
            self.bytes += size * int(copies[agent])
            self.messages += int(copies[agent])

    def _fixed_size(self, step: int, rnd: int, sender: int = 0) -> int:
        template = {name: np.zeros(self.shapes.channels) if vector else 0.0
                    for name, vector in self.shapes.fields}
        return edge_message_size(sender, step, rnd, template, self.shapes)

    def _wide_senders(self, senders: IntArray, copies: IntArray, size: int, step: int,
                      rnd: int) -> int:
        """What senders of index 128 and up add (their ``from`` takes more bytes)."""
        extra = 0
        for agent in senders[senders >= 128]:
            extra += (self._fixed_size(step, rnd, int(agent)) - size) * int(copies[agent])
        return extra

    def count_fault_free(self, steps: int, rounds: int,
                         out_degree: FloatArray | IntArray) -> None:
        """Every round of steps ``0 .. steps`` with every message sent once (the operator
        kernel, which forms no messages)."""
        degree = np.asarray(out_degree, dtype=np.int64)
        senders = np.flatnonzero(degree)
        # a fixed-size message's length changes only where step's msgpack width does
        bounds = [0, 128, 256, 65536, 2**32]
        for low, high in zip(bounds, bounds[1:], strict=False):
            if low > steps:
                break
            count = min(high, steps + 1) - low
            for rnd in range(rounds):
                size = self._fixed_size(low, rnd)
                per_step = size * int(degree.sum()) + self._wide_senders(
                    senders, degree, size, low, rnd)
                self.bytes += per_step * count
                self.messages += int(degree.sum()) * count


def wire_summary(edge_bytes: int, edge_messages: int, agent_steps: int, rate: float,
                 counters: Mapping[str, int] | None = None,
                 agent_counters: Mapping[str, int] | None = None) -> dict[str, Any]:
    """The ``"wire"`` block of ``summary.json``.

    ``edge_bytes_per_agent_step = edge_bytes / agent_steps``; in the processes
    (``counters``: every process's counts summed, ``agent_counters``: the agents'
    alone) also ``bytes_sent`` and ``bytes_received`` of every kind and
    ``bytes_per_agent_second``, what one agent puts per second at ``runtime.rate``.
    """
    per_step = edge_bytes / max(1, agent_steps)
    wire: dict[str, Any] = {
        "edge_bytes": int(edge_bytes),
        "edge_messages": int(edge_messages),
        "edge_bytes_per_agent_step": round(per_step, 1),
        "edge_bytes_per_agent_second": round(per_step * rate, 1),
    }
    if counters is not None:
        sent = sum(v for k, v in counters.items() if k.startswith("bytes_sent_"))
        wire["bytes_sent"] = int(sent)
        wire["bytes_received"] = int(sum(v for k, v in counters.items()
                                         if k.startswith("bytes_received_")))
        wire["bytes_sent_by_kind"] = {k.removeprefix("bytes_sent_"): int(v)
                                      for k, v in sorted(counters.items())
                                      if k.startswith("bytes_sent_")}
        by_agents = sum(v for k, v in (agent_counters or {}).items()
                        if k.startswith("bytes_sent_"))
        wire["bytes_per_agent_second"] = round(by_agents / max(1, agent_steps) * rate, 1)
    return wire


def wire_line(summary: Mapping[str, Any]) -> str:
    """The printed line: edge bytes per agent-step and kB/s per agent at the run's rate."""
    wire = summary.get("wire")
    if not wire:
        return ""
    rate = summary.get("config", {}).get("runtime", {}).get("rate")
    line = (f"  wire: {wire['edge_bytes_per_agent_step']:.0f} edge bytes per agent-step, "
            f"{wire['edge_bytes_per_agent_second'] / 1000:.3g} kB/s per agent at "
            f"{rate:g} steps/s" if rate else "")
    if "bytes_per_agent_second" in wire:
        line += f" ({wire['bytes_per_agent_second'] / 1000:.3g} kB/s of every kind)"
    return line + "\n"
