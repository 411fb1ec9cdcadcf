"""One step of one agent, SPEC section 8 (the note's Table 1), split where
messages are exchanged.

1. :func:`begin_step` -- take the fix, form ``ftilde`` (section 5) and the
   consensus input ``tau0`` (sections 6-7), and the circle centre to send.
2. :func:`consensus_round` -- ``p`` times, one round with the in-neighbours'
   values (section 7).
3. :func:`finish_step` -- ``I += N Cbar``, ``i += N ybar``, ``ahat = I^{-1} i``,
   ``fhat`` and its gradient at the fix, and the turn-rate command (section 3).

Every array in :class:`AgentState` has a leading agent axis: the in-process
engine advances all ``N`` agents at once, an agent process its one, with the
same functions and hence the same floating-point operations per agent.

The circle centre sent with the consensus messages is computed at the start
of the step from the new fix and the previous estimate, since it must be known
before the rounds; the steering law uses that same centre.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from agent import information, steering
from agent.basis import CosineBasis
from agent.consensus import PIGains, pi_round, ratio_give, ratio_take
from agent.errors import ConfigError, EstimateError, ShapeError
from agent.measurement import METHODS, flow_measurement, measurement_variance


@dataclass(frozen=True)
class AgentParams:
    """Everything an agent knows about the run (never the true flow).

    Parameters
    ----------
    agents : int
        ``N``, the swarm size (known to every agent).
    basis : CosineBasis
    gains : PIGains
    rounds : int
        ``p``, consensus rounds per step; ``gains.h`` should be ``dt / p``.
    dt : float
        World step.
    sigma : float
        Per-axis GPS noise standard deviation assumed by the filter.
    omega0, formation_gain : float
        Turn rate of the circle (radius ``1/|omega0|``) and ``K``.
    law : {"laplacian", "all_to_all", "consensus"}
    clip : float
        Largest ``|fhat|`` the steering law may use (< 1).
    measurement : {"exact", "paper"}
    eps : float
        Prior information ``I_0 = eps Id``.
    consensus : {"pi", "ratio"}
        The note's PI average consensus, or the loss-robust ratio consensus with
        running sums (:mod:`agent.consensus`).
    """

    agents: int
    basis: CosineBasis
    gains: PIGains
    rounds: int = 10
    dt: float = 0.1
    sigma: float = 0.01
    omega0: float = 1.0
    formation_gain: float = 0.5
    law: str = "laplacian"
    clip: float = 0.9
    measurement: str = "exact"
    eps: float = 1e-3
    consensus: str = "pi"

    def __post_init__(self) -> None:
        if self.consensus not in ("pi", "ratio"):
            raise ConfigError(f"consensus method must be 'pi' or 'ratio', got {self.consensus!r}")
        if self.agents < 1:
            raise ConfigError(f"agents must be >= 1, got {self.agents}")
        if self.rounds < 1:
            raise ConfigError(f"consensus rounds must be >= 1, got {self.rounds}")
        if not self.dt > 0:
            raise ConfigError(f"dt must be > 0, got {self.dt}")
        if not self.sigma > 0:
            raise ConfigError(
                f"sigma must be > 0 (the filter weights measurements by 1/R), got {self.sigma}"
            )
        if self.omega0 == 0 or not np.isfinite(self.omega0):
            raise ConfigError(f"omega0 must be finite and non-zero, got {self.omega0}")
        if not self.formation_gain > 0:
            raise ConfigError(f"formation gain K must be > 0, got {self.formation_gain}")
        if not 0 < self.clip < 1:
            raise ConfigError(f"clip must be in (0, 1), got {self.clip}")
        if self.measurement not in METHODS:
            raise ConfigError(f"measurement must be one of {METHODS}, got {self.measurement!r}")
        if not self.eps > 0:
            raise ConfigError(f"prior eps must be > 0, got {self.eps}")
        steering.check_law(self.law)

    @property
    def layout(self) -> information.ChannelLayout:
        return information.ChannelLayout(self.basis.size)

    @property
    def channels(self) -> int:
        """Length of ``tau``: the filter's ``d`` plus two for the centre (consensus law)."""
        return self.layout.channels + (2 if self.law == "consensus" else 0)

    @property
    def variance(self) -> float:
        return measurement_variance(self.sigma, self.dt)


