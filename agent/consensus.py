"""Average consensus: the methods agents use to agree on the network mean of their inputs.

Every method is an object with the same small interface (:class:`ConsensusMethod`):
``begin`` takes this step's input of every agent, then ``rounds`` times
``send`` gives what goes into that round's message and ``take`` folds in the
in-neighbours' values (an :class:`agent.exchange.Received`); ``average`` is
the agent's estimate of the network mean afterwards. The state is a frozen
dataclass with a leading agent axis ``A`` (all ``N`` in the engine, 1 in an
agent process), and every function returns a new state.

What is averaged. Each agent's input ``u_k`` has the filter channels (the
packed ``C_k``, ``y_k`` of ``docs/method.md``, section 6) and, with the
consensus formation law, its circle centre. ``cumulative`` methods average
the *running totals* of the filter inputs over all steps so far, so that a
message lost in one step costs accuracy in that step only; the PI consensus
averages each step's own input, as in the note.

Methods (``docs/method.md``, section 7):

- :class:`PIConsensus` -- the note's eq. 9 (Freeman, Yang and Lynch 2006), one
  Euler sub-step per round.
- :class:`RatioConsensus` -- running-sum ratio consensus (Hadjicostis,
  Dominguez-Garcia and Charalambous 2016): exact on any strongly connected
  digraph, and what a lost message carries arrives with the next one.
- :class:`FiniteTimeConsensus` -- ``x <- (I - L / lambda_j) x`` for each distinct
  nonzero Laplacian eigenvalue (Kibangou 2012; Sundaram and Hadjicostis 2007):
  the exact average after ``q`` rounds.
- :class:`CentralizedConsensus` -- the note's centralized architecture (its
  Fig. 1a) as a baseline of the in-process engine: one exchange through a
  centre that hears everyone.

The neighbour terms are written as ``sum_j (z_k - z_j) = deg_k z_k - sum_j z_j``
with the sum added strictly in slot order (:func:`agent.slot_order.sum_in_slot_order`), so an
agent process and the engine round identically.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from agent.arrays import AnyArray, BoolArray, FloatArray, IntArray
from agent.basis import CosineBasis
from agent.errors import ConfigError
from agent.evolve import evolve
from agent.faults import FaultPlan
from agent.flooding import build_flooding
from agent.slot_order import sum_in_slot_order
from topologies.finite_time import (
    FiniteTimeSchedule,
    apply_round,
    finite_time_schedule,
    outgoing,
)
from topologies.graph import Digraph
from topologies.stability import check_stability, round_matrix
from topologies.stability import spectral_radius as pi_spectral_radius

if TYPE_CHECKING:  # annotations only: the exchange module imports this one
    from agent.exchange import Received


# -- the note's PI consensus: pure functions ------------------------------------------


@dataclass(frozen=True)
class PIGains:
    """Gains of the PI consensus and its Euler sub-step.

    Parameters
    ----------
    k_p, k_i : float
        Proportional and integral gains ``K_P``, ``K_I`` (>= 0).
    xi : float
        Input gain ``xi`` (> 0); ``1 / xi`` is the lag of the tracked mean.
    h : float
        Sub-step (one round of messages), ``dt / p``.
    """

    k_p: float
    k_i: float
    xi: float
    h: float

    def __post_init__(self) -> None:
        for name in ("k_p", "k_i", "xi", "h"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not np.isfinite(value):
                raise ConfigError(f"consensus {name} must be a finite number, got {value!r}")
        if self.k_p < 0 or self.k_i < 0:
            raise ConfigError(f"consensus gains must be >= 0, got k_p={self.k_p}, k_i={self.k_i}")
        if self.xi <= 0 or self.h <= 0:
            raise ConfigError(f"consensus xi and h must be > 0, got xi={self.xi}, h={self.h}")


def pi_round(
    tau: FloatArray,
    eta: FloatArray,
    tau0: FloatArray,
    neighbour_tau_sum: FloatArray,
    neighbour_eta_sum: FloatArray,
    in_degree: FloatArray,
    gains: PIGains,
) -> tuple[FloatArray, FloatArray]:
    """One Euler round of the PI consensus (the note's eq. 9).

    ``tau' = tau + h (xi (tau0 - tau) - K_P (deg tau - S_tau) + K_I (deg eta - S_eta))``,
    ``eta' = eta - h K_I (deg tau - S_tau)``, with ``S`` the in-neighbour sums.

    Parameters
    ----------
    tau, eta, tau0 : float arrays (..., d)
        The agents' states and held inputs.
    neighbour_tau_sum, neighbour_eta_sum : float arrays (..., d)
        ``sum_{j in N_k} tau_j`` and ``sum_{j in N_k} eta_j``.
    in_degree : int or float array (...)
        ``|N_k|``.
    gains : PIGains

    Returns
    -------
    tau, eta : new arrays (..., d)
    """
    degree = np.asarray(in_degree, dtype=float)[..., None]
    disagreement_tau = degree * tau - neighbour_tau_sum
    disagreement_eta = degree * eta - neighbour_eta_sum
    rate = gains.xi * (tau0 - tau) - gains.k_p * disagreement_tau + gains.k_i * disagreement_eta
    return tau + gains.h * rate, eta - (gains.h * gains.k_i) * disagreement_tau


# -- running-sum ratio consensus: pure functions -----------------------------------------
#
# Each agent keeps a value mass y_k and a weight mass z_k and, every round, keeps
# 1 / (D_k + 1) of both and gives the same share to each of its D_k out-neighbours.
# What it gives is added to running sums sigma_k, omega_k (the total ever given to
# each out-neighbour), and those sums are sent. A receiver adds the difference to
# the last sums it took from that neighbour; a lost message's mass arrives with the
# next one that gets through, so sum_k y_k (plus what is in flight) is conserved and
# y_k / z_k tends to the exact average on any strongly connected digraph. A
# time-varying input enters as its change: y_k += u_k(t) - u_k(t - dt).


def ratio_give(
    y: FloatArray, z: FloatArray, sent: FloatArray, sent_weight: FloatArray,
    out_degree: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """New running sums ``sigma += y / (D + 1)``, ``omega += z / (D + 1)`` (to send)."""
    share = 1.0 / (np.asarray(out_degree, dtype=float) + 1.0)
    return sent + share[..., None] * y, sent_weight + share * z


def ratio_take(
    y: FloatArray, z: FloatArray, out_degree: FloatArray,
    incoming: FloatArray, incoming_weight: FloatArray,
    received: FloatArray, received_weight: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """``y' = y / (D + 1) + sum_j (sigma_j - rho_j)`` (likewise ``z``), in slot order.

    Parameters
    ----------
    incoming, incoming_weight : arrays (..., slots, d), (..., slots)
        The newest running sums known from each in-neighbour slot (the last one
        received where this round's message was lost).
    received, received_weight : arrays of the same shapes
        The sums already accounted for (``rho``); the caller stores ``incoming``
        as the new ``received``. Padding slots hold equal values (no mass).
    """
    share = 1.0 / (np.asarray(out_degree, dtype=float) + 1.0)
    gained = sum_in_slot_order(incoming - received)
    gained_weight = sum_in_slot_order((incoming_weight - received_weight)[..., None])[..., 0]
    return share[..., None] * y + gained, share * z + gained_weight


# -- the method interface ------------------------------------------------------------------


class ConsensusMethod(Protocol):
    """What the step driver (:func:`agent.step.run_step`) needs of a consensus method.

    The attributes are read-only (a frozen dataclass's fields, or properties).
    """

    @property
    def name(self) -> str:
        """The name in ``consensus.method``."""
        ...

    @property
    def rounds(self) -> int:
        """Rounds of messages per step."""
        ...

    @property
    def cumulative(self) -> bool:
        """Whether :meth:`average` is of the running totals of the filter inputs."""
        ...

    @property
    def needs_every_round(self) -> bool:
        """Whether a step whose rounds were cut short leaves no usable average."""
        ...

    @property
    def fields(self) -> dict[str, bool]:
        """Message fields: name -> True for a vector of ``channels`` values, False for a
        number."""
        ...

    @property
    def shares_measurements(self) -> bool:
        """Whether agents share their raw measurements (flooding: :meth:`measure` takes
        each step's items) instead of averaging filter channels (:meth:`begin`)."""
        ...

    @property
    def linear(self) -> bool:
        """Whether all fault-free rounds of a step are one linear map (:meth:`operator`)."""
        ...

    @property
    def drain_rounds(self) -> int:
        """Extra rounds after the last step, so that what is in flight reaches everyone."""
        ...

    @property
    def rebase_all(self) -> bool:
        """Whether every agent restarts its consensus state at a new membership (ratio: the
        mass a gone agent held or was given must go with it); otherwise only an agent that
        was away itself does (PI's network mean recovers by itself)."""
        ...

    @property
    def fallback(self) -> str | None:
        """Why another method asked for runs this one instead (``None``: the one asked
        for)."""
        ...

    @property
    def in_processes(self) -> bool:
        """Whether agent processes can run it (the centralized baseline runs in the engine
        only)."""
        ...

    @property
    def central(self) -> bool:
        """Whether it reads every agent's input at one centre, so the engine runs it over
        its central exchange (:class:`agent.exchange.CentralExchange`)."""
        ...

    def initial(self, count: int, slots: int, channels: int,
                agents: IntArray | None = None) -> Any: ...
    def restarted(self, state: Any) -> Any:
        """The state of a process that restarted mid-run (before its first round)."""
        ...
    def begin(self, state: Any, target: FloatArray, fresh: BoolArray) -> Any: ...
    def send(self, state: Any, rnd: int,
             out_degree: FloatArray) -> tuple[Any, dict[str, AnyArray]]: ...
    def stand_in(self, state: Any, rnd: int) -> dict[str, AnyArray]: ...
    def take(self, state: Any, rnd: int, received: Received) -> Any: ...
    def average(self, state: Any) -> FloatArray: ...
    def memory_key(self, rnd: int) -> int: ...
    def messages_per_step(self, graph: Digraph) -> int: ...


# -- PI ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PIState:
    """``tau``, ``eta`` (A, c) and the input ``tau0`` held over the step (A, c)."""

    tau: FloatArray
    eta: FloatArray
    tau0: FloatArray


@dataclass(frozen=True)
class PIConsensus:
    """The note's PI dynamic average consensus, one Euler sub-step ``h = dt / p`` per round.

    ``tau`` tracks the network mean of this step's inputs: on a balanced graph
    ``d mean(tau)/dt = xi (mean(tau0) - mean(tau))`` exactly. Initialised
    ``tau = tau0``, ``eta = 0`` at an agent's first step; kept from step to step.
    """

    gains: PIGains
    rounds: int
    name: str = "pi"
    cumulative: bool = False
    needs_every_round: bool = False
    shares_measurements: bool = False
    linear: bool = True
    drain_rounds: int = 0
    rebase_all: bool = False
    fallback: str | None = None
    in_processes: bool = True
    central: bool = False

    def restarted(self, state: Any) -> Any:
        return state  # nothing of a restart changes this method's state

    @property
    def fields(self) -> dict[str, bool]:
        return {"tau": True, "eta": True}

    def initial(self, count: int, slots: int, channels: int,
                agents: IntArray | None = None) -> PIState:
        zeros = np.zeros((count, channels))
        return PIState(zeros, zeros.copy(), zeros.copy())

    def begin(self, state: PIState, target: FloatArray, fresh: BoolArray) -> PIState:
        fresh = fresh[:, None]
        return PIState(tau=np.where(fresh, target, state.tau),
                       eta=np.where(fresh, 0.0, state.eta), tau0=target)

    def send(self, state: PIState, rnd: int,
             out_degree: FloatArray) -> tuple[PIState, dict[str, FloatArray]]:
        return state, {"tau": state.tau, "eta": state.eta}

    def stand_in(self, state: PIState, rnd: int) -> dict[str, FloatArray]:
        # a neighbour never heard from adds no disagreement: count it at our own value
        return {"tau": state.tau[:, None, :], "eta": state.eta[:, None, :]}

    def take(self, state: PIState, rnd: int, received: Received) -> PIState:
        tau, eta = pi_round(
            state.tau, state.eta, state.tau0, sum_in_slot_order(received.values["tau"]),
            sum_in_slot_order(received.values["eta"]), received.in_degree, self.gains,
        )
        return evolve(state, tau=tau, eta=eta)

    def average(self, state: PIState) -> FloatArray:
        return state.tau

    def memory_key(self, rnd: int) -> int:
        return 0

    def messages_per_step(self, graph: Digraph) -> int:
        return len(graph.edges) * self.rounds

    def operator(self, graph: Digraph) -> StepOperator:
        return StepOperator.for_pi(graph, self.gains, self.rounds)


# -- ratio ----------------------------------------------------------------------------------


#: Below this weight an agent has given most of its mass away and received little back
#: (cut off, or its neighbours' sums late): y / z is then dominated by its own newest
#: input over a small weight, a spike, and the previous estimate is kept.
MIN_WEIGHT = 0.01


@dataclass(frozen=True)
class RatioState:
    """Masses ``y`` (A, c), ``z`` (A,); running sums given (``sent``, ``sent_weight``) and
    taken per in-neighbour slot (``received`` (A, slots, c), ``received_weight`` (A, slots));
    the last input ``last_input`` (A, c), the estimate ``tau = y / z`` (A, c), and
    ``new_life`` (A,): a restarted process, whose neighbours' sums so far are a baseline."""

    y: FloatArray
    z: FloatArray
    sent: FloatArray
    sent_weight: FloatArray
    received: FloatArray
    received_weight: FloatArray
    last_input: FloatArray
    tau: FloatArray
    new_life: BoolArray


@dataclass(frozen=True)
class RatioConsensus:
    """Ratio consensus over running sums: exact on any strongly connected digraph.

    The input of a cumulative method is the running total of the filter
    inputs (and the current centre), so ``y`` gains each step's change of it.
    ``fallback`` says why another method asked for runs this one instead.
    """

    rounds: int
    fallback: str | None = None
    name: str = "ratio"
    cumulative: bool = True
    needs_every_round: bool = False
    shares_measurements: bool = False
    linear: bool = True
    drain_rounds: int = 0
    rebase_all: bool = True
    in_processes: bool = True
    central: bool = False

    def restarted(self, state: RatioState) -> RatioState:
        """A restarted process: its neighbours' sums so far are a baseline to it."""
        return replace(state, new_life=np.ones(len(state.new_life), dtype=bool))

    @property
    def fields(self) -> dict[str, bool]:
        return {"sigma": True, "omega": False}

    def initial(self, count: int, slots: int, channels: int,
                agents: IntArray | None = None) -> RatioState:
        vectors, slotted = np.zeros((count, channels)), np.zeros((count, slots, channels))
        return RatioState(
            y=vectors, z=np.zeros(count), sent=vectors.copy(), sent_weight=np.zeros(count),
            received=slotted, received_weight=np.zeros((count, slots)),
            last_input=vectors.copy(), tau=vectors.copy(), new_life=np.zeros(count, bool),
        )

    def begin(self, state: RatioState, target: FloatArray, fresh: BoolArray) -> RatioState:
        column = fresh[:, None]
        y = np.where(column, target, state.y + (target - state.last_input))
        z = np.where(fresh, 1.0, state.z)
        return evolve(state, y=y, z=z, last_input=target, tau=_ratio(y, z, state.tau))

    def send(self, state: RatioState, rnd: int,
             out_degree: FloatArray) -> tuple[RatioState, dict[str, FloatArray]]:
        sent, sent_weight = ratio_give(state.y, state.z, state.sent, state.sent_weight,
                                       out_degree)
        return evolve(state, sent=sent, sent_weight=sent_weight), {
            "sigma": sent, "omega": sent_weight}

    def stand_in(self, state: RatioState, rnd: int) -> dict[str, FloatArray]:
        # a slot never heard from: what was already taken, i.e. no mass
        return {"sigma": state.received, "omega": state.received_weight}

    def take(self, state: RatioState, rnd: int, received: Received) -> RatioState:
        incoming, incoming_weight = received.values["sigma"], received.values["omega"]
        baseline, baseline_weight = state.received.copy(), state.received_weight.copy()
        # a neighbour that restarted sums from zero again
        baseline[received.restarted], baseline_weight[received.restarted] = 0.0, 0.0
        # a restarted process: what its neighbours gave its previous life is gone with it,
        # so their sums so far are the baseline (an original member takes them all)
        adopt = received.first & ~received.restarted & state.new_life[:, None]
        baseline[adopt], baseline_weight[adopt] = incoming[adopt], incoming_weight[adopt]
        y, z = ratio_take(state.y, state.z, received.out_degree, incoming, incoming_weight,
                          baseline, baseline_weight)
        return evolve(state, y=y, z=z, tau=_ratio(y, z, state.tau), received=incoming.copy(),
                       received_weight=incoming_weight.copy())

    def average(self, state: RatioState) -> FloatArray:
        return state.tau

    def memory_key(self, rnd: int) -> int:
        return 0

    def messages_per_step(self, graph: Digraph) -> int:
        return len(graph.edges) * self.rounds

    def operator(self, graph: Digraph) -> StepOperator:
        return StepOperator.for_ratio(graph, self.rounds)


def _ratio(y: FloatArray, z: FloatArray, previous: FloatArray) -> FloatArray:
    """``y / z``, keeping the previous estimate of an agent whose weight has vanished."""
    usable = z > MIN_WEIGHT
    return np.where(usable[:, None], y / np.where(usable, z, 1.0)[:, None], previous)


# -- finite time ---------------------------------------------------------------------------


@dataclass(frozen=True)
class FiniteTimeState:
    """The vector being averaged ``x`` and, inside a conjugate pair of factors, ``w = L x``."""

    x: FloatArray
    w: FloatArray


@dataclass(frozen=True)
class FiniteTimeConsensus:
    """The exact average in ``q`` rounds: one factor ``(I - L / lambda_j)`` per round.

    Every agent knows the graph, so every agent computes the same schedule
    (:func:`topologies.finite_time.finite_time_schedule`). Each step starts
    afresh from the running totals, ``x = u``: a message lost in one step leaves
    that step's average inexact (the last value known from that neighbour in
    the same round stands in), and the next step starts clean.
    """

    schedule: FiniteTimeSchedule
    name: str = "finite_time"
    cumulative: bool = True
    needs_every_round: bool = True
    shares_measurements: bool = False
    linear: bool = True
    drain_rounds: int = 0
    rebase_all: bool = False
    fallback: str | None = None
    in_processes: bool = True
    central: bool = False

    def restarted(self, state: Any) -> Any:
        return state  # nothing of a restart changes this method's state

    @property
    def rounds(self) -> int:
        return self.schedule.rounds

    @property
    def fields(self) -> dict[str, bool]:
        return {"x": True}

    def initial(self, count: int, slots: int, channels: int,
                agents: IntArray | None = None) -> FiniteTimeState:
        return FiniteTimeState(np.zeros((count, channels)), np.zeros((count, channels)))

    def begin(self, state: FiniteTimeState, target: FloatArray,
              fresh: BoolArray) -> FiniteTimeState:
        return FiniteTimeState(x=target.copy(), w=np.zeros_like(target))

    def send(self, state: FiniteTimeState, rnd: int,
             out_degree: FloatArray) -> tuple[FiniteTimeState, dict[str, FloatArray]]:
        return state, {"x": outgoing(self.schedule.stages[rnd], state.x, state.w)}

    def stand_in(self, state: FiniteTimeState, rnd: int) -> dict[str, FloatArray]:
        return {"x": outgoing(self.schedule.stages[rnd], state.x, state.w)[:, None, :]}

    def take(self, state: FiniteTimeState, rnd: int, received: Received) -> FiniteTimeState:
        x, w = apply_round(self.schedule.stages[rnd], state.x, state.w,
                           sum_in_slot_order(received.values["x"]), received.in_degree)
        return FiniteTimeState(x, w)

    def average(self, state: FiniteTimeState) -> FloatArray:
        return state.x

    def memory_key(self, rnd: int) -> int:
        return rnd  # a round's values mean something else in every round of a step

    def messages_per_step(self, graph: Digraph) -> int:
        return len(graph.edges) * self.rounds

    def operator(self, graph: Digraph) -> StepOperator:
        return StepOperator.mean(graph.n)


@dataclass(frozen=True)
class CentralizedConsensus:
    """The note's centralized architecture (its Fig. 1a): a centre hears every agent's input
    and tells every agent the network mean, so every agent steers on the centralized
    estimate. An engine baseline; the processes refuse it."""

    agents: int
    name: str = "centralized"
    rounds: int = 1
    cumulative: bool = True
    needs_every_round: bool = True
    shares_measurements: bool = False
    linear: bool = True
    drain_rounds: int = 0
    rebase_all: bool = False
    fallback: str | None = None
    in_processes: bool = False
    central: bool = True

    def restarted(self, state: Any) -> Any:
        return state  # nothing of a restart changes this method's state

    @property
    def fields(self) -> dict[str, bool]:
        return {"x": True}

    def initial(self, count: int, slots: int, channels: int,
                agents: IntArray | None = None) -> FiniteTimeState:
        return FiniteTimeState(np.zeros((count, channels)), np.zeros((count, 0)))

    def begin(self, state: FiniteTimeState, target: FloatArray,
              fresh: BoolArray) -> FiniteTimeState:
        return evolve(state, x=target.copy())

    def send(self, state: FiniteTimeState, rnd: int,
             out_degree: FloatArray) -> tuple[FiniteTimeState, dict[str, FloatArray]]:
        return state, {"x": state.x}

    def stand_in(self, state: FiniteTimeState, rnd: int) -> dict[str, FloatArray]:
        return {"x": state.x[:, None, :]}

    def take(self, state: FiniteTimeState, rnd: int, received: Received) -> FiniteTimeState:
        # the centre's exchange delivers the network mean in the single slot of "mean"
        return evolve(state, x=received.values["mean"][:, 0, :].copy())

    def average(self, state: FiniteTimeState) -> FloatArray:
        return state.x

    def memory_key(self, rnd: int) -> int:
        return 0

    def messages_per_step(self, graph: Digraph) -> int:
        # the centres over the graph (steering), every input up to the centre, the mean back
        return len(graph.edges) + 2 * self.agents

    def operator(self, graph: Digraph) -> StepOperator:
        return StepOperator.mean(graph.n)


# -- all rounds of a step as one linear map (the `operator` kernel) ---------------------------


@dataclass(frozen=True)
class StepOperator:
    """All ``p`` fault-free rounds of one step as one linear map over the agent axis.

    PI: with ``Z = [tau; eta]`` (stacked over agents), one round is
    ``Z' = M Z + B tau0`` with ``M = I + h A`` (:func:`topologies.stability.round_matrix`)
    and ``B = h xi [I; 0]``, so ``Z_p = M^p Z_0 + (sum_{q<p} M^q) B tau0 = Phi Z_0 + Gamma tau0``.
    Ratio: ``y' = W y``, ``z' = W z`` with the column-stochastic ``W`` of one round, ``W^p``
    per step. Finite time and centralized: the averaging projector ``1 1^T / N``.
    The same arithmetic as the rounds up to rounding.
    """

    kind: str
    phi: FloatArray
    gamma: FloatArray | None = None

    @classmethod
    def for_pi(cls, graph: Digraph, gains: PIGains, rounds: int) -> StepOperator:
        n = graph.n
        step = round_matrix(graph, gains.k_p, gains.k_i, gains.xi, gains.h)
        inject = np.zeros((2 * n, n))
        inject[:n] = gains.h * gains.xi * np.eye(n)
        phi, gamma = np.eye(2 * n), np.zeros((2 * n, n))
        for _ in range(rounds):
            gamma = step @ gamma + inject
            phi = step @ phi
        return cls("pi", phi, gamma)

    @classmethod
    def for_ratio(cls, graph: Digraph, rounds: int) -> StepOperator:
        share = 1.0 / (graph.out_degree + 1.0)
        mixing = np.diag(share)
        for k, nbrs in enumerate(graph.in_neighbours):
            for j in nbrs:
                mixing[k, j] += share[j]
        return cls("ratio", np.linalg.matrix_power(mixing, rounds))

    @classmethod
    def mean(cls, n: int) -> StepOperator:
        return cls("mean", np.full((n, n), 1.0 / n))

    def __call__(self, state: Any) -> Any:
        if self.kind == "pi":
            n = state.tau.shape[0]
            result = self.phi @ np.concatenate([state.tau, state.eta]) + self.gamma @ state.tau0
            return evolve(state, tau=result[:n], eta=result[n:])
        if self.kind == "ratio":
            y, z = self.phi @ state.y, self.phi @ state.z
            return evolve(state, y=y, z=z, tau=_ratio(y, z, state.tau))
        return evolve(state, x=self.phi @ state.x)


@dataclass(frozen=True)
class FloodingInputs:
    """What the flooding method needs of a run besides its graph (:func:`build_method`):
    every agent forms each item's information itself, from the basis and the noise."""

    basis: CosineBasis
    sigma: FloatArray
    flow_sigma: FloatArray
    steps: int
    with_centre: bool
    direct: bool
    resend_steps: int = 0


def _build_finite_time(section: Mapping[str, Any], graph: Digraph, dt: float, faults: FaultPlan,
                 flooding: FloodingInputs | None) -> ConsensusMethod:
    if section.get("rounds") is not None:
        raise ConfigError(
            "consensus.rounds cannot be set with consensus.method = finite_time: its "
            "rounds per step are the distinct nonzero Laplacian eigenvalues of the "
            "graph, which every agent computes; remove consensus.rounds"
        )
    if faults.loses_consensus_messages:
        # exact only when every message arrives: one lost value spoils that step's
        # average (measured on fig2, 10-50 % loss: gap 0.02-0.05 against 0.01-0.02 for
        # ratio consensus, running sums or not), so a plan that loses messages runs the
        # loss-robust method, and the run says so
        return RatioConsensus(10, fallback=(
            "finite_time falls back to ratio consensus (10 rounds per step): the fault "
            "plan loses consensus messages (or fixes), and a finite-time average is exact "
            "only when every message arrives"))
    return FiniteTimeConsensus(finite_time_schedule(graph))


def _build_flooding(section: Mapping[str, Any], graph: Digraph, dt: float, faults: FaultPlan,
              flooding: FloodingInputs | None) -> ConsensusMethod:
    if flooding is None:
        raise ConfigError("consensus.method = flooding needs the run's sensors and length")
    return build_flooding(graph, section.get("rounds"), flooding.basis, flooding.sigma,
                          flooding.flow_sigma, dt, flooding.steps, flooding.with_centre,
                          flooding.direct, flooding.resend_steps)


def _build_ratio(section: Mapping[str, Any], graph: Digraph, dt: float, faults: FaultPlan,
           flooding: FloodingInputs | None) -> ConsensusMethod:
    # column-stochastic: converges on every strongly connected digraph, any rounds
    rounds = section.get("rounds")
    return RatioConsensus(10 if rounds is None else rounds)


def _build_pi(section: Mapping[str, Any], graph: Digraph, dt: float, faults: FaultPlan,
        flooding: FloodingInputs | None) -> ConsensusMethod:
    rounds = section.get("rounds")
    rounds = 10 if rounds is None else rounds
    gains = PIGains(k_p=float(section["k_p"]), k_i=float(section["k_i"]),
                    xi=float(section["xi"]), h=dt / rounds)
    check_stability(graph, gains.k_p, gains.k_i, gains.xi, gains.h, dt=dt)
    return PIConsensus(gains, rounds)


def _build_centralized(section: Mapping[str, Any], graph: Digraph, dt: float, faults: FaultPlan,
                 flooding: FloodingInputs | None) -> ConsensusMethod:
    return CentralizedConsensus(graph.n)


@dataclass(frozen=True)
class Registered:
    """A consensus method as ``consensus.method`` names it: how it is built, what it is."""

    build: Callable[[Mapping[str, Any], Digraph, float, FaultPlan, FloodingInputs | None],
                    ConsensusMethod]
    meaning: str


#: Every consensus method by its ``consensus.method`` name (the schema's choices and the
#: docs come from here): a new method is its module and one entry (docs/extending.md).
METHODS: dict[str, Registered] = {
    "pi": Registered(_build_pi, "the note's"),
    "ratio": Registered(_build_ratio, "loss-robust running sums"),
    "finite_time": Registered(_build_finite_time, "exact average in q rounds"),
    "flooding": Registered(_build_flooding, "measurements, not matrices: exact"),
    "centralized": Registered(_build_centralized, "engine baseline"),
}


def build_method(section: Mapping[str, Any], graph: Digraph, dt: float, faults: FaultPlan,
                 flooding: FloodingInputs | None = None) -> ConsensusMethod:
    """The consensus method of a run's ``[consensus]`` section, checked for its graph.

    Parameters
    ----------
    section : mapping
        ``method``, ``rounds``, ``k_p``, ``k_i``, ``xi`` (``[consensus]``).
    graph : Digraph
    dt : float
        The step (s); PI takes ``h = dt / p`` per round.
    faults : FaultPlan
        A plan that loses consensus messages makes finite_time fall back.
    flooding : FloodingInputs, optional
        Needed with ``method = "flooding"``.

    Raises
    ------
    ConfigError
        An unknown method; ``consensus.rounds`` given with the finite-time method (its
        rounds come from the graph).
    UnstableConsensusError
        PI gains, graph and sub-step whose iteration diverges (the message says
        what to change).
    TopologyError
        A graph the finite-time schedule cannot handle.
    """
    name = section["method"]
    if name not in METHODS:
        raise ConfigError(f"unknown consensus.method {name!r}; expected one of {tuple(METHODS)}")
    return METHODS[name].build(section, graph, dt, faults, flooding)


def resend_steps(clock: str, faults: FaultPlan, tick: float) -> int:
    """Realtime flooding: steps an account takes to come back (two ticks, plus the injected
    delay and jitter), so an item in flight is not sent again meanwhile; lockstep: none."""
    if clock == "lockstep":
        return 0
    delay = max([link.delay + link.jitter
                 for link in (faults.edges, *faults.per_edge.values())] + [0.0])
    return 2 + int(np.ceil(delay / tick))


def spectral_radius(method: ConsensusMethod, graph: Digraph) -> float | None:
    """The PI iteration's spectral radius (neutral mode left out), ``None`` for other methods."""
    if not isinstance(method, PIConsensus):
        return None
    gains = method.gains
    return float(pi_spectral_radius(graph, gains.k_p, gains.k_i, gains.xi, gains.h))
