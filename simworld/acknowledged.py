"""The measurements the centralized filter counts under flooding: those the swarm holds.

What was never measured does not exist: an agent that is stalled, crashed or cut off
makes no measurement item, so the centralized filter -- the yardstick of every run --
counts agent ``k``'s measurement of step ``s`` only once ``k`` has said it made it
(its command for step ``s`` or a later one names ``s``: :class:`agent.codec.CommandMessage`
``measured`` and ``earlier``). An item is a fact (:class:`agent.flooding.ItemTable`), so
its information is formed from the item whenever it is acknowledged. The world and the
engine count the same way, so a lockstep run and the engine still agree bit for bit.
"""

from __future__ import annotations

import numpy as np

from agent.codec import MEASURED_BITS
from agent.information import CentralizedFilter


class Acknowledged:
    """Which agents' items the centralized filter has counted, step by step."""

    def __init__(self, agents: int) -> None:
        self.agents = agents
        self.counted: dict[int, np.ndarray] = {}  # step -> bool per agent

    def count(self, centralized: CentralizedFilter, method, table,
              acknowledged: dict[int, np.ndarray]) -> CentralizedFilter:
        """Add the items ``acknowledged`` (step -> bool per agent) newly names, oldest step
        first, one update per step; ``table`` holds the items (an ItemTable)."""
        for step in sorted(acknowledged):
            counted = self.counted.setdefault(step, np.zeros(self.agents, dtype=bool))
            new = acknowledged[step] & ~counted & table.exists[:, step]
            if not new.any():
                continue
            rows = np.zeros((self.agents, method.item_channels(table.records[:1, 0]).shape[1]))
            rows[new] = method.item_channels(table.records[np.flatnonzero(new), step])
            centralized = centralized.update(rows)
            counted |= new
        return centralized


def acknowledged_steps(step: int, measured: int, earlier: tuple[int, ...] = ()) -> list[int]:
    """The steps a command of ``step`` names: its ``measured`` bits, and ``earlier``."""
    return [step - bit for bit in range(MEASURED_BITS) if measured >> bit & 1] + [
        s for s in earlier if s < step]
