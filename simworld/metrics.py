"""Ground-truth metrics of a run (``docs/metrics.md`` explains each in a line).

- ``coef_rmse_k = sqrt(mean_j |ahat_kj - a_j|^2)`` (only where the truth is in the span)
- ``coef_rmse_observable_k``: the same in the subspace the swarm observes (eigenvectors
  of the centralized information matrix whose eigenvalue exceeds the prior's
  :data:`OBSERVABLE_FACTOR` times)
- ``flow_rmse_path_k``: RMS of ``|fhat_k(r) - f(r)|`` at the positions the swarm
  occupied over the last orbit: the headline flow figure
- ``flow_rmse_k``: RMS of ``|fhat_k - f|`` over a uniform grid of the whole domain;
  beside it ``flow_rmse_zero``, the RMS of ``|f|`` (the error of estimating "no flow")
- ``flow_estimate_max``: the largest ``|fhat|`` of any agent on the grid
- ``center_spread = max_k |c_k - mean(c)|`` from true positions and courses
- ``radius_error = max_k | |r_k - mean(c)| - 1/|omega0| |``
- ``consensus_disagreement = max_k |N tau_k - sum_j tau0_j| / |sum_j tau0_j|``
- ``estimate_gap = max_k RMS(ahat_k - ahat_c) / RMS(ahat_c - a)``
- ``estimate_disagreement = max_k RMS(ahat_k - mean_j ahat_j) / RMS(ahat_c - a)``: whether
  the agents agree with each other, whatever the centralized filter saw

Where the truth is not in the span (no ``a``), both divide by ``RMS(ahat_c)`` instead.

and the centralized counterparts of the estimation metrics.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from agent.basis import CosineBasis
from agent.steering import circle_centre, course
from simworld.flowfields import Flowfield

#: Every metric recorded over time, in the order they are written.
SERIES = (
    "coef_rmse",
    "coef_rmse_centralized",
    "coef_rmse_observable",
    "coef_rmse_observable_centralized",
    "flow_rmse_path",
    "flow_rmse_path_centralized",
    "flow_rmse",
    "flow_rmse_centralized",
    "flow_rmse_zero",
    "flow_estimate_max",
    "center_spread",
    "radius_error",
    "consensus_disagreement",
    "estimate_gap",
    "estimate_disagreement",
)
#: Figures of ``final`` that are not series: computed once, from the whole run.
FINAL_ONLY = ("center_drift",)
#: Metrics that need the true coefficients (a flow in the span of the basis).
COEFFICIENT_SERIES = ("coef_rmse", "coef_rmse_centralized", "coef_rmse_observable",
                      "coef_rmse_observable_centralized")
#: A direction of coefficient space counts as observed where the centralized information
#: exceeds the prior's this many times (its posterior sd is below 1/sqrt(10) of the prior's).
OBSERVABLE_FACTOR = 10.0


def combine(coefficients: np.ndarray, basis_rows: np.ndarray) -> np.ndarray:
    """``coefficients @ basis_rows.T`` for complex coefficients and a real basis, as two
    real products (numpy has no fast complex-by-real matrix product)."""
    transposed = basis_rows.T
    return coefficients.real @ transposed + 1j * (coefficients.imag @ transposed)


def rms(values: np.ndarray, axis: int = -1) -> np.ndarray:
    """Root mean square of ``|values|`` along ``axis``."""
    if np.iscomplexobj(values):  # |z|^2 without the square root and square of abs
        return np.sqrt(np.mean(values.real ** 2 + values.imag ** 2, axis=axis))
    return np.sqrt(np.mean(values ** 2, axis=axis))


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
        return combine(coefficients, self.psi)

    def flow_rmse(self, coefficients: np.ndarray) -> np.ndarray:
        return rms(self.estimate(coefficients) - self.truth)

    @cached_property
    def zero_rmse(self) -> float:
        """RMS of ``|f|`` on the grid: the error of the estimate "no flow"."""
        return float(rms(self.truth))

    def percent_error(self, coefficients: np.ndarray) -> np.ndarray:
        """``100 |fhat - f| / |f|`` on the grid, shaped ``(y, x)``; NaN where ``f = 0``."""
        truth_speed = np.abs(self.truth)
        error = np.abs(self.estimate(coefficients) - self.truth)
        with np.errstate(divide="ignore", invalid="ignore"):
            percent = np.where(truth_speed > 0, 100.0 * error / truth_speed, np.nan)
        return percent.reshape(self.shape)


def true_centres(position: np.ndarray, heading: np.ndarray, flow: Flowfield,
                 omega0: float) -> np.ndarray:
    """The agents' true circle centres ``c_k = r_k + (i / omega0) e^{i gamma_k}`` (3.1)."""
    _, course_unit = course(heading, flow.velocity(position))
    return circle_centre(position, course_unit, omega0)


