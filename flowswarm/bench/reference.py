"""The straightforward per-agent implementation: a plain loop over agents.

Written as one would first drive the core from the note: every agent is a
state of its own (``A = 1``, as in an agent process), and each step loops over
the agents calling the core step functions one agent at a time
(:func:`agent.step.begin_step`, the consensus method's ``send`` and ``take`` for
every round, :func:`agent.step.finish_step`), the messages handed from agent to
agent in Python lists. It shares the arithmetic with the engine but none of its
batching over the agent axis, so it is the baseline of ``flowswarm bench
engine`` (what the batched engine gains) and a check of the engine: on a
fault-free run both give the same numbers up to rounding (the benchmark prints
the largest difference).

Fault-free runs of the distributed methods (pi, ratio, finite_time) only.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from agent.errors import ConfigError
from agent.exchange import Received
from agent.slot_order import sum_in_slot_order
from agent.spec import RunSpec
from agent.step import Fix, begin_step, finish_step, initial_state
from simworld.truth import Truth, build_flow


def _one(fix: Fix, k: int) -> Fix:
    """Agent ``k``'s part of the world's fixes."""
    part = slice(k, k + 1)
    return Fix(
        fix.position[part], fix.heading[part],
        None if fix.previous_position is None else fix.previous_position[part],
        None if fix.previous_heading is None else fix.previous_heading[part],
        None if fix.flow is None else fix.flow[part],
    )


def run_reference(spec: RunSpec, steps: int | None = None) -> dict:
    """Run ``steps`` world steps (default: the whole run) agent by agent.

    Returns
    -------
    dict
        ``estimates`` (steps + 1, N, l) and ``commands`` (steps + 1, N) after every
        step; ``wall_s`` and ``cpu_s`` of the step loop alone (set-up excluded) and
        ``steps`` timed (``steps + 1`` steps ran, step 0 included).
    """
    method = spec.method
    if method.central:
        raise ConfigError("the straightforward implementation runs pi, ratio or finite_time")
    if spec.faults.active:
        raise ConfigError("the straightforward implementation runs fault-free runs only")
    steps = spec.steps if steps is None else int(steps)
    n, graph = spec.agents, spec.graph
    neighbours = [list(nbrs) for nbrs in graph.in_neighbours]
    in_degree = graph.in_degree.astype(float)
    out_degree = graph.out_degree.astype(float)
    truth = Truth(spec, build_flow(spec))
    agents = [initial_state(spec, np.array([k]), slots=len(neighbours[k])) for k in range(n)]
    estimates, history = [], []
    wall, cpu = time.perf_counter(), time.process_time()
    for step in range(steps + 1):
        fix = truth.fixes()
        agents = [begin_step(spec, agents[k], step, _one(fix, k)) for k in range(n)]
        centres = np.array([agent.centre[0] for agent in agents])
        centre_sums = [sum_in_slot_order(centres[neighbours[k]][None, :, None])[..., 0]
                       for k in range(n)]
        consensus = [agent.consensus for agent in agents]
        for rnd in range(method.rounds):
            sent = []
            for k in range(n):
                consensus[k], values = method.send(consensus[k], rnd, out_degree[k : k + 1])
                sent.append(values)
            for k in range(n):
                slots = len(neighbours[k])
                values = {name: np.stack([sent[j][name][0] for j in neighbours[k]])[None]
                          for name in sent[k]}
                values["centre"] = centres[neighbours[k]][None]
                none = np.zeros((1, slots), dtype=bool)
                received = Received(values=values, arrived=np.ones((1, slots), dtype=bool),
                                    first=none, restarted=none,
                                    in_degree=in_degree[k : k + 1],
                                    out_degree=out_degree[k : k + 1])
                consensus[k] = method.take(consensus[k], rnd, received)
        commands = np.zeros(n)
        for k in range(n):
            agents[k], command = finish_step(spec, replace(agents[k], consensus=consensus[k]),
                                             centre_sums[k], in_degree[k : k + 1])
            commands[k] = command[0]
        estimates.append(np.concatenate([agent.estimate for agent in agents]))
        history.append(commands)
        if step < steps:
            truth.advance(commands)
    return {
        "estimates": np.array(estimates),
        "commands": np.array(history),
        "wall_s": time.perf_counter() - wall,
        "cpu_s": time.process_time() - cpu,
        "steps": steps,
    }
