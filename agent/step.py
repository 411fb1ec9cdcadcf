"""One step of the agents (the note's Table 1), and the driver that runs it over an exchange.

:func:`run_step` is the whole step, the same for the in-process engine (all
``N`` agents at once, an :class:`agent.exchange.InMemoryExchange`) and for an
agent process (one agent, an :class:`agent.zenoh_exchange.ZenohExchange`):

1. :func:`begin_step` -- take the fix, form the flow measurement ``ftilde``
   (``docs/method.md``, section 5), the filter input ``tau0 = [C, y]`` (section 6)
   and this step's circle centre;
2. ``p`` rounds: the consensus method's values go out, the in-neighbours'
   come back, the method folds them in (section 7);
3. :func:`finish_step` -- ``I = I_0 + N Cbar`` (or ``I += N Cbar``), ``ahat = I^{-1} i``,
   ``fhat`` and its gradient at the fix, and the turn-rate command (section 3).

Every array in :class:`AgentState` has a leading agent axis, and every
function here returns a new state, so the engine and a process run the same
floating-point operations per agent.

The circle centre sent with the consensus messages is computed at the start
of the step from the new fix and the previous estimate, since it must be
known before the rounds; the steering law uses that same centre.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from agent import information, steering
from agent.arrays import BoolArray, ComplexArray, FloatArray, IntArray, RecordArray
from agent.consensus import ConsensusMethod
from agent.errors import ShapeError
from agent.evolve import evolve
from agent.exchange import Exchange, Outgoing
from agent.flooding import DIRECT, EMPTY, FloodingConsensus
from agent.measurement import flow_measurement, heading_integral_factor, measurement_variance
from agent.prediction import predict_motion
from agent.slot_order import sum_in_slot_order
from agent.spec import RunSpec

if TYPE_CHECKING:
    from _typeshed import DataclassInstance


@dataclass(frozen=True)
class Fix:
    """What the world tells ``A`` agents at a step: measured positions and headings, and
    the fix of the step before (``None`` at step 0) so that a measurement never spans a
    skipped step; ``flow`` is the direct flow sensor's reading (``measurement = direct``)."""

    position: ComplexArray
    heading: FloatArray
    previous_position: ComplexArray | None = None
    previous_heading: FloatArray | None = None
    flow: ComplexArray | None = None
    #: which agents take this fix (the engine's agents whose fix was lost sit the step out,
    #: and make no measurement item of it); ``None``: all
    present: BoolArray | None = None
    #: the membership changed at this step: the consensus starts afresh over the agents
    #: that are there (``members`` of them; ``docs/method.md`` section 7d)
    rebase: bool = False
    members: int | None = None


@dataclass(frozen=True)
class AgentState:
    """State of ``A`` agents (leading axis ``A``; ``A = 1`` in a process).

    Attributes
    ----------
    step : int array (A,)
        Step of the last fix, -1 before the first.
    position, heading : arrays (A,)
        Last measured position and reported heading.
    variance, flow_variance : float arrays (A,)
        Each vehicle's measurement variances ``R_k`` (position difference; direct sensor).
    information, vector, estimate : arrays (A, l, l), (A, l), (A, l)
        ``I_k``, ``i_k`` and ``ahat_k``.
    tau0, total : float arrays (A, d)
        This step's filter input and the running total over all steps.
    centre : complex array (A,)
        Estimated circle centre sent this step.
    started : bool array (A,)
        Whether the consensus state has been initialised.
    solve_failures, held : int arrays (A,)
        Steps where ``I`` could not be factorised, or the rounds were cut short of
        an exact average, and the previous estimate was kept.
    projected : int array (A,)
        Steps where ``I`` had lost positive definiteness and was projected onto
        ``I >= I_0`` (:func:`_solve`).
    consensus : the method's state (:mod:`agent.consensus`)
    members : int array (A,)
        The agents the consensus averages over (``N`` but while some are gone).
    """

    step: IntArray
    position: ComplexArray
    heading: FloatArray
    variance: FloatArray
    flow_variance: FloatArray
    information: FloatArray
    vector: ComplexArray
    estimate: ComplexArray
    tau0: FloatArray
    total: FloatArray
    centre: ComplexArray
    started: BoolArray
    solve_failures: IntArray
    projected: IntArray
    held: IntArray
    consensus: Any
    #: how many agents' information the consensus averages over (N, or fewer while some
    #: are gone), per agent
    members: IntArray

    @property
    def count(self) -> int:
        count: int = self.step.shape[0]
        return count