@dataclass(frozen=True)
class AgentState:
    """State of ``A`` agents (leading axis ``A``; ``A = 1`` in a process).

    Attributes
    ----------
    step : int array (A,)
        Step of the last fix, -1 before the first.
    position, heading : arrays (A,)
        Last measured position and reported heading.
    information, vector, estimate : arrays (A, l, l), (A, l), (A, l)
        ``I_k``, ``i_k`` and ``ahat_k``.
    tau, eta, tau0 : float arrays (A, channels)
        Consensus states and held input.
    centre : complex array (A,)
        Estimated circle centre sent this step.
    started : bool array (A,)
        Whether the consensus state has been initialised (``tau = tau0``).
    solve_failures : int array (A,)
        Steps where ``I`` could not be factorised and the previous estimate was kept.
    y, z, sent, sent_weight, received, received_weight : arrays
        Ratio consensus only (empty otherwise): value and weight masses (A, c), (A,),
        where ``y`` holds the running total of the inputs ``tau0``;
        running sums given to each out-neighbour (A, c), (A,); the last running sums
        taken from each in-neighbour slot (A, slots, c), (A, slots); ``tau0_total``,
        this agent's inputs summed over all steps (A, c).
    """

    step: np.ndarray
    position: np.ndarray
    heading: np.ndarray
    information: np.ndarray
    vector: np.ndarray
    estimate: np.ndarray
    tau: np.ndarray
    eta: np.ndarray
    tau0: np.ndarray
    centre: np.ndarray
    started: np.ndarray
    solve_failures: np.ndarray
    y: np.ndarray
    z: np.ndarray
    sent: np.ndarray
    sent_weight: np.ndarray
    received: np.ndarray
    received_weight: np.ndarray
    tau0_total: np.ndarray

    @property
    def count(self) -> int:
        return self.step.shape[0]

    @property
    def consensus_target(self) -> np.ndarray:
        """What the agents' ``tau`` average: the current inputs (PI) or their totals (ratio)."""
        return self.tau0_total if self.tau0_total.shape[1] else self.tau0


def initial_state(params: AgentParams, count: int, slots: int = 0) -> AgentState:
    """A fresh state for ``count`` agents: prior information, no fix yet.

    ``slots`` is the number of in-neighbour slots (ratio consensus only).
    """
    size = params.basis.size
    information_matrix, vector = information.prior(size, params.eps, (count,))
    zeros = np.zeros((count, params.channels))
    ratio = params.consensus == "ratio"
    width = params.channels if ratio else 0
    return AgentState(
        step=np.full(count, -1, dtype=np.int64),
        position=np.zeros(count, dtype=complex),
        heading=np.zeros(count),
        information=information_matrix,
        vector=vector,
        estimate=np.zeros((count, size), dtype=complex),
        tau=zeros,
        eta=zeros.copy(),
        tau0=zeros.copy(),
        centre=np.zeros(count, dtype=complex),
        started=np.zeros(count, dtype=bool),
        solve_failures=np.zeros(count, dtype=np.int64),
        y=np.zeros((count, width)),
        z=np.zeros(count if ratio else 0),
        sent=np.zeros((count, width)),
        sent_weight=np.zeros(count if ratio else 0),
        received=np.zeros((count, slots if ratio else 0, width)),
        received_weight=np.zeros((count, slots if ratio else 0)),
        tau0_total=np.zeros((count, width)),
    )


