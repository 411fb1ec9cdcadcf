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

import numpy as np

from agent.codec import Shapes, edge_message_size


class EdgeWire:
    """The edge bytes and messages of a run, round by round."""

    def __init__(self, shapes: Shapes) -> None:
        self.shapes = shapes
        self.bytes = 0
        self.messages = 0

    def count(self, step: int, rnd: int, values: Mapping[str, np.ndarray],
              copies: np.ndarray) -> None:
        """Add one round: agent ``a`` sends ``copies[a]`` messages of ``values[...][a]``."""
        for agent in np.flatnonzero(copies):
            one = {name: value[agent] if value.dtype == object or value.ndim > 1
                   else float(value[agent]) for name, value in values.items()}
            size = edge_message_size(int(agent), step, rnd, one, self.shapes)
            self.bytes += size * int(copies[agent])
            self.messages += int(copies[agent])

    def count_fault_free(self, steps: int, rounds: int, out_degree: np.ndarray) -> None:
        """Every round of steps ``0 .. steps`` with every message sent once (the operator
        kernel, which forms no messages)."""
        template = {name: np.zeros((1, self.shapes.channels)) if vector else np.zeros(1)
                    for name, vector in self.shapes.fields}
        degree = np.asarray(out_degree, dtype=np.int64)
        for step in range(steps + 1):
            for rnd in range(rounds):
                for agent in np.flatnonzero(degree):
                    one = {name: value[0] if value.ndim > 1 else float(value[0])
                           for name, value in template.items()}
                    size = edge_message_size(int(agent), step, rnd, one, self.shapes)
                    self.bytes += size * int(degree[agent])
                    self.messages += int(degree[agent])


def wire_summary(edge_bytes: int, edge_messages: int, agent_steps: int, rate: float,
                 counters: Mapping[str, int] | None = None,
                 agent_counters: Mapping[str, int] | None = None) -> dict:
    """The ``"wire"`` block of ``summary.json``.

    ``edge_bytes_per_agent_step = edge_bytes / agent_steps``; in the processes
    (``counters``: every process's counts summed, ``agent_counters``: the agents'
    alone) also ``bytes_sent`` and ``bytes_received`` of every kind and
    ``bytes_per_agent_second``, what one agent puts per second at ``runtime.rate``.
    """
    per_step = edge_bytes / max(1, agent_steps)
    wire = {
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


def wire_line(summary: dict) -> str:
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
