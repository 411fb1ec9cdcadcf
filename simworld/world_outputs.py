"""The world's outputs: recorded steps, the agents' states matched to them, and the files.

The world keeps a snapshot of every recorded step (true state, centralized
filter, the inputs the agents average, the commands). A snapshot is recorded
once the agents' states of that step are in, or once it is old enough that
the missing ones are not coming (the agent's newest earlier state stands in).
The recorded steps are written as they go, every few seconds, marked
``"complete": false``, so that a world that dies outright leaves what it had;
the last write is complete, or says which step the run reached.
"""

from __future__ import annotations

import os
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agent import __version__
from agent.incidents import rejection_incidents
from agent.information import CentralizedFilter
from agent.spec import RunSpec
from agent.wire import wire_summary
from simworld.flowfields import Flowfield
from simworld.outputs import write_summary, write_timeseries
from simworld.recorder import Recorder, build_summary
from simworld.truth import Truth
from simworld.world_state import WorldState

#: Recorded steps after which a snapshot no longer waits for late agent states.
SETTLE_STEPS = 20
#: Wall seconds between partial writes.
PARTIAL_EVERY = 2.0


@dataclass
class Snapshot:
    """What the world knows of one recorded step."""

    t: float
    positions: np.ndarray
    headings: np.ndarray
    centralized: CentralizedFilter
    targets: np.ndarray
    commands: np.ndarray


class Outputs:
    """Snapshots of the recorded steps, turned into ``summary.json`` and ``timeseries.npz``."""

    def __init__(self, spec: RunSpec, flow: Flowfield, out: Path) -> None:
        self.spec, self.flow, self.out = spec, flow, out
        self.recorder = Recorder(spec, flow)
        self.map_steps = self.recorder.map_steps()
        self.snapshots: dict[int, Snapshot] = {}
        self.recorded = -1
        self.incomplete = 0
        n, size, channels = spec.agents, spec.basis.size, spec.layout.channels
        self.estimates = np.zeros((n, size), dtype=complex)
        self.averages = np.zeros((n, channels))
        self.last_write = time.monotonic()
        self._writer: threading.Thread | None = None

    def snapshot(self, step: int, truth: Truth, centralized: CentralizedFilter,
                 targets: np.ndarray, commands: np.ndarray) -> None:
        every = int(self.spec.output.metrics_every)
        if step % every == 0 or step == self.spec.steps:
            self.snapshots[step] = Snapshot(
                truth.time, truth.position.copy(), truth.heading.copy(), centralized,
                targets[:, : self.spec.layout.channels].copy(), commands.copy())

    def replace_centralized(self, step: int, centralized: CentralizedFilter) -> None:
        """The centralized filter of a step not yet recorded, now that it counts more."""
        if step in self.snapshots:
            self.snapshots[step].centralized = centralized

    def commands_of(self, step: int, commands: np.ndarray) -> None:
        """The commands the world applies after ``step`` (known once it has waited)."""
        if step in self.snapshots:
            self.snapshots[step].commands = commands.copy()

    def settle(self, state: WorldState, final: bool, limit: int | None = None) -> None:
        """Record every snapshot, in order, whose agent states are in or no longer awaited
        (at most ``limit`` of them: the realtime world records a few a step, never a burst
        that would hold up its tick)."""
        for count, step in enumerate(sorted(s for s in self.snapshots if s > self.recorded)):
            if limit is not None and count >= limit:
                return
            states = state.states.get(step, {})
            stale = step < state.current_step - SETTLE_STEPS * int(self.spec.output.metrics_every)
            if len(states) < self.spec.agents and not (final or stale):
                return
            if step >= self.spec.steps and not final:
                return  # the last step waits for the final states (what they name counts)
            snap = self.snapshots.pop(step)
            for k in range(self.spec.agents):
                message = states.get(k)
                if message is None and final and not any(s > step for s in self.snapshots):
                    message = state.latest_states.get(k)  # it skipped the last step
                if message is None:
                    self.incomplete += 1
                    continue
                self.estimates[k] = message.estimate
                if message.average is not None:
                    self.averages[k] = message.average
            self.recorder.record(snap.t, snap.positions, snap.headings, self.estimates.copy(),
                                 snap.centralized, snap.commands, self.averages.copy(),
                                 snap.targets)
            if step in self.map_steps:
                self.recorder.record_map(snap.t, self.estimates, snap.centralized.estimate)
            state.states.pop(step, None)
            self.recorded = step

    def write_partial_if_due(self, state: WorldState) -> None:
        """Record what is settled (a little every step) and, every :data:`PARTIAL_EVERY` s,
        write it out on a thread of its own, so that the world's tick is not held up."""
        self.settle(state, final=False, limit=2)
        if time.monotonic() - self.last_write < PARTIAL_EVERY or self.recorded < 0:
            return
        if self._writer is not None and self._writer.is_alive():
            return  # the last one is still writing
        self.last_write = time.monotonic()
        summary = self._summary(state, 0.0, complete=False)
        recorder = self.recorder.copy()  # stacked into arrays on the writer's thread
        self._writer = threading.Thread(
            target=lambda: self._write_files(summary, recorder.series(), compress=False),
            daemon=True)
        self._writer.start()

    def write(self, state: WorldState, elapsed: float, complete: bool,
              reason: str = "run complete") -> int:
        """Settle everything and write the outputs; returns the last step recorded."""
        if self._writer is not None:
            self._writer.join()
        self.settle(state, final=True)
        if self.recorded >= 0:
            self._write_files(self._summary(state, elapsed, complete, reason),
                              self.recorder.series(), compress=True)
        else:
            self.write_refusal(state, reason)
        return self.recorded

    def write_refusal(self, state: WorldState, reason: str) -> None:
        """``summary.json`` of a run that never recorded a step: why, and its incidents."""
        spec = self.spec
        write_summary(self.out, {
            "flowswarm": __version__, "mode": "distributed", "complete": False,
            "reason": reason, "scenario": spec.scenario, "agents": spec.agents,
            "clock": spec.runtime.clock, "steps_done": 0,
            "incidents": state.incidents.as_list(), "config": spec.to_dict(),
        })

    def _summary(self, state: WorldState, elapsed: float, complete: bool,
                 reason: str = "run complete") -> dict:
        by_process: dict[int | str, Any] = dict(state.agent_counters)
        if state.peer is not None:
            by_process.update(world=state.peer.counters)
        summary = build_summary(
            self.spec, self.recorder, elapsed, mode="distributed", complete=complete,
            clock=self.spec.runtime.clock, solve_failures=None, information_projected=None,
            network=network_summary(self.spec, state, self.incomplete),
            wire=process_wire(self.spec, state, self.recorded),
            incidents=[*state.incidents.as_list(),
                       *rejection_incidents(by_process, max(self.recorded, 0))],
        )
        if not complete:
            summary["reached_step"] = self.recorded
            summary["reason"] = reason
        return summary

    def _write_files(self, summary: dict, series: dict, compress: bool) -> None:
        write_summary(self.out, summary)
        if compress:
            write_timeseries(self.out, series)
        else:
            temporary = self.out / "timeseries.tmp.npz"
            np.savez(temporary, **series)
            os.replace(temporary, self.out / "timeseries.npz")


