"""The in-process swarm: every agent's step over in-memory messages, the truth, and the metrics.

It runs the step driver an agent process runs (:func:`agent.step.run_step`),
with a leading axis of all ``N`` agents and an
:class:`agent.exchange.InMemoryExchange` that drops the messages the run's
fault plan drops, so a lockstep distributed run reproduces it number for
number (``engine.kernel = "messages"``). ``engine.kernel = "operator"`` folds
each step's fault-free rounds into one linear map
(:class:`agent.consensus.StepOperator`): the same arithmetic up to rounding,
for speed.

Fault meaning in the engine: lost, reordered (one round late) and duplicated
consensus messages, partitions, lost fixes (the agent sits that step out; its
neighbours use its last values) and lost commands (the world holds the last
one), decided by the same seeded streams as the processes. Wall-clock delays
need a wall clock and are refused.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from agent.codec import MEASURED_BITS, Shapes
from agent.errors import ConfigError
from agent.evolve import evolve
from agent.exchange import CentralExchange, InMemoryExchange
from agent.faults import COMMAND, FIX, LinkSet
from agent.incidents import Incidents, injected_incidents
from agent.information import CentralizedFilter
from agent.slot_order import sum_in_slot_order
from agent.spec import RunSpec
from agent.step import (
    AgentState,
    Fix,
    StepResult,
    begin_step,
    finish_step,
    initial_state,
    keep_where,
    run_step,
)
from agent.wire import EdgeWire, wire_summary
from simworld.acknowledged import Acknowledged
from simworld.recorder import Recorder, RunResult, build_summary
from simworld.truth import Truth, build_flow

#: ``progress(step, steps, latest)`` is called after every recorded step.
Progress = Callable[[int, int, dict], None]
#: ``observer(step, t, truth, agents, centralized_estimate, latest)`` is called after every
#: recorded step with the live objects (read them, do not keep or change them).
Observer = Callable[[int, float, Truth, AgentState, np.ndarray, dict], None]


def _operator_step(spec: RunSpec, state: AgentState, step: int, fix: Fix,
                   exchange: InMemoryExchange, operator) -> StepResult:
    """One step with all rounds as one linear map; the centres as round 0 would bring them."""
    state = begin_step(spec, state, step, fix)
    consensus = operator(state.consensus)
    centres = sum_in_slot_order(exchange.gather(state.centre)[..., None])[..., 0]
    state, command = finish_step(spec, evolve(state, consensus=consensus), centres,
                                 exchange.in_degree)
    return StepResult(state, command, spec.rounds, 0)


def check_engine(spec: RunSpec) -> None:
    """Refuse what the in-process engine cannot run, before it starts."""
    timed = spec.faults.timed_faults()
    if timed:
        raise ConfigError(
            f"faults {', '.join(timed)} are wall-clock delays, which the in-process engine "
            "has no clock for; run them with `flowswarm demo --clock realtime`"
        )
    if spec.faults.crashes:
        raise ConfigError("faults.crashes kill and restart agent processes: the launcher "
                          "(`flowswarm demo`) carries them out; the in-process engine has none")


def run(spec: RunSpec, progress: Progress | None = None,
        observer: Observer | None = None) -> RunResult:
    """Run the whole swarm in this process.

    Step ``s`` (time ``s dt``, ``s = 0 .. steps``): every agent takes its fix,
    runs the consensus rounds and updates its filter and command; the
    centralized filter takes the same measurements; metrics are recorded every
    ``output.metrics_every`` steps and at the end; then the world advances
    (except after the last step).
    """
    check_engine(spec)
    flow = build_flow(spec)
    truth = Truth(spec, flow)
    n, steps, every = spec.agents, spec.steps, int(spec.output.metrics_every)
    kind = CentralExchange if spec.method.central else InMemoryExchange
    wire = EdgeWire(Shapes.of(spec))
    exchange = kind(spec.graph, spec.faults, spec.rounds, spec.dt, wire,
                    spec.method.drain_rounds)
    operator = spec.method.operator(spec.graph) if spec.kernel == "operator" else None
    agents = initial_state(spec, np.arange(n), slots=exchange.index.shape[1])
    centralized = CentralizedFilter.start(spec.layout, spec.prior_information)
    fix_links = LinkSet(spec.faults, FIX, [(-1, k) for k in range(n)])
    command_links = LinkSet(spec.faults, COMMAND, [(k, -1) for k in range(n)])
    recorder = Recorder(spec, flow)
    map_steps = recorder.map_steps()
    commands = np.zeros(n)
    everyone = np.ones(n, dtype=bool)
    flooding = spec.method.shares_measurements
    acknowledged = Acknowledged(n, spec.method)
    made: dict[int, np.ndarray] = {}  # step -> which agents made an item of it (flooding)
    started = time.perf_counter()
    for step in range(steps + 1):
        fix = truth.fixes()
        active = fix_links.decide(step).sent > 0 if fix_links.active else everyone
        exchange.sending = active
        if fix_links.active:
            fix = evolve(fix, present=active)
        if operator is None:
            result = run_step(spec, agents, step, fix, exchange)
        else:
            result = _operator_step(spec, agents, step, fix, exchange, operator)
        agents = result.state if active.all() else keep_where(active, result.state, agents)
        answered = active & (command_links.decide(step).sent > 0) if command_links.active \
            else active
        commands = np.where(answered, result.command, commands)
        # the centralized filter counts what the agents made, once their commands say so,
        # as the world counts it: none of an agent whose fix was lost
        made[step] = active & (spec.method.newest_own_item(result.state.consensus) == step) \
            if flooding else active
        made.pop(step - MEASURED_BITS, None)
        acknowledged.hold(step, result.state.tau0)
        table = result.state.consensus.table if flooding else None
        if step > 0:  # the forgetting filter's discount, once a step (docs/method.md 6b)
            centralized = centralized.discounted(spec.discount, spec.prior_information)
        centralized = acknowledged.count(
            centralized, {s: answered & made_then for s, made_then in made.items()}, table,
            step, spec.discount)
        if step == steps:  # the final states name what the last commands did not
            centralized = acknowledged.count(centralized, dict(made), table, step,
                                             spec.discount)
        if step % every == 0 or step == steps:
            latest = recorder.record(truth.time, truth.position, truth.heading, agents.estimate,
                                     centralized, commands, *_consensus_view(spec, agents))
            if progress is not None:
                progress(step, steps, latest)
            if observer is not None:
                observer(step, truth.time, truth, agents, centralized.estimate, latest)
        if step in map_steps:
            recorder.record_map(truth.time, agents.estimate, centralized.estimate)
        if step < steps:
            truth.advance(commands)
    elapsed = time.perf_counter() - started
    if operator is not None:  # its rounds are one map: every message counts, none is lost
        exchange.delivered += spec.method.messages_per_step(spec.graph) * (steps + 1)
        wire.count_fault_free(steps, spec.rounds, spec.graph.out_degree)
    summary = build_summary(
        spec, recorder, elapsed, solve_failures=int(agents.solve_failures.sum()),
        information_projected=int(agents.projected.sum()),
        estimate_held=int(agents.held.sum()), engine_kernel=spec.kernel,
        edge_messages_delivered=exchange.delivered,
        edge_messages_per_step=exchange.delivered / (steps + 1),  # steps 0..steps exchange
        wire=wire_summary(wire.bytes, wire.messages, n * (steps + 1),
                          float(spec.runtime.rate)),
        incidents=_injected(spec),
    )
    if spec.faults.active:
        injected = {}
        for links in (exchange.links, fix_links, command_links):
            for name, count in links.counts.items():
                injected[name] = injected.get(name, 0) + count
        summary["injected"] = injected
    return RunResult(summary=summary, series=recorder.series())


def _injected(spec: RunSpec) -> list[dict]:
    """The engine's incidents: the faults the run file injects (nothing else goes wrong)."""
    incidents = Incidents()
    injected_incidents(spec, incidents)
    return incidents.as_list()


def _consensus_view(spec: RunSpec, agents: AgentState) -> tuple[np.ndarray, np.ndarray]:
    """The agents' consensus averages and what they average (filter channels only)."""
    channels = spec.layout.channels
    averages = spec.method.average(agents.consensus)[:, :channels]
    targets = agents.total if spec.method.cumulative else agents.tau0
    return averages, targets