def initial_state(spec: RunSpec, agents: IntArray, slots: int) -> AgentState:
    """A fresh state for the agents ``agents`` (indices): prior information, no fix yet.

    ``slots`` is the number of in-neighbour slots the exchange gives.
    """
    agents = np.asarray(agents, dtype=np.intp)
    count, size, channels = len(agents), spec.basis.size, spec.layout.channels
    information_matrix, vector = information.prior(size, spec.prior_information, (count,))
    return AgentState(
        step=np.full(count, -1, dtype=np.int64),
        position=np.zeros(count, dtype=complex),
        heading=np.zeros(count),
        variance=measurement_variance(spec.sigma[agents], spec.dt),
        flow_variance=spec.flow_sigma[agents] ** 2,
        information=information_matrix,
        vector=vector,
        estimate=np.zeros((count, size), dtype=complex),
        tau0=np.zeros((count, channels)),
        total=np.zeros((count, channels)),
        centre=np.zeros(count, dtype=complex),
        started=np.zeros(count, dtype=bool),
        solve_failures=np.zeros(count, dtype=np.int64),
        projected=np.zeros(count, dtype=np.int64),
        held=np.zeros(count, dtype=np.int64),
        members=np.full(count, spec.agents, dtype=np.int64),
        consensus=spec.method.initial(count, slots, spec.channels, agents=agents),
    )


def estimated_flow(
    spec: RunSpec, estimate: ComplexArray, position: ComplexArray
) -> tuple[ComplexArray, ComplexArray, ComplexArray]:
    """``fhat = psi^T ahat`` and its partial derivatives at ``position``, clipped."""
    psi, dpsi_dx, dpsi_dy = spec.basis.evaluate_with_gradient(position)
    flow = (psi * estimate).sum(axis=-1)
    flow_x = (dpsi_dx * estimate).sum(axis=-1)
    flow_y = (dpsi_dy * estimate).sum(axis=-1)
    return steering.clip_flow(flow, flow_x, flow_y, float(spec.estimator.clip))


def _flow_only(spec: RunSpec, estimate: ComplexArray, position: ComplexArray) -> ComplexArray:
    """``fhat`` alone, clipped as :func:`estimated_flow` clips it (no gradient needed)."""
    flow = (spec.basis.evaluate(position) * estimate).sum(axis=-1)
    limit = float(spec.estimator.clip)
    speed = np.abs(flow)
    clipped: ComplexArray = flow * np.where(speed > limit, limit / np.maximum(speed, 1e-300),
                                            1.0)
    return clipped


def interval_information(
    spec: RunSpec,
    previous_position: ComplexArray,
    position: ComplexArray,
    previous_heading: FloatArray,
    heading: FloatArray,
    variance: float,
) -> FloatArray:
    """The filter channels of several one-step measurement intervals, summed.

    For fixes ``(r_{j-1}, theta_{j-1})``, ``(r_j, theta_j)`` of intervals
    ``j = 1..m`` (one step ``dt`` each),

        tau0 = sum_j [triu(psi_j psi_j^T / R), Re(psi_j ftilde_j / R), Im(psi_j ftilde_j / R)]

    with ``ftilde_j`` the measured flow of interval ``j`` and ``psi_j`` the basis
    where it applies. Information adds, so a realtime agent that could not
    keep up with the world's fixes folds the measurements of the steps it
    skipped into the next step it does run (:func:`begin_step`'s ``extra``)
    instead of losing them.

    Returns
    -------
    float array (d,)
        ``d = spec.layout.channels``; zeros when ``m = 0``.
    """
    arrays = [np.asarray(previous_position, dtype=complex), np.asarray(position, dtype=complex),
              np.asarray(previous_heading, dtype=float), np.asarray(heading, dtype=float)]
    count = arrays[0].shape
    for name, value in zip(("previous position", "position", "previous heading", "heading"),
                           arrays, strict=True):
        if value.ndim != 1 or value.shape != count:
            raise ShapeError(f"interval {name}", count, value.shape)
    if count[0] == 0:
        return np.zeros(spec.layout.channels)
    ftilde, where = flow_measurement(arrays[0], arrays[1], arrays[2], arrays[3], spec.dt,
                                     _difference(spec))
    channels = information.measurement_channels(spec.basis.evaluate(where), ftilde, variance)
    summed: FloatArray = channels.sum(axis=0)
    return summed