def _age_figures(histogram: np.ndarray) -> dict | None:
    """Median, 90th percentile and largest of the command ages (``None``: none counted)."""
    total = int(histogram.sum())
    if total == 0:
        return None
    cumulative = np.cumsum(histogram)
    return {"median": int(np.searchsorted(cumulative, 0.5 * total)),
            "p90": int(np.searchsorted(cumulative, 0.9 * total)),
            "max": int(np.flatnonzero(histogram)[-1])}


def process_wire(spec: RunSpec, state: WorldState, recorded: int) -> dict:
    """The ``wire`` block of a distributed run, from every process's byte counts."""
    agents: Counter = Counter()
    for counters in state.agent_counters.values():
        agents.update(counters)
    everyone = Counter(agents)
    if state.peer is not None:
        everyone.update(state.peer.counters)
        everyone.update(state.peer.outbox.bytes_sent)
    agent_steps = spec.agents * (max(recorded, 0) + 1)
    return wire_summary(agents["bytes_sent_edge"], agents["edge_messages_sent"], agent_steps,
                        float(spec.runtime.rate), everyone, agents)


def network_summary(spec: RunSpec, state: WorldState, incomplete: int) -> dict:
    """The ``network`` block of ``summary.json``: every process's counts, summed."""
    totals: Counter = Counter()
    for counters in state.agent_counters.values():
        totals.update(counters)
    world = state.peer.counters if state.peer is not None else Counter()
    both = totals + world
    agent_steps = spec.agents * (spec.steps + 1)
    ran = max(1, agent_steps - totals["skipped_steps"])
    return {
        "sent": int(totals["sent"] + world["sent"]),
        "received": int(totals["received"] + world["received"]),
        "dropped": int(totals["dropped"]),
        "late": int(totals["late"] + world["late"]),
        "missing": int(totals["missing"]),
        "rejected": int(both["rejected"]),
        "rejected_by_reason": {name.removeprefix("rejected_"): int(count)
                               for name, count in both.items() if name.startswith("rejected_")},
        "injected": {name.removeprefix("injected_"): int(count)
                     for name, count in both.items() if name.startswith("injected_")},
        "skipped_steps": int(totals["skipped_steps"]),
        "intervals_folded": int(totals["intervals_folded"]),
        "snapshots_adopted": int(totals["snapshot_adopted"]),
        "snapshots_missing": int(totals["snapshot_missing"]),
        "rounds_cut": int(totals["rounds_cut"]),
        "estimate_held": int(totals["estimate_held"]),
        "world_late_ticks": int(world["world_late_ticks"]),
        "inexact_average_steps": int(totals["inexact_average_steps"]),
        "fixes_dropped": int(totals["fixes_dropped"]),
        "skipped_step_fraction": round(totals["skipped_steps"] / agent_steps, 4),
        "rounds_done_per_step": round(spec.rounds - totals["rounds_cut"] / ran, 3),
        "steps_predicted": int(totals["steps_predicted"]),
        "command_age_steps": _age_figures(state.command_age),
        "agent_states_missing": incomplete,
        "agents_reporting": len(state.agent_counters),
    }
