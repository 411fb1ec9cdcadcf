"""The in-process swarm: all agents' step functions, in-memory messages over the
topology, the centralized filter on the same measurements, and the metrics.

It calls exactly the functions an agent process calls (:mod:`agent.step`),
with a leading axis of all ``N`` agents, and forms each agent's neighbour sums
in the same slot order a process adds its messages, so a fault-free
distributed run reproduces it number for number.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from types import SimpleNamespace

import numpy as np

from agent import information
from agent.consensus import PIGains, sum_in_slot_order
from agent.faults import FaultPlan, LinkState
from agent.plan import plan_swarm
from agent.step import (
    AgentState,
    begin_step,
    consensus_round,
    finish_step,
    initial_state,
    ratio_give_round,
    ratio_take_round,
)
from simworld import metrics
from simworld.scenario import Scenario
from simworld.truth import Truth
from topologies.graph import Digraph
from topologies.stability import round_matrix

#: ``progress(step, steps, latest)`` is called after every recorded step.
Progress = Callable[[int, int, dict], None]
#: ``observer(step, t, truth, agents, centralized_estimate, latest)`` is called after every
#: recorded step with the live objects (read them, do not keep or change them).
Observer = Callable[[int, float, Truth, AgentState, np.ndarray, dict], None]


class NeighbourSums:
    """``sum_{j in N_k} z_j`` for every agent, added in slot (sorted in-neighbour) order.

    Agents with fewer in-neighbours than the largest in-degree read padding
    slots from an all-zero row; adding ``0.0`` leaves a sum unchanged, so the
    result is bit-identical to an agent adding only its own messages.
    """

    def __init__(self, graph: Digraph) -> None:
        width = max(len(nbrs) for nbrs in graph.in_neighbours)
        self.degree = np.array([len(nbrs) for nbrs in graph.in_neighbours], dtype=float)
        self.regular = bool(np.all(self.degree == width))
        index = np.full((graph.n, width), graph.n, dtype=np.intp)
        for k, nbrs in enumerate(graph.in_neighbours):
            index[k, : len(nbrs)] = nbrs
        self.slots = [index[:, s] for s in range(width)]

    def __call__(self, values: np.ndarray) -> np.ndarray:
        if not self.regular:
            values = np.concatenate([values, np.zeros_like(values[:1])], axis=0)
        total = values[self.slots[0]]
        for slot in self.slots[1:]:
            total += values[slot]
        return total


class StepOperator:
    """All ``p`` rounds of one step as one linear map (the ``operator`` kernel).

    ``tau0`` is held over the step, so with ``Z = [tau; eta]`` (stacked over
    agents, one column per channel) one round is ``Z' = M Z + B tau0`` with
    ``M = I + h A`` (:func:`topologies.stability.round_matrix`) and
    ``B = h xi [I; 0]``, and ``p`` rounds are::

        Z_p = M^p Z_0 + (sum_{q<p} M^q) B tau0 = Phi Z_0 + Gamma tau0.

    The same arithmetic as ``p`` calls of :func:`agent.consensus.pi_round`
    up to rounding, at the cost of one ``(2N x 2N) @ (2N x d)`` product.
    """

    def __init__(self, graph: Digraph, gains: PIGains, rounds: int) -> None:
        n = graph.n
        step = round_matrix(graph, gains.k_p, gains.k_i, gains.xi, gains.h)
        inject = np.zeros((2 * n, n))
        inject[:n] = gains.h * gains.xi * np.eye(n)
        phi = np.eye(2 * n)
        gamma = np.zeros((2 * n, n))
        for _ in range(rounds):
            gamma = step @ gamma + inject
            phi = step @ phi
        self.phi, self.gamma = phi, gamma

    def __call__(self, state: AgentState) -> AgentState:
        stacked = np.concatenate([state.tau, state.eta], axis=0)
        result = self.phi @ stacked + self.gamma @ state.tau0
        n = state.count
        return replace(state, tau=result[:n], eta=result[n:])


class LossyExchange:
    """In-memory messages with the run's injected loss and partitions.

    Every directed edge draws from the same :class:`agent.faults.LinkState`
    (same seed, one decision per round) as the sending agent's process would,
    so the same messages are lost. Delay, jitter and reordering need wall-clock
    time and are left to the distributed runtime. A receiver whose message was
    lost uses the last value it received from that neighbour (its own value
    before the first), as an agent process does.
    """

    def __init__(self, graph: Digraph, plan: FaultPlan, dt: float) -> None:
        n = graph.n
        self.width = max(len(nbrs) for nbrs in graph.in_neighbours)
        self.index = np.full((n, self.width), n, dtype=np.intp)
        self.links: list[list[LinkState | None]] = []
        for k, nbrs in enumerate(graph.in_neighbours):
            self.index[k, : len(nbrs)] = nbrs
            row: list[LinkState | None] = [
                LinkState(plan.edge_faults(src, k), plan.seed, (0, src, k)) for src in nbrs
            ]
            self.links.append(row + [None] * (self.width - len(nbrs)))
        self.plan, self.dt = plan, dt
        self.out_degree = np.array([len(o) for o in graph.out_neighbours], dtype=float)
        self.known: dict[str, np.ndarray] = {}

    def delivered(self, step: int) -> np.ndarray:
        """Which slot messages of this round arrive: (N, slots) bool (padding: True)."""
        sim_time = step * self.dt
        mask = np.ones(self.index.shape, dtype=bool)
        for k, row in enumerate(self.links):
            for slot, link in enumerate(row):
                if link is not None:
                    src = int(self.index[k, slot])
                    mask[k, slot] = bool(link.decide(self.plan.cut(src, k, sim_time)))
        return mask

    def gather(self, values: np.ndarray) -> np.ndarray:
        """Each agent's in-neighbour values in slot order, zeros in padding slots."""
        padded = np.concatenate([values, np.zeros_like(values[:1])], axis=0)
        return padded[self.index]

    def latest(self, name: str, values: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Newest known value per slot after this round's deliveries."""
        fresh = self.gather(values)
        known = self.known.get(name)
        if known is None:  # before anything arrived: the agent's own value
            known = np.where(self.index[..., None] < len(values), values[:, None, :], 0.0)
        known = np.where(mask[..., None], fresh, known)
        self.known[name] = known
        return known

    def injected(self) -> dict[str, int]:
        total: dict[str, int] = {}
        for row in self.links:
            for link in row:
                if link is not None:
                    for name, count in link.counts.items():
                        total[name] = total.get(name, 0) + count
        return total


def consensus_step(
    params, agents: AgentState, step: int, sums: NeighbourSums,
    lossy: LossyExchange | None, operator: StepOperator | None,
) -> AgentState:
    """The ``p`` rounds of one step, as the agents would run them."""
    if operator is not None:
        return operator(agents)
    for _ in range(params.rounds):
        if params.consensus == "ratio":
            out_degree = lossy.out_degree
            agents = ratio_give_round(params, agents, out_degree)
            mask = lossy.delivered(step)
            incoming = np.where(mask[..., None], lossy.gather(agents.sent), agents.received)
            incoming_weight = np.where(
                mask, lossy.gather(agents.sent_weight[:, None])[..., 0], agents.received_weight
            )
            agents = ratio_take_round(params, agents, incoming, incoming_weight, out_degree)
        elif lossy is not None:
            mask = lossy.delivered(step)
            tau = sum_in_slot_order(lossy.latest("tau", agents.tau, mask))
            eta = sum_in_slot_order(lossy.latest("eta", agents.eta, mask))
            agents = consensus_round(params, agents, tau, eta, sums.degree)
        else:
            agents = consensus_round(
                params, agents, sums(agents.tau), sums(agents.eta), sums.degree
            )
    return agents


@dataclass
class CentralizedFilter:
    """The centralized information filter fed with the sums of all agents' inputs.

    ``I <- I + sum_k C_k``, ``i <- i + sum_k y_k``: the accuracy limit the
    decentralized estimates are judged against (SPEC section 6).
    """

    layout: information.ChannelLayout
    eps: float
    information: np.ndarray = field(init=False)
    vector: np.ndarray = field(init=False)
    estimate: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.information, self.vector = information.prior(self.layout.size, self.eps)
        self.estimate = np.zeros(self.layout.size, dtype=complex)

    def update(self, tau0: np.ndarray) -> None:
        total_matrix, total_vector = information.split_channels(
            tau0[:, : self.layout.channels].sum(axis=0), self.layout
        )
        self.information, self.vector = information.accumulate(
            self.information, self.vector, total_matrix, total_vector
        )
        self.estimate = information.solve(self.information, self.vector)


@dataclass
class RunResult:
    """What a run produced: the final metrics, their history, and flow-error maps."""

    summary: dict
    series: dict[str, np.ndarray]


def focus_agent(agents: int) -> int:
    """The agent the figures follow: 5 as in the note, or the last one of a smaller swarm."""
    return min(5, agents - 1)


class Recorder:
    """Collects the metrics of SPEC section 10 and the states the figures need."""

    def __init__(self, scenario: Scenario) -> None:
        config = scenario.config
        self.scenario = scenario
        self.grid = metrics.FlowGrid.build(
            scenario.params.basis, scenario.flow, config["output"]["grid"]
        )
        self.truth_coefficients = scenario.flow.coefficients if scenario.flow.in_span else None
        self.rows: dict[str, list] = {name: [] for name in ("t", *metrics.SERIES)}
        self.states: dict[str, list] = {
            "positions": [], "headings": [], "estimates": [], "estimate_centralized": [],
            "commands": [],
        }
        self.maps: list[tuple[float, np.ndarray, np.ndarray]] = []

    def record(
        self, t: float, truth: Truth, agents, centralized: CentralizedFilter, commands
    ) -> dict:
        params = self.scenario.params
        layout = params.layout
        estimation = metrics.estimation_metrics(
            agents.estimate, centralized.estimate, self.truth_coefficients, self.grid
        )
        spread, radius = metrics.formation_metrics(
            truth.position, truth.heading, self.scenario.flow, params.omega0
        )
        latest = {
            **estimation,
            "center_spread": spread,
            "radius_error": radius,
            "consensus_disagreement": metrics.consensus_disagreement(
                agents.tau[:, : layout.channels], agents.target[:, : layout.channels],
                params.agents,
            ),
        }
        self.rows["t"].append(t)
        for name in metrics.SERIES:
            value = latest[name]
            self.rows[name].append(np.nan if value is None else value)
        self.states["positions"].append(truth.position.copy())
        self.states["headings"].append(truth.heading.copy())
        self.states["estimates"].append(agents.estimate.copy())
        self.states["estimate_centralized"].append(centralized.estimate.copy())
        self.states["commands"].append(np.asarray(commands, dtype=float).copy())
        return latest

    def record_map(self, t: float, agents, centralized: CentralizedFilter) -> None:
        focus = focus_agent(self.scenario.params.agents)
        self.maps.append(
            (
                t,
                self.grid.percent_error(agents.estimate[focus]),
                self.grid.percent_error(centralized.estimate),
            )
        )

    def series(self) -> dict[str, np.ndarray]:
        out = {name: np.asarray(values) for name, values in self.rows.items()}
        out.update({name: np.asarray(values) for name, values in self.states.items()})
        if self.maps:
            out["map_t"] = np.array([m[0] for m in self.maps])
            out["map_percent_error"] = np.stack([m[1] for m in self.maps])
            out["map_percent_error_centralized"] = np.stack([m[2] for m in self.maps])
            out["map_x"] = self.grid.points.reshape(self.grid.shape)[0].real
            out["map_y"] = self.grid.points.reshape(self.grid.shape)[:, 0].imag
        if self.truth_coefficients is not None:
            out["true_coefficients"] = np.asarray(self.truth_coefficients)
        return out

    def near_formation_error(self, centre: complex, radius: float) -> dict[str, list[float]]:
        """Median percent flow error on grid points within ``2 / |omega0|`` of the formation."""
        near = (np.abs(self.grid.points - centre) <= radius).reshape(self.grid.shape)
        return {
            "times": [m[0] for m in self.maps],
            "median_percent_error": [float(np.nanmedian(m[1][near])) for m in self.maps],
            "median_percent_error_centralized": [
                float(np.nanmedian(m[2][near])) for m in self.maps
            ],
        }


def run(
    scenario: Scenario, progress: Progress | None = None, observer: Observer | None = None
) -> RunResult:
    """Run the whole swarm in this process.

    Step ``s`` (time ``s dt``, ``s = 0 .. steps``): every agent takes its fix,
    runs ``p`` consensus rounds and updates its filter and command; the
    centralized filter takes the same measurements; metrics are recorded every
    ``output.metrics_every`` steps and at the end; then the world advances
    (except after the last step).
    """
    config = scenario.config
    params = scenario.params
    steps = config.steps
    every = config["output"]["metrics_every"]
    truth = Truth(scenario)
    plan = plan_swarm(config)
    lossy = None
    if params.consensus == "ratio" or plan.faults.active:
        lossy = LossyExchange(scenario.graph, plan.faults, params.dt)
    agents = initial_state(params, params.agents, slots=scenario.graph.max_in_degree)
    centralized = CentralizedFilter(params.layout, params.eps)
    sums = NeighbourSums(scenario.graph)
    recorder = Recorder(scenario)
    map_steps = {min(steps, int(round(10.0 / params.dt))), steps}
    operator = StepOperator(scenario.graph, params.gains, params.rounds) if (
        config["engine"]["kernel"] == "operator"
    ) else None
    started = time.perf_counter()
    for step in range(steps + 1):
        position, heading = truth.fixes()
        agents = begin_step(params, agents, step, position, heading)
        agents = consensus_step(params, agents, step, sums, lossy, operator)
        agents, commands = finish_step(params, agents, sums(agents.centre), sums.degree)
        centralized.update(agents.tau0)
        if step % every == 0 or step == steps:
            view = SimpleNamespace(
                estimate=agents.estimate, tau=agents.tau, target=agents.consensus_target
            )
            latest = recorder.record(truth.time, truth, view, centralized, commands)
            if progress is not None:
                progress(step, steps, latest)
            if observer is not None:
                observer(step, truth.time, truth, agents, centralized.estimate, latest)
        if step in map_steps:
            recorder.record_map(truth.time, agents, centralized)
        if step < steps:
            truth.advance(commands)
    elapsed = time.perf_counter() - started
    summary = build_summary(scenario, recorder, agents, elapsed)
    summary["consensus"] = params.consensus
    if lossy is not None and plan.faults.active:
        summary["injected"] = lossy.injected()
    return RunResult(summary=summary, series=recorder.series())


def build_summary(scenario: Scenario, recorder: Recorder, agents, elapsed: float) -> dict:
    """``summary.json`` (DESIGN.md, Outputs) from a run's recorder; also used by the world."""
    from agent import __version__

    config = scenario.config
    rows = recorder.rows
    final = {name: _jsonable(rows[name][-1]) for name in metrics.SERIES}
    if recorder.truth_coefficients is None:
        final["coef_rmse"] = None
        final["coef_rmse_centralized"] = None
        final["estimate_gap"] = None
    positions = recorder.states["positions"][-1]
    omega0 = scenario.params.omega0
    mean_centre = complex(np.mean(positions + 0j))
    return {
        "flowswarm": __version__,
        "mode": "sim",
        "scenario": config["run"]["scenario"],
        "agents": config.agents,
        "basis": [config["basis"]["mbar"], config["basis"]["nbar"]],
        "duration": float(config["run"]["duration"]),
        "dt": config.dt,
        "seed": config["run"]["seed"],
        "final": final,
        "ratios": _ratios(final),
        "focus_agent": focus_agent(config.agents),
        "flow_error_maps": recorder.near_formation_error(mean_centre, 2.0 / abs(omega0)),
        "topology": scenario.graph.name,
        "consensus_spectral_radius": scenario.spectral_radius,
        "solve_failures": int(agents.solve_failures.sum()),
        "wall_time_s": elapsed,
        "config": dict(config),
    }


def _ratios(final: dict) -> dict:
    """Decentralized / centralized error ratios (1.0 is the limit)."""
    out: dict[str, float | None] = {"coef_rmse_worst": None, "flow_rmse_worst": None}
    if final["coef_rmse"] is not None and final["coef_rmse_centralized"]:
        out["coef_rmse_worst"] = max(final["coef_rmse"]) / final["coef_rmse_centralized"]
    if final["flow_rmse_centralized"]:
        out["flow_rmse_worst"] = max(final["flow_rmse"]) / final["flow_rmse_centralized"]
    return out


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return [None if not np.isfinite(v) else float(v) for v in value]
    if value is None:
        return None
    value = float(value)
    return value if np.isfinite(value) else None