def _difference(spec: RunSpec) -> str:
    """The position-difference method (``direct`` runs fold skipped fixes the exact way)."""
    method = spec.estimator.measurement
    return "exact" if method == "direct" else method


def _measure(spec: RunSpec, state: AgentState, step: int, fix: Fix) -> FloatArray:
    """This step's filter input ``tau0 = [triu(C), Re y, Im y]`` of every agent (A, d)."""
    if spec.estimator.measurement == "direct":
        psi = spec.basis.evaluate(fix.position)
        # (a direct run's fixes carry the flow reading)
        return information.measurement_channels(psi, cast(ComplexArray, fix.flow),
                                                state.flow_variance)
    ftilde, where, has_previous, elapsed, _ = _difference_measurement(spec, state, step, fix)
    tau0 = information.measurement_channels(spec.basis.evaluate(where), ftilde, state.variance)
    # across a gap of several steps the noise is spread over a longer time:
    # R = 2 sigma^2 / elapsed^2, so the weight 1/R grows as (elapsed / dt)^2
    weight_scale = (elapsed / spec.dt) ** 2
    weighted: FloatArray = tau0 * np.where(has_previous, weight_scale, 0.0)[:, None]
    return weighted


def _items(spec: RunSpec, state: AgentState, step: int, fix: Fix,
           centre: ComplexArray) -> tuple[RecordArray, BoolArray]:
    """This step's measurement items of every agent and which are made (flooding,
    ``docs/method.md`` 7c)."""
    method = cast(FloodingConsensus, spec.method)  # the method that shares measurements
    if spec.estimator.measurement == "direct":
        gap = np.full(state.count, DIRECT)
        point, ftilde = fix.position, np.asarray(fix.flow, dtype=complex)
    else:
        ftilde, point, has_previous, _, gap = _difference_measurement(spec, state, step, fix)
        gap = np.where(has_previous, gap, EMPTY)
    return method.make_items(state.consensus, step, gap, point, ftilde, centre)


def _difference_measurement(
    spec: RunSpec, state: AgentState, step: int, fix: Fix
) -> tuple[ComplexArray, ComplexArray, BoolArray, FloatArray, IntArray]:
    """``ftilde`` and where it applies from the fix and the one before (``docs/method.md``
    section 5), whether there was one before, the time between them and the steps."""
    previous, previous_heading, last = state.position, state.heading, state.step
    if fix.previous_position is not None:
        # the agent missed the fix before this one: measure over [step - 1, step]
        # all the same, with the world's copy of that fix
        use = (last != step - 1) & np.isfinite(fix.previous_position)
        previous = np.where(use, fix.previous_position, previous)
        # (a fix names the heading before wherever it names the position before)
        previous_heading = np.where(use, cast(FloatArray, fix.previous_heading),
                                    previous_heading)
        last = np.where(use, step - 1, last)
    has_previous = (last >= 0) & (last < step)
    gap = np.where(has_previous, step - last, 1)
    elapsed = gap * spec.dt
    ftilde, where = flow_measurement(previous, fix.position, previous_heading, fix.heading,
                                     elapsed, _difference(spec))
    return ftilde, where, has_previous, elapsed, gap


