"""What every process of a run checks before it starts: the agents' parameters,
the communication graph, the formation law against the graph, and the
stability of the PI consensus (SPEC section 7). Shared by the engine, the world
and every agent, so that all of them refuse the same runs with the same words.
"""

from __future__ import annotations

from dataclasses import dataclass

from agent.errors import ConfigError
from agent.faults import FaultPlan, plan_from_section
from agent.runconfig import RunConfig, agent_params
from agent.step import AgentParams
from topologies.graph import Digraph
from topologies.graph import build as build_graph
from topologies.stability import check_stability


@dataclass(frozen=True)
class SwarmPlan:
    """The checked agent-side part of a run."""

    params: AgentParams
    graph: Digraph
    spectral_radius: float
    faults: FaultPlan


def plan_swarm(config: RunConfig) -> SwarmPlan:
    """Check the agent-side parts of a run description.

    Raises
    ------
    ConfigError, TopologyError, UnstableConsensusError
        Each a ``ValueError`` whose message says what to change.
    """
    params = agent_params(config)
    graph = build_graph(config["topology"], config.agents)
    graph.validate()
    law = params.law
    if law == "all_to_all" and any(len(nbrs) != graph.n - 1 for nbrs in graph.in_neighbours):
        raise ConfigError(
            "formation.law = all_to_all needs every centre at every agent: use "
            "topology.kind = complete, or law = laplacian / consensus"
        )
    if law == "laplacian" and not graph.is_symmetric():
        raise ConfigError(
            f"formation.law = laplacian needs a symmetric graph (its Lyapunov argument does), "
            f"and {graph.name} is directed: use law = consensus, or a symmetric topology "
            "such as ring offsets [-2, -1, 1, 2]"
        )
    consensus = config["consensus"]
    if params.consensus == "ratio":
        # ratio consensus is a column-stochastic iteration: it converges on every
        # strongly connected digraph, for any number of rounds
        faults = plan_from_section(config["faults"], config.agents, graph.edges)
        return SwarmPlan(params=params, graph=graph, spectral_radius=float("nan"), faults=faults)
    radius = check_stability(
        graph,
        float(consensus["k_p"]),
        float(consensus["k_i"]),
        float(consensus["xi"]),
        config.substep,
        dt=config.dt,
    )
    faults = plan_from_section(config["faults"], config.agents, graph.edges)
    return SwarmPlan(params=params, graph=graph, spectral_radius=radius, faults=faults)
