"""A run description turned into checked objects: the parameters every agent
knows, the communication graph, the true flow, and the run's random streams.

Everything that can be refused is refused here, before a run starts: bad
graphs, unstable consensus gains and sub-steps, flows with ``|f| >= 1``, a
formation law that the graph cannot support.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.plan import plan_swarm
from agent.runconfig import RunConfig
from agent.step import AgentParams
from simworld.flowfields import Flowfield, build_flow
from topologies.graph import Digraph

#: The run seed is split into independent streams, in this order.
STREAMS = ("flow", "initial", "noise")


def stream_rng(seed: int, stream: str) -> np.random.Generator:
    """A fresh generator for one of :data:`STREAMS` of a run seed, the same on every process."""
    children = np.random.SeedSequence(seed).spawn(len(STREAMS))
    return np.random.default_rng(children[STREAMS.index(stream)])


@dataclass(frozen=True)
class Scenario:
    """A validated run: config, agent parameters, graph, truth and seeds."""

    config: RunConfig
    params: AgentParams
    graph: Digraph
    flow: Flowfield
    spectral_radius: float

    @property
    def seed(self) -> int:
        return self.config["run"]["seed"]

    def rng(self, stream: str) -> np.random.Generator:
        """A fresh generator for one of :data:`STREAMS` of this run."""
        return stream_rng(self.seed, stream)

    @property
    def domain_centre(self) -> complex:
        domain = self.config["domain"]
        return complex(domain["width"] / 2.0, domain["height"] / 2.0)


def build_scenario(config: RunConfig) -> Scenario:
    """Check a run description and build its parts.

    Raises
    ------
    ConfigError, TopologyError, UnstableConsensusError, FlowTooStrongError
        All subclasses of ``ValueError``, each with a message that says what to change.
    """
    plan = plan_swarm(config)
    params, graph = plan.params, plan.graph
    domain = config["domain"]
    flow = build_flow(
        dict(config["flow"]),
        params.basis,
        float(domain["width"]),
        float(domain["height"]),
        stream_rng(config["run"]["seed"], "flow"),
    )
    return Scenario(
        config=config, params=params, graph=graph, flow=flow, spectral_radius=plan.spectral_radius
    )
