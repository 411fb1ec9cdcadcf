"""Ground-truth metrics of a run (SPEC section 10).

- ``coef_rmse_k = sqrt(mean_j |ahat_kj - a_j|^2)`` (only where the truth is in the span)
- ``flow_rmse_k``: RMS of ``|fhat_k - f|`` over a uniform grid of the domain
- ``center_spread = max_k |c_k - mean(c)|`` from true positions and courses
- ``radius_error = max_k | |r_k - mean(c)| - 1/|omega0| |``
- ``consensus_disagreement = max_k |N tau_k - sum_j tau0_j| / |sum_j tau0_j|``
- ``estimate_gap = max_k RMS(ahat_k - ahat_c) / RMS(ahat_c - a)``

and the centralized counterparts of the estimation metrics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.basis import CosineBasis
from agent.steering import circle_centre, course
from simworld.flowfields import Flowfield

#: Every metric recorded over time, in the order they are written.
SERIES = (
    "coef_rmse",
    "coef_rmse_centralized",
    "flow_rmse",
    "flow_rmse_centralized",
    "center_spread",
    "radius_error",
    "consensus_disagreement",
    "estimate_gap",
)


def rms(values: np.ndarray, axis: int = -1) -> np.ndarray:
    """Root mean square of ``|values|`` along ``axis``."""
    return np.sqrt(np.mean(np.abs(values) ** 2, axis=axis))


@dataclass(frozen=True)
class FlowGrid:
    """A uniform grid over the domain with the basis and the true flow on it."""

    points: np.ndarray
    psi: np.ndarray
    truth: np.ndarray
    shape: tuple[int, int]

    @classmethod
    def build(cls, basis: CosineBasis, flow: Flowfield, samples: int) -> FlowGrid:
        x = np.linspace(0.0, basis.width, samples)
        y = np.linspace(0.0, basis.height, samples)
        points = (x[None, :] + 1j * y[:, None]).reshape(-1)
        return cls(points, basis.evaluate(points), flow.velocity(points), (samples, samples))

    def estimate(self, coefficients: np.ndarray) -> np.ndarray:
        """``fhat`` on the grid for coefficient sets ``(..., l)`` -> ``(..., points)``."""
        return coefficients @ self.psi.T

    def flow_rmse(self, coefficients: np.ndarray) -> np.ndarray:
        return rms(self.estimate(coefficients) - self.truth)

    def percent_error(self, coefficients: np.ndarray) -> np.ndarray:
        """``100 |fhat - f| / |f|`` on the grid, shaped ``(y, x)``; NaN where ``f = 0``."""
        truth_speed = np.abs(self.truth)
        error = np.abs(self.estimate(coefficients) - self.truth)
        with np.errstate(divide="ignore", invalid="ignore"):
            percent = np.where(truth_speed > 0, 100.0 * error / truth_speed, np.nan)
        return percent.reshape(self.shape)


def formation_metrics(
    position: np.ndarray, heading: np.ndarray, flow: Flowfield, omega0: float
) -> tuple[float, float]:
    """``(center_spread, radius_error)`` from the true state."""
    speed, course_unit = course(heading, flow.velocity(position))
    centres = circle_centre(position, course_unit, omega0)
    mean_centre = centres.mean()
    spread = float(np.max(np.abs(centres - mean_centre)))
    radius = float(np.max(np.abs(np.abs(position - mean_centre) - 1.0 / abs(omega0))))
    return spread, radius


def consensus_disagreement(tau: np.ndarray, tau0: np.ndarray, agents: int) -> float:
    """``max_k |N tau_k - sum_j tau0_j| / |sum_j tau0_j|`` (vector 2-norms); 0 with no input."""
    total = tau0.sum(axis=0)
    scale = np.linalg.norm(total)
    if scale == 0.0:
        return 0.0
    return float(np.max(np.linalg.norm(agents * tau - total, axis=1)) / scale)


def estimation_metrics(
    estimates: np.ndarray,
    centralized: np.ndarray,
    truth: np.ndarray | None,
    grid: FlowGrid,
) -> dict[str, np.ndarray | float | None]:
    """Coefficient and flow errors of every agent and of the centralized filter."""
    flow_rmse = grid.flow_rmse(np.concatenate([estimates, centralized[None]], axis=0))
    result: dict[str, np.ndarray | float | None] = {
        "flow_rmse": flow_rmse[:-1],
        "flow_rmse_centralized": float(flow_rmse[-1]),
        "coef_rmse": None,
        "coef_rmse_centralized": None,
        "estimate_gap": None,
    }
    if truth is not None:
        centralized_error = float(rms(centralized - truth))
        result["coef_rmse"] = rms(estimates - truth)
        result["coef_rmse_centralized"] = centralized_error
        gap = rms(estimates - centralized)
        result["estimate_gap"] = (
            float(np.max(gap) / centralized_error) if centralized_error else 0.0
        )
    return result
