"""The true state of the vehicles: physics and GPS, one step at a time.

Used as it is by the in-process engine and by the world process, so both
produce the same trajectories and the same noisy fixes for a seed.
"""

from __future__ import annotations

import numpy as np

from simworld.dynamics import initial_conditions, measure_positions, step_vehicles
from simworld.scenario import Scenario


class Truth:
    """Positions ``r`` and headings ``theta`` of all vehicles, and their GPS.

    Random draws, in this fixed order: the initial conditions from the
    ``initial`` stream once; then, at every step, the position noise of all
    agents from the ``noise`` stream.
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.step = 0
        self.dt = scenario.config.dt
        self.sigma = float(scenario.config["world"]["sigma"])
        spread = float(scenario.config["world"]["start_spread"])
        self.position, self.heading = initial_conditions(
            scenario.config.agents, scenario.rng("initial"), scenario.domain_centre, spread
        )
        self._noise = scenario.rng("noise")

    @property
    def time(self) -> float:
        return self.step * self.dt

    def fixes(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured positions ``r + g`` (``g ~ CN(0, 2 sigma^2)``) and headings of this step."""
        return measure_positions(self.position, self.sigma, self._noise), self.heading.copy()

    def advance(self, commands: np.ndarray) -> None:
        """Integrate one step with each agent's turn rate held constant (zero-order hold)."""
        commands = np.asarray(commands, dtype=float)
        self.position, self.heading = step_vehicles(
            self.position, self.heading, commands, self.dt, self.scenario.flow
        )
        self.step += 1

    def velocity(self) -> np.ndarray:
        """Inertial velocities ``e^{i theta} + f(r)``."""
        return np.exp(1j * self.heading) + self.scenario.flow.velocity(self.position)