def estimated_flow(
    params: AgentParams, estimate: np.ndarray, position: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``fhat = psi^T ahat`` and its partial derivatives at ``position``, clipped."""
    psi, dpsi_dx, dpsi_dy = params.basis.evaluate_with_gradient(position)
    flow = (psi * estimate).sum(axis=-1)
    flow_x = (dpsi_dx * estimate).sum(axis=-1)
    flow_y = (dpsi_dy * estimate).sum(axis=-1)
    return steering.clip_flow(flow, flow_x, flow_y, params.clip)


def interval_information(
    params: AgentParams,
    previous_position: np.ndarray,
    position: np.ndarray,
    previous_heading: np.ndarray,
    heading: np.ndarray,
) -> np.ndarray:
    """The filter channels of several one-step measurement intervals, summed.

    For fixes ``(r_{j-1}, theta_{j-1})``, ``(r_j, theta_j)`` of intervals
    ``j = 1..m`` (one step ``dt`` each), SPEC sections 5-7 give

        tau0 = sum_j [triu(psi_j psi_j^T / R), Re(psi_j ftilde_j / R), Im(psi_j ftilde_j / R)]

    with ``ftilde_j`` the measured flow of interval ``j`` and ``psi_j`` the basis
    where it applies. Information adds, so a realtime agent that could not
    keep up with the world's fixes folds the measurements of the steps it
    skipped into the next step it does run (:func:`begin_step`'s ``extra``)
    instead of losing them.

    Parameters
    ----------
    previous_position, position : complex arrays (m,)
    previous_heading, heading : float arrays (m,)

    Returns
    -------
    float array (d,)
        ``d = params.layout.channels``; zeros when ``m = 0``.
    """
    arrays = [np.asarray(previous_position, dtype=complex), np.asarray(position, dtype=complex),
              np.asarray(previous_heading, dtype=float), np.asarray(heading, dtype=float)]
    count = arrays[0].shape
    for name, value in zip(("previous position", "position", "previous heading", "heading"),
                           arrays, strict=True):
        if value.ndim != 1 or value.shape != count:
            raise ShapeError(f"interval {name}", count, value.shape)
    if count[0] == 0:
        return np.zeros(params.layout.channels)
    ftilde, where = flow_measurement(*arrays[:2], *arrays[2:], params.dt, params.measurement)
    channels = information.measurement_channels(
        params.basis.evaluate(where), ftilde, params.variance
    )
    return channels.sum(axis=0)


def begin_step(
    params: AgentParams,
    state: AgentState,
    step: int,
    position: np.ndarray,
    heading: np.ndarray,
    extra: np.ndarray | None = None,
) -> AgentState:
    """Table 1, items 1-3: take the fix of ``step``, form ``tau0`` and the centre.

    An agent without a previous fix (the first step, or after a restart)
    contributes zero information this step. The consensus state is initialised
    ``tau = tau0``, ``eta = 0`` the first time. ``extra`` (A, d), when given, is
    information of other intervals added to this step's (the steps a realtime
    agent skipped, from :func:`interval_information`).
    """
    position = np.asarray(position, dtype=complex)
    heading = np.asarray(heading, dtype=float)
    for name, value in (("fix position", position), ("fix heading", heading)):
        if value.shape != (state.count,):
            raise ShapeError(name, (state.count,), value.shape)
    if extra is not None and extra.shape != (state.count, params.layout.channels):
        raise ShapeError("extra information", (state.count, params.layout.channels),
                         extra.shape)
    has_previous = (state.step >= 0) & (state.step < step)
    elapsed = np.where(has_previous, step - state.step, 1) * params.dt
    ftilde, where = flow_measurement(
        state.position, position, state.heading, heading, elapsed, params.measurement
    )
    psi = params.basis.evaluate(where)
    # across a gap of several steps the noise is spread over a longer time:
    # R = 2 sigma^2 / elapsed^2, so the weight 1/R grows as (elapsed / dt)^2
    weight_scale = (elapsed / params.dt) ** 2
    tau0_filter = information.measurement_channels(psi, ftilde, params.variance)
    tau0_filter = tau0_filter * np.where(has_previous, weight_scale, 0.0)[:, None]
    if extra is not None:
        tau0_filter = tau0_filter + extra

    previous_flow = estimated_flow(params, state.estimate, position)[0]
    _, course_unit = steering.course(heading, previous_flow)
    centre = steering.circle_centre(position, course_unit, params.omega0)
    if params.law == "consensus":
        tau0 = np.concatenate([tau0_filter, centre.real[:, None], centre.imag[:, None]], axis=1)
    else:
        tau0 = tau0_filter
    fresh = ~state.started[:, None]
    consensus = {"tau": np.where(fresh, tau0, state.tau), "eta": np.where(fresh, 0.0, state.eta)}
    if params.consensus == "ratio":
        # the agents agree on the running total of everyone's inputs: each input
        # enters the conserved mass once, and I_k is rebuilt from the total
        y = np.where(fresh, tau0, state.y + tau0)
        z = np.where(fresh[:, 0], 1.0, state.z)
        total = np.where(fresh, tau0, state.tau0_total + tau0)
        consensus.update(y=y, z=z, tau=_ratio_estimate(y, z, state.tau), tau0_total=total)
    return replace(
        state,
        step=np.full(state.count, step, dtype=np.int64),
        position=position,
        heading=heading,
        tau0=tau0,
        centre=centre,
        started=np.ones(state.count, dtype=bool),
        **consensus,
    )


def consensus_round(
    params: AgentParams,
    state: AgentState,
    neighbour_tau_sum: np.ndarray,
    neighbour_eta_sum: np.ndarray,
    in_degree: np.ndarray,
) -> AgentState:
    """Table 1, item 4: one PI round given the sums of the in-neighbours' ``tau``, ``eta``."""
    expected = (state.count, params.channels)
    for name, value in (("tau sum", neighbour_tau_sum), ("eta sum", neighbour_eta_sum)):
        if value.shape != expected:
            raise ShapeError(f"neighbour {name}", expected, value.shape)
    tau, eta = pi_round(
        state.tau, state.eta, state.tau0, neighbour_tau_sum, neighbour_eta_sum, in_degree,
        params.gains,
    )
    return replace(state, tau=tau, eta=eta)


def ratio_give_round(params: AgentParams, state: AgentState, out_degree: np.ndarray) -> AgentState:
    """Ratio consensus, first half of a round: the running sums to send this round."""
    sent, sent_weight = ratio_give(state.y, state.z, state.sent, state.sent_weight, out_degree)
    return replace(state, sent=sent, sent_weight=sent_weight)


def ratio_take_round(
    params: AgentParams,
    state: AgentState,
    incoming: np.ndarray,
    incoming_weight: np.ndarray,
    out_degree: np.ndarray,
) -> AgentState:
    """Ratio consensus, second half: take the in-neighbours' newest running sums.

    ``tau = y / z`` is the agent's estimate of the average input afterwards.
    """
    if incoming.shape != state.received.shape:
        raise ShapeError("incoming running sums", state.received.shape, incoming.shape)
    y, z = ratio_take(
        state.y, state.z, out_degree, incoming, incoming_weight, state.received,
        state.received_weight,
    )
    return replace(
        state, y=y, z=z, tau=_ratio_estimate(y, z, state.tau), received=incoming.copy(),
        received_weight=incoming_weight.copy(),
    )


#: Below this weight an agent has given most of its mass away and received little
#: back (cut off, or its neighbours' sums late): y / z is then dominated by its own
#: newest input over a small weight, a spike, and the previous estimate is kept.
#: (Synchronous rounds on a regular graph keep z = 1.)
_MIN_WEIGHT = 0.01


def _ratio_estimate(y: np.ndarray, z: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """``y / z``, keeping the previous estimate of an agent whose weight has vanished."""
    usable = z > _MIN_WEIGHT
    return np.where(usable[:, None], y / np.where(usable, z, 1.0)[:, None], previous)


def finish_step(
    params: AgentParams,
    state: AgentState,
    neighbour_centre_sum: np.ndarray,
    in_degree: np.ndarray,
) -> tuple[AgentState, np.ndarray]:
    """Table 1, items 5-7: filter update, flow estimate and turn-rate command.

    Returns
    -------
    state : AgentState
    command : float array (A,)
        Turn rate ``u_k`` to hold over the next step.
    """
    layout = params.layout
    mean_information, mean_vector = information.split_channels(
        state.tau[:, : layout.channels], layout
    )
    agents = float(params.agents)
    if params.consensus == "ratio":
        # tau estimates the network mean of the inputs summed over all steps so far:
        # I_k = I_0 + N Cbar_k, so an input not yet mixed in only shifts the newest
        # information, and an error is never integrated
        base_matrix, base_vector = information.prior(params.basis.size, params.eps,
                                                     (state.count,))
    else:
        base_matrix, base_vector = state.information, state.vector
    information_matrix, vector = information.accumulate(
        base_matrix, base_vector, agents * mean_information, agents * mean_vector
    )
    estimate, failures = _solve_or_keep(information_matrix, vector, state.estimate)

    flow, flow_x, flow_y = estimated_flow(params, estimate, state.position)
    speed, course_unit = steering.course(state.heading, flow)
    degree = np.asarray(in_degree, dtype=float)
    if params.law == "laplacian":
        offset = steering.laplacian_offset(state.centre, neighbour_centre_sum, degree)
    elif params.law == "all_to_all":
        # on the complete graph (L c)_k = N (c_k - mean c)
        offset = steering.laplacian_offset(state.centre, neighbour_centre_sum, degree) / (
            degree + 1.0
        )
    else:
        mean_centre = state.tau[:, -2] + 1j * state.tau[:, -1]
        offset = state.centre - mean_centre
    nu = steering.course_rate(speed, course_unit, offset, params.omega0, params.formation_gain)
    command = steering.turn_rate(speed, course_unit, nu, flow, flow_x, flow_y)
    new_state = replace(
        state,
        information=information_matrix,
        vector=vector,
        estimate=estimate,
        solve_failures=state.solve_failures + failures,
    )
    return new_state, command


def _solve_or_keep(
    information_matrix: np.ndarray, vector: np.ndarray, previous: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Solve every agent's filter; an agent whose ``I`` fails keeps its last estimate."""
    try:
        return information.solve(information_matrix, vector), np.zeros(len(vector), np.int64)
    except EstimateError:
        estimate = previous.copy()
        failures = np.zeros(len(vector), np.int64)
        for k in range(len(vector)):
            try:
                estimate[k] = information.solve(information_matrix[k], vector[k])
            except EstimateError:
                failures[k] = 1
        return estimate, failures