def begin_step(
    spec: RunSpec, state: AgentState, step: int, fix: Fix, extra: FloatArray | None = None
) -> AgentState:
    """Table 1, items 1-3: take the fix of ``step``, form ``tau0``, the centre and the
    consensus method's input.

    An agent without a previous fix (the first step, or after a restart)
    contributes no information this step. ``extra`` (A, d), when given, is
    information of other intervals added to this step's (the steps a realtime
    agent skipped, from :func:`interval_information`).
    """
    position = np.asarray(fix.position, dtype=complex)
    heading = np.asarray(fix.heading, dtype=float)
    for name, value in (("fix position", position), ("fix heading", heading)):
        if value.shape != (state.count,):
            raise ShapeError(name, (state.count,), value.shape)
    channels = spec.layout.channels
    if extra is not None and extra.shape != (state.count, channels):
        raise ShapeError("extra information", (state.count, channels), extra.shape)
    method = spec.method
    fix = evolve(fix, position=position, heading=heading)
    centre = _centre(spec, state.estimate, position, heading)
    if method.shares_measurements:
        # the step's input is its measurement items; their information is what the
        # holders derive from them
        items, made = _items(spec, state, step, fix, centre)
        if fix.present is not None:
            made = made & fix.present
        flooding = cast(FloodingConsensus, method)  # the method that shares measurements
        tau0 = flooding.item_channels(items) * made[:, None]
        consensus = flooding.measure(state.consensus, items, made)
    else:
        tau0 = _measure(spec, state, step, fix)
    measured = tau0
    if extra is not None:
        tau0 = tau0 + extra
    fresh = ~state.started
    # a forgetting filter discounts the running totals before this step's input joins
    # them (docs/method.md 6b): T <- lambda T + tau0, linear, so every average stays exact
    kept = state.total if spec.discount == 1.0 else spec.discount * state.total
    total = np.where(fresh[:, None], tau0, kept + tau0)
    members = state.members
    if not method.shares_measurements:
        def with_centre(target: FloatArray) -> FloatArray:
            if not spec.law.carries_centre:
                return target
            return np.concatenate([target, centre.real[:, None], centre.imag[:, None]], axis=1)

        target = with_centre(total if method.cumulative else tau0)
        if fix.rebase:
            # a new membership: every agent there starts the consensus afresh at this step
            # from what it holds (the caller gave it a new consensus state)
            fresh = np.ones(state.count, dtype=bool)
        consensus = state.consensus
        if extra is not None and not method.cumulative and fresh.any():
            # a fresh tracker starts at the step's own measurement: the folded intervals
            # are an impulse its dynamics carry in (started at it, the tracked mean's lag
            # would count it about 1 / (xi dt) times over)
            consensus = method.begin(consensus, with_centre(measured), fresh)
            fresh = np.zeros(state.count, dtype=bool)
        consensus = method.begin(consensus, target, fresh)
    if fix.members is not None:
        members = np.full(state.count, fix.members, dtype=np.int64)
    return evolve(
        state,
        step=np.full(state.count, step, dtype=np.int64),
        position=position,
        heading=heading,
        tau0=tau0,
        total=total,
        centre=centre,
        started=np.ones(state.count, dtype=bool),
        consensus=consensus,
        members=members,
    )


@dataclass(frozen=True)
class StepResult:
    """The agents after a step, their commands, and how many rounds ran."""

    state: AgentState
    command: FloatArray
    rounds: int
    missing: int


def run_step(
    spec: RunSpec,
    state: AgentState,
    step: int,
    fix: Fix,
    exchange: Exchange,
    extra: FloatArray | None = None,
) -> StepResult:
    """The whole of Table 1 for the agents of ``state``: measure, ``p`` rounds, steer.

    The lockstep and engine order: the command comes after the rounds, from the
    estimate they give and the neighbours' centres of round 0. The exchange may
    end the rounds early (:meth:`Exchange.round_allowed`); a method that needs
    every round (finite time) then keeps its previous estimate for this step.
    A realtime agent steers first: :func:`run_realtime_step`.
    """
    state = begin_step(spec, state, step, fix, extra)
    consensus, centre_sum, done, missing = _rounds(spec, state, step, exchange, True)
    state, command = finish_step(spec, evolve(state, consensus=consensus), centre_sum,
                                 exchange.in_degree, _complete(spec, done))
    # (a step that steers has a command)
    return StepResult(state, cast(FloatArray, command), done, missing)