def center_drift(t: np.ndarray, centres: np.ndarray, omega0: float) -> float | None:
    """How far the mean of the true centres moved from ``t = T/3`` to the end, in radii
    ``1 / |omega0|`` (``docs/metrics.md``); None with fewer than two rows."""
    if len(t) < 2:
        return None
    first = int(np.searchsorted(t, t[-1] / 3.0))
    means = centres.mean(axis=1)
    return float(abs(means[-1] - means[min(first, len(t) - 1)]) * abs(omega0))


def formation_metrics(
    position: np.ndarray, heading: np.ndarray, flow: Flowfield, omega0: float
) -> tuple[float, float]:
    """``(center_spread, radius_error)`` from the true state."""
    centres = true_centres(position, heading, flow, omega0)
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


def observable_directions(information: np.ndarray, prior_information: float) -> np.ndarray:
    """Orthonormal directions ``(l, m)`` of coefficient space the swarm has observed.

    The eigenvectors of the (real, symmetric) centralized information matrix
    whose eigenvalue exceeds :data:`OBSERVABLE_FACTOR` times the prior's.
    """
    values, vectors = np.linalg.eigh(information)
    return vectors[:, values > OBSERVABLE_FACTOR * prior_information]


def path_flow_error(psi_path: np.ndarray, true_path: np.ndarray,
                    coefficients: np.ndarray) -> np.ndarray:
    """RMS of ``|fhat(r) - f(r)|`` over path points, for coefficient sets ``(..., l)``."""
    if psi_path.shape[0] == 0:
        return np.full(coefficients.shape[:-1], np.nan)
    return rms(combine(coefficients, psi_path) - true_path)


def estimation_metrics(
    estimates: np.ndarray,
    centralized: np.ndarray,
    truth: np.ndarray | None,
    grid: FlowGrid,
    path: tuple[np.ndarray, np.ndarray] | None = None,
    observable: np.ndarray | None = None,
) -> dict[str, np.ndarray | float | None]:
    """Coefficient and flow errors of every agent and of the centralized filter.

    Parameters
    ----------
    estimates, centralized : complex arrays (A, l), (l,)
    truth : complex array (l,) or None
        The true coefficients (``None`` when the flow is not in the span).
    grid : FlowGrid
    path : (psi, f) at the recent path points, arrays (P, l) and (P,), optional
    observable : float array (l, m), optional
        From :func:`observable_directions`.
    """
    both = np.concatenate([estimates, centralized[None]], axis=0)
    on_grid = grid.estimate(both)
    flow_rmse = rms(on_grid - grid.truth)
    result: dict[str, np.ndarray | float | None] = {
        "flow_rmse": flow_rmse[:-1],
        "flow_rmse_centralized": float(flow_rmse[-1]),
        "flow_rmse_zero": grid.zero_rmse,
        "flow_estimate_max": float(np.max(np.abs(on_grid[:-1]))),
        "flow_rmse_path": None,
        "flow_rmse_path_centralized": None,
        **{name: None for name in COEFFICIENT_SERIES},
    }
    if path is not None:
        on_path = path_flow_error(path[0], path[1], both)
        result["flow_rmse_path"] = on_path[:-1]
        result["flow_rmse_path_centralized"] = float(on_path[-1])
    # the scale of the two agreement figures: the centralized error, or without a truth
    # in the span the size of the centralized estimate
    scale = float(rms(centralized - truth)) if truth is not None else float(rms(centralized))
    for name, reference in (("estimate_gap", centralized),
                            ("estimate_disagreement", estimates.mean(axis=0))):
        spread = float(np.max(rms(estimates - reference)))
        result[name] = spread / scale if scale else 0.0
    if truth is not None:
        result["coef_rmse"] = rms(estimates - truth)
        result["coef_rmse_centralized"] = scale
        if observable is not None and observable.shape[1]:
            projected = (both - truth) @ observable
            errors = rms(projected)
            result["coef_rmse_observable"] = errors[:-1]
            result["coef_rmse_observable_centralized"] = float(errors[-1])
    return result
