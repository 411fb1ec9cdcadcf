"""The true state of the vehicles: the flow, the physics and the sensors, one step at a time.

Used as it is by the in-process engine and by the world process, so both
produce the same trajectories and the same noisy fixes for a seed.
"""

from __future__ import annotations

import numpy as np

from agent.spec import RunSpec
from agent.steering import circle_centre, course
from agent.step import Fix
from simworld.changing import CHANGE_KEYS, with_changes
from simworld.dynamics import initial_conditions, measure_positions, step_vehicles
from simworld.flowfields import Flowfield
from simworld.flowfields import build_flow as build_flow_from_section

#: The run seed is split into independent streams, in this order (a stream added at the
#: end leaves the others' numbers as they were).
STREAMS = ("flow", "initial", "noise", "flow_noise")


def stream_rng(seed: int, stream: str) -> np.random.Generator:
    """A fresh generator for one of :data:`STREAMS` of a run seed, the same on every process."""
    children = np.random.SeedSequence(seed).spawn(len(STREAMS))
    return np.random.default_rng(children[STREAMS.index(stream)])


def build_flow(spec: RunSpec) -> Flowfield:
    """The run's true flow from its ``[flow]`` section, checked (``|f| < 1`` everywhere).

    Raises
    ------
    ConfigError, FlowTooStrongError
        Both ``ValueError``: an unknown kind or key, or a flow the vehicles
        cannot fly in.
    """
    domain = spec.domain
    width, height = float(domain.width), float(domain.height)
    section = dict(spec.flow)
    steady = {key: value for key, value in section.items() if key not in CHANGE_KEYS}
    flow = build_flow_from_section(steady, spec.basis, width, height,
                                   stream_rng(spec.seed, "flow"))
    return with_changes(flow, section, spec.steps * spec.dt, width, height)


class Truth:
    """Positions ``r`` and headings ``theta`` of all vehicles, and their sensors.

    Random draws, in this fixed order: the initial conditions from the
    ``initial`` stream once; then, at every step, the position noise of all
    agents from the ``noise`` stream (and, with the direct flow sensor, its
    noise from the ``flow_noise`` stream).
    """

    def __init__(self, spec: RunSpec, flow: Flowfield) -> None:
        self.spec, self.flow = spec, flow
        self.step = 0
        self.dt = spec.dt
        self.sigma = spec.sigma
        world = spec.world
        domain = spec.domain
        self.position, self.heading = initial_conditions(
            spec.agents, stream_rng(spec.seed, "initial"), spec.domain_centre,
            float(world.start_spread), shape=world.start,
            bounds=(float(domain.width), float(domain.height)),
        )
        self._noise = stream_rng(spec.seed, "noise")
        self._flow_noise = stream_rng(spec.seed, "flow_noise")
        self._direct = spec.estimator.measurement == "direct"
        self._previous: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def time(self) -> float:
        return self.step * self.dt

    @property
    def now(self) -> Flowfield:
        """The true flow at this step's time."""
        return self.flow.at(self.time)

    def fixes(self) -> Fix:
        """This step's measured positions ``r + g`` (``g ~ CN(0, 2 sigma_k^2)``) and headings,
        with the previous step's fixes, and the direct flow sensor's readings if asked for."""
        position = measure_positions(self.position, self.sigma, self._noise)
        heading = self.heading.copy()
        flow = None
        if self._direct:
            flow = measure_positions(self.now.velocity(self.position), self.spec.flow_sigma,
                                     self._flow_noise)
        previous = self._previous
        self._previous = (position, heading)
        return Fix(position, heading,
                   None if previous is None else previous[0],
                   None if previous is None else previous[1], flow)

    def advance(self, commands: np.ndarray) -> None:
        """Integrate one step with each agent's turn rate held constant (zero-order hold)."""
        commands = np.asarray(commands, dtype=float)
        self.position, self.heading = step_vehicles(
            self.position, self.heading, commands, self.dt, self.flow, self.time
        )
        self.step += 1

    def velocity(self) -> np.ndarray:
        """Inertial velocities ``e^{i theta} + f(r)``."""
        return np.exp(1j * self.heading) + self.now.velocity(self.position)

    def centres(self) -> np.ndarray:
        """True circle centres ``c_k = r_k + (i / omega0) e^{i gamma_k}``."""
        _, course_unit = course(self.heading, self.now.velocity(self.position))
        return circle_centre(self.position, course_unit, self.spec.omega0)