def run_realtime_step(
    spec: RunSpec,
    state: AgentState,
    step: int,
    fix: Fix,
    exchange: Exchange,
    steer: Callable[[FloatArray], None],
    extra: FloatArray | None = None,
    lead: int = 0,
    held: FloatArray | None = None,
) -> StepResult:
    """A realtime agent's step: steer first, then the rounds, over the same functions.

    The command is computed as soon as the fix is in, from the estimate it has and
    its neighbours' newest centres
    (:meth:`agent.zenoh_exchange.ZenohExchange.newest_centre_sum`), and handed to
    ``steer`` before the rounds begin; the rounds then update the estimate for the
    next step. The command is never held up by a slow round, and an agent that
    falls behind still steers on its last good estimate. ``lead`` > 0 (an agent
    ``lead`` ticks behind the world) steers from where the vehicle will be when the
    command takes effect; ``held`` are the turn rates the world applies until then,
    ``(lead, A)`` (the commands in flight, oldest first) or ``(A,)`` (one held)
    (:mod:`agent.prediction`).
    """
    method = spec.method
    state = begin_step(spec, state, step, fix, extra)
    command = _command(spec, _ahead(spec, state, lead, held), method.average(state.consensus),
                       exchange.newest_centre_sum(state.centre), exchange.in_degree)
    steer(command)
    consensus, _, done, missing = _rounds(spec, state, step, exchange, False)
    state, _ = finish_step(spec, evolve(state, consensus=consensus), None,
                           exchange.in_degree, _complete(spec, done), steer=False)
    return StepResult(state, command, done, missing)


def _rounds(spec: RunSpec, state: AgentState, step: int, exchange: Exchange,
            centres: bool) -> tuple[Any, ComplexArray | None, int, int]:
    """The step's rounds (and, after the last step, a draining method's drain).

    Returns the consensus state, the in-neighbours' centre sum of round 0 (when
    ``centres``; zeros if no round ran), and the rounds done and values missing.
    """
    method: ConsensusMethod = spec.method
    consensus, centre_sum, done, missing = state.consensus, None, 0, 0
    # after the last step a method that relays what it holds drains what is in flight
    rounds = method.rounds + (exchange.drain_rounds if step >= spec.steps else 0)
    for rnd in range(rounds):
        # asked before the method gives anything away: a round given but never held would
        # create mass (ratio consensus' running sums)
        if not exchange.round_allowed(step, rnd):
            break
        consensus, values = method.send(consensus, rnd, exchange.out_degree)
        received = exchange.exchange(step, rnd, Outgoing(
            values, method.stand_in(consensus, rnd), state.centre, method.memory_key(rnd)))
        if rnd == 0 and centres:
            centre_sum = sum_in_slot_order(received.values["centre"][..., None])[..., 0]
        consensus = method.take(consensus, rnd, received)
        done, missing = done + 1, missing + received.missing
    if centres and centre_sum is None:
        centre_sum = np.zeros(state.count, dtype=complex)
    return consensus, centre_sum, done, missing


def _complete(spec: RunSpec, done: int) -> bool:
    """Whether the rounds done leave a usable average."""
    method = spec.method
    return done >= method.rounds or not method.needs_every_round


