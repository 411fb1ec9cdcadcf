"""A new consensus method is one module and one entry in agent.consensus.METHODS
(docs/extending.md): a toy method, defined here, runs in the engine with no other
change, and what the drivers ask of it is on its protocol."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.consensus import METHODS, Registered, build_method
from agent.spec import load_spec
from simworld.engine import run


@dataclass(frozen=True)
class OwnState:
    x: np.ndarray


@dataclass(frozen=True)
class OwnOnly:
    """Every agent alone: ``average = T_k / N``, so ``I_k = I_0 + T_k`` (its own
    measurements only). The worked example's smallest case."""

    agents: int
    name: str = "own_only"
    rounds: int = 1
    cumulative: bool = True
    needs_every_round: bool = False
    shares_measurements: bool = False
    linear: bool = False
    drain_rounds: int = 0
    rebase_all: bool = False
    fallback: str | None = None
    in_processes: bool = True
    central: bool = False

    @property
    def fields(self) -> dict[str, bool]:
        return {"x": True}

    def initial(self, count, slots, channels, agents=None) -> OwnState:
        return OwnState(np.zeros((count, channels)))

    def restarted(self, state: OwnState) -> OwnState:
        return state

    def begin(self, state: OwnState, target, fresh) -> OwnState:
        return OwnState(target / self.agents)

    def send(self, state: OwnState, rnd, out_degree):
        return state, {"x": state.x}

    def stand_in(self, state: OwnState, rnd):
        return {"x": state.x[:, None, :]}

    def take(self, state: OwnState, rnd, received) -> OwnState:
        return state

    def average(self, state: OwnState) -> np.ndarray:
        return state.x

    def memory_key(self, rnd) -> int:
        return 0

    def messages_per_step(self, graph) -> int:
        return len(graph.edges) * self.rounds


def test_a_toy_method_registered_in_one_place_runs_in_the_engine(monkeypatch):
    monkeypatch.setitem(METHODS, "own_only", Registered(
        lambda section, graph, dt, faults, flooding: OwnOnly(graph.n), "every agent alone"))
    spec = load_spec("fig2", duration=20.0)
    method = build_method({**spec.values["consensus"], "method": "own_only"}, spec.graph,
                          spec.dt, spec.faults)
    assert isinstance(method, OwnOnly)
    spec.__dict__["method"] = method  # the run description's method, as it would build it
    summary = run(spec).summary
    # alone, every agent is worse than the centralized filter, and no two agree
    assert summary["ratios"]["coef_rmse_worst"] > 1.5
    assert summary["final"]["estimate_disagreement"] > 0.1
    assert summary["consensus_rounds"] == 1 and summary["solve_failures"] == 0
