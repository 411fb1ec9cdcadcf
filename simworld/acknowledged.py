"""The measurements the centralized filter counts: those the agents made.

What was never measured does not exist: an agent that is stalled, crashed or cut off
measures nothing, so the centralized filter -- the yardstick of every run -- counts
agent ``k``'s measurement of step ``s`` only once ``k`` has said it made it: its command
for step ``s`` or a later one names ``s`` (:class:`agent.codec.CommandMessage`
``measured`` and ``earlier``). The world and the engine count the same way, so a
lockstep run and the engine still agree bit for bit.

A flooding item is a fact (:class:`agent.flooding.ItemTable`), so its information is
formed from the item whenever it is acknowledged; the other methods' inputs are kept
for :data:`KEPT_STEPS` steps.
"""

from __future__ import annotations

import numpy as np

from agent.codec import MEASURED_BITS
from agent.information import CentralizedFilter

#: Steps a measurement waits for its acknowledgement (other methods than flooding).
KEPT_STEPS = 256


class Acknowledged:
    """Which agents' measurements the centralized filter has counted, step by step."""

    def __init__(self, agents: int, method) -> None:
        self.agents, self.method = agents, method
        self.counted: dict[int, np.ndarray] = {}  # step -> bool per agent
        self.rows: dict[int, np.ndarray] = {}     # step -> filter inputs (not flooding)

    def hold(self, step: int, rows: np.ndarray) -> None:
        """The filter inputs of every agent at ``step`` (``(N, d)``), until acknowledged."""
        if not self.method.shares_measurements:
            self.rows[step] = rows
            self.rows.pop(step - KEPT_STEPS, None)
            self.counted.pop(step - KEPT_STEPS, None)
        # a flooding item can be acknowledged any time later (an agent stopped for longer
        # than KEPT_STEPS steps names it when it is back): what was counted is kept for the
        # whole run (N booleans a step), so it is counted once, never twice or not at all

    def count(self, centralized: CentralizedFilter, acknowledged: dict[int, np.ndarray],
              table=None, now: int | None = None, discount: float = 1.0) -> CentralizedFilter:
        """Add what ``acknowledged`` (step -> bool per agent) newly names, oldest step
        first, one update per step; ``table`` holds a flooding run's items. With a
        forgetting filter (``discount`` < 1) a measurement of step ``s`` counted at step
        ``now`` weighs ``discount^(now - s)``."""
        for step in sorted(acknowledged):
            counted = self.counted.setdefault(step, np.zeros(self.agents, dtype=bool))
            new = acknowledged[step] & ~counted
            if table is not None:
                new &= table.exists[:, step]
            elif step not in self.rows:
                continue
            if not new.any():
                continue
            if table is not None:
                rows = np.zeros((self.agents, self.rows_width(table)))
                rows[new] = self.method.item_channels(table.records[np.flatnonzero(new), step])
            else:
                rows = self.rows[step] * new[:, None]
            if discount != 1.0 and now is not None and step < now:
                rows = rows * discount ** (now - step)
            centralized = centralized.update(rows)
            counted |= new
        return centralized

    def rows_width(self, table) -> int:
        return self.method.item_channels(table.records[:1, 0]).shape[1]


def acknowledged_steps(step: int, measured: int, earlier: tuple[int, ...] = ()) -> list[int]:
    """The steps a command of ``step`` names: its ``measured`` bits, and ``earlier``."""
    return [step - bit for bit in range(MEASURED_BITS) if measured >> bit & 1] + [
        s for s in earlier if s < step]