def finish_step(
    spec: RunSpec,
    state: AgentState,
    neighbour_centre_sum: ComplexArray | None,
    in_degree: FloatArray,
    complete: bool = True,
    steer: bool = True,
) -> tuple[AgentState, FloatArray | None]:
    """Table 1, items 5-7: filter update, flow estimate and turn-rate command.

    A cumulative method's average is of the running totals, so
    ``I_k = I_0 + N Cbar_k`` (an input not yet mixed in shifts only the newest
    information, and an error is never integrated); the PI consensus tracks
    each step's inputs, so ``I_k += N Cbar_k``. A forgetting filter
    (``estimator.half_life``, ``docs/method.md`` 6b) discounts the measurements'
    part by ``lambda`` first, ``I_k <- I_0 + lambda (I_k - I_0) + N Cbar_k`` (the
    cumulative methods' totals are discounted in :func:`begin_step`). An incomplete
    step (its rounds cut short of what the method needs) keeps the previous estimate.

    Returns
    -------
    state : AgentState
    command : float array (A,) or None
        Turn rate ``u_k`` to hold over the next step (``None`` when not ``steer``).
    """
    method, layout = spec.method, spec.layout
    average = method.average(state.consensus)
    if complete:
        mean_information, mean_vector = information.split_channels(
            average[:, : layout.channels], layout)
        if method.cumulative:
            base_matrix, base_vector = _prior(spec.basis.size, spec.prior_information,
                                              state.count)
        else:
            base_matrix, base_vector = state.information, state.vector
            if spec.discount != 1.0:  # the old measurements' part forgets; the prior stays
                prior_matrix, _ = _prior(spec.basis.size, spec.prior_information, state.count)
                base_matrix = prior_matrix + spec.discount * (base_matrix - prior_matrix)
                base_vector = spec.discount * base_vector
        agents = state.members.astype(float)
        information_matrix, vector = information.accumulate(
            base_matrix, base_vector, agents[:, None, None] * mean_information,
            agents[:, None] * mean_vector)
        estimate, projected, failures = _solve(spec, information_matrix, vector,
                                               state.estimate)
        state = evolve(state, information=information_matrix, vector=vector,
                        estimate=estimate, solve_failures=state.solve_failures + failures,
                        projected=state.projected + projected)
    else:
        state = evolve(state, held=state.held + 1)
    if not steer:  # the command went out before the rounds (:func:`run_realtime_step`)
        return state, None
    # (a step that steers gives its neighbours' centres)
    return state, _command(spec, state, average, cast(ComplexArray, neighbour_centre_sum),
                           in_degree)


def _ahead(spec: RunSpec, state: AgentState, lead: int,
           held: FloatArray | None) -> AgentState:
    """The state as it will be ``lead`` steps on under the turn rates ``held`` (its centre
    too)."""
    if lead <= 0 or held is None:
        return state
    position, heading = predict_motion(
        state.position, state.heading, held, lambda r: _flow_only(spec, state.estimate, r),
        spec.dt, lead)
    return evolve(state, position=position, heading=heading,
                  centre=_centre(spec, state.estimate, position, heading))


def _centre(spec: RunSpec, estimate: ComplexArray, position: ComplexArray,
            heading: FloatArray) -> ComplexArray:
    """The circle centre (3.1) of the course over ground in the estimated flow."""
    _, course_unit = steering.course(heading, _flow_only(spec, estimate, position))
    return steering.circle_centre(position, course_unit, spec.omega0)


#: substitutions of the midpoint turn rate's fixed point (:func:`_command`): 1 left the
#: centres drifting 0.06-0.09 radii on fig2 seeds 0-3, 2 0.015-0.05, 3 0.006-0.038
MIDPOINT_ITERATIONS = 3


@lru_cache(maxsize=8)
def _prior(size: int, value: float, count: int) -> tuple[FloatArray, ComplexArray]:
    """The prior of ``count`` agents, made once (read-only: every use makes new arrays)."""
    matrix, vector = information.prior(size, value, (count,))
    matrix.flags.writeable = vector.flags.writeable = False
    return matrix, vector


def _command(spec: RunSpec, state: AgentState, average: FloatArray,
             neighbour_centre_sum: ComplexArray, in_degree: FloatArray) -> FloatArray:
    """The turn rate to hold over the step: the formation law taken at the step's middle.

    The law (:func:`_law`) gives the turn rate ``u(x)`` that keeps a centre still at
    the state ``x``; held over ``dt`` from the step's start it is right only there,
    and in a flow the centres drift by ``O(dt^2)`` a step. Held at the midpoint value,

        u = u(x(t + dt/2; u)),

    (the state half a step on under ``u`` itself, in the estimated flow; a fixed
    point found by :data:`MIDPOINT_ITERATIONS` substitutions) it is second order in
    ``dt``. Measured on fig2, seeds 0-9 (PI): the common centre moved 0.29-1.03
    radii from t = 50 s to 150 s held at the start, 0.006-0.038 at the midpoint, and
    the centre spread fell from 0.012-0.022 to 0.007-0.014 (docs/method.md,
    section 3).
    """
    flows = estimated_flow(spec, state.estimate, state.position)
    rate = _law(spec, state.heading, state.centre, flows, average, neighbour_centre_sum,
                in_degree)
    half = 0.5 * spec.dt
    for _ in range(MIDPOINT_ITERATIONS):
        # half a step on under ``rate``, the heading integral exact, the flow of the start
        # (its change over the half step moves the midpoint by O(dt^2) only)
        heading = state.heading + rate * half
        position = state.position + half * (
            np.exp(1j * state.heading) * heading_integral_factor(rate * half) + flows[0])
        middle = estimated_flow(spec, state.estimate, position)
        _, course_unit = steering.course(heading, middle[0])
        centre = steering.circle_centre(position, course_unit, spec.omega0)
        rate = _law(spec, heading, centre, middle, average, neighbour_centre_sum, in_degree)
    return rate


