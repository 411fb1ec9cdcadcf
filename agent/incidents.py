"""What went wrong in a run, and what the run file did on purpose: ``summary.json``'s
``incidents`` (``docs/outputs.md``).

An incident is ``{"kind", "step", "agent" (where one applies), "detail"}``. Kinds:

- ``gone`` / ``back``: an agent's liveliness token went away / came again;
- ``stalled``: an agent with a token that stopped answering (its commands late for
  longer than a step timeout); ``back`` when it answers again;
- ``refused``: a process that could not take part (another world on the run id);
- ``aborted``: why the run stopped early;
- ``rejected``: messages a process rejected, by reason, at the end
  (:data:`agent.codec.REJECTIONS`): a forged or broken peer's, or those a stalled agent
  found too far ahead when it ran again;
- ``injected``: a fault the run file asked for (partitions, crashes, lossy links), which
  is an incident, not a failure.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

#: Incidents kept in a summary (a flapping link must not grow it without bound).
MAX_INCIDENTS = 1000
KINDS = ("gone", "back", "stalled", "refused", "partitioned", "rebased", "aborted",
         "injected", "rejected")


@dataclass
class Incidents:
    """The incidents of one run, in the order they happened."""

    items: list[dict[str, Any]] = field(default_factory=list)
    dropped: int = 0

    def add(self, kind: str, step: int, detail: str, agent: int | None = None) -> None:
        if kind not in KINDS:
            raise ValueError(f"unknown incident kind {kind!r}")
        if len(self.items) >= MAX_INCIDENTS:
            self.dropped += 1
            return
        incident: dict[str, Any] = {"kind": kind, "step": int(step)}
        if agent is not None:
            incident["agent"] = int(agent)
        incident["detail"] = detail
        self.items.append(incident)

    def as_list(self) -> list[dict[str, Any]]:
        extra = ([{"kind": "aborted", "step": -1, "detail": f"{self.dropped} more incidents "
                   "not kept"}] if self.dropped else [])
        return [dict(item) for item in self.items] + extra


def rejection_incidents(counters: dict[int | str, Any], step: int) -> list[dict[str, Any]]:
    """One ``rejected`` incident per process that rejected messages: how many, by reason.

    ``counters``: a process's counters by agent index (the world's under ``"world"``).
    """
    incidents = Incidents()
    for who, counts in counters.items():
        reasons = {name.removeprefix("rejected_"): int(count) for name, count in counts.items()
                   if name.startswith("rejected_") and count}
        if not reasons:
            continue
        text = ", ".join(f"{reason} {count}" for reason, count in sorted(reasons.items()))
        where = "the world" if who == "world" else f"agent {who}"
        incidents.add("rejected", step, f"{where} rejected {sum(reasons.values())} messages "
                      f"({text})", agent=None if who == "world" else int(who))
    return incidents.as_list()


def injected_incidents(spec: Any, incidents: Incidents) -> None:
    """The faults the run file injects on purpose, one incident each."""
    faults = spec.faults
    dt = spec.dt
    for partition in faults.partitions:
        incidents.add("injected", int(round(partition.start / dt)),
                      f"partition of {_edges_text(partition)} from t = {partition.start:g} to "
                      f"{partition.end:g} s")
    for crash in faults.crashes:
        restart = "" if crash.restart is None else f", restarted at t = {crash.restart:g} s"
        incidents.add("injected", int(round(crash.at / dt)),
                      f"agent {crash.agent} killed at t = {crash.at:g} s{restart}",
                      agent=crash.agent)
    lossy = []
    for name, link in (("edges", faults.edges), ("fixes", faults.fixes),
                       ("commands", faults.commands)):
        if link.active:
            lossy.append(f"{name}: {_link_text(link)}")
    if faults.per_edge:
        lossy.append(f"{len(faults.per_edge)} edges with faults of their own")
    if lossy:
        incidents.add("injected", 0, "lossy links (" + "; ".join(lossy) + ")")


def _edges_text(partition: Any) -> str:
    return f"{len(partition.edges)} edges"


def _link_text(link: Any) -> str:
    parts = []
    for name in ("loss", "duplicate", "reorder", "delay", "jitter", "p_good_to_bad"):
        value = getattr(link, name, 0)
        if value:
            parts.append(f"{name} {value:g}")
    return ", ".join(parts) or "bursty loss"


def incidents_text(incidents: list[dict[str, Any]], limit: int = 12) -> str:
    """The closing print's incident lines (nothing when there were none)."""
    if not incidents:
        return ""
    lines = [f"  incidents ({len(incidents)}):"]
    for item in incidents[:limit]:
        who = f" agent {item['agent']}" if "agent" in item else ""
        lines.append(f"    step {item['step']}: {item['kind']}{who}: {item['detail']}")
    if len(incidents) > limit:
        lines.append(f"    ... {len(incidents) - limit} more in summary.json")
    return "\n".join(lines) + "\n"