def _law(spec: RunSpec, heading: FloatArray, centre: ComplexArray,
         flows: tuple[ComplexArray, ComplexArray, ComplexArray], average: FloatArray,
         neighbour_centre_sum: ComplexArray, in_degree: FloatArray) -> FloatArray:
    """The formation law's turn rate (``docs/method.md``, section 3) at the heading and
    centre given, on the estimated flow ``flows`` there (``fhat`` and its gradient)."""
    flow, flow_x, flow_y = flows
    speed, course_unit = steering.course(heading, flow)
    degree = np.asarray(in_degree, dtype=float)
    law = spec.law
    # the consensus law's mean centre rides as the consensus vector's last two channels
    mean_centre = average[:, -2] + 1j * average[:, -1] if law.carries_centre else None
    offset = law.offset(centre, neighbour_centre_sum, degree, mean_centre)
    nu = steering.course_rate(speed, course_unit, offset, spec.omega0,
                              float(spec.formation.gain))
    return steering.turn_rate(speed, course_unit, nu, flow, flow_x, flow_y)


def _solve(spec: RunSpec, information_matrix: FloatArray, vector: ComplexArray,
           previous: ComplexArray) -> tuple[ComplexArray, IntArray, IntArray]:
    """Solve every agent's filter, ``ahat_k = I_k^{-1} i_k``, projecting an indefinite ``I_k``.

    A PI agent's ``I_k`` sums ``N tau_k``, a tracked average that is not yet exact;
    on a slowly mixing graph (48 agents on the ring: 738 failed factorisations on
    fig2 seed 7) its error can leave ``I_k`` indefinite. Where the factorisation
    fails, the solve uses ``I_k`` projected onto ``I_k >= I_0``
    (:func:`agent.information.floor_eigenvalues`), which is nearer every true
    information matrix; the agent's ``I_k`` itself is kept as it is, since
    clipping it step after step would ratchet its negative errors up and keep the
    positive ones (measured: the estimate gap of that run went from 0.28 to 5.9).
    A run whose factorisations never fail is unchanged bit for bit. An agent whose
    projected ``I_k`` still fails keeps its last estimate.

    Returns
    -------
    estimate : complex array (A, l)
    projected, failures : int arrays (A,)
        1 where ``I_k`` was projected, and where even that did not solve.
    """
    estimate, ok = information.solve_each(information_matrix, vector)
    projected = ~ok
    if projected.any():
        estimate[projected], ok[projected] = information.solve_each(
            information.floor_eigenvalues(information_matrix[projected],
                                          spec.prior_information), vector[projected])
    estimate = np.where(ok[:, None], estimate, previous)
    return estimate, projected.astype(np.int64), (~ok).astype(np.int64)


def keep_where(active: BoolArray, new: Any, old: Any) -> Any:
    """``new`` for the agents in ``active``, ``old`` for the others, field by field.

    For the engine's agents that sat a step out (their fix was lost): every
    array with a leading agent axis is merged, nested states too.
    """
    if dataclasses.is_dataclass(new):
        # (a state: a dataclass instance, not a class)
        return replace(cast("DataclassInstance", new),
                       **{f.name: keep_where(active, getattr(new, f.name), getattr(old, f.name))
                          for f in dataclasses.fields(new)})
    if isinstance(new, np.ndarray) and new.ndim >= 1 and new.shape[0] == active.shape[0]:
        return np.where(active.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)
    return new
