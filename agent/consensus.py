"""PI dynamic average consensus (SPEC section 7).

Each agent ``k`` tracks the network average of its input ``tau0_k`` with the
proportional-integral estimator of Freeman, Yang and Lynch (2006), the note's
eq. 9, over its in-neighbours ``N_k``::

    dtau_k/dt = xi (tau0_k - tau_k) - K_P sum_{j in N_k} (tau_k - tau_j)
                                    + K_I sum_{j in N_k} (eta_k - eta_j)
    deta_k/dt = -K_I sum_{j in N_k} (tau_k - tau_j)

On a balanced graph ``d mean(tau)/dt = xi (mean(tau0) - mean(tau))`` exactly.
One call of :func:`pi_round` is one explicit Euler sub-step of length ``h``,
i.e. one round of messages; ``p`` rounds make one world step ``dt = p h``.

Every channel obeys the same dynamics, so all ``d`` channels are advanced by
the same vectorised arithmetic. The neighbour terms are written as
``sum_j (z_k - z_j) = deg_k z_k - sum_j z_j`` so that an agent needs only the
sum of what it received, added in slot order (:func:`sum_in_slot_order`);
the engine and a process then round identically.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.errors import ConfigError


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


def sum_in_slot_order(values: np.ndarray) -> np.ndarray:
    """Sum over the in-neighbour axis ``-2`` of ``(..., D, c)``, strictly in slot order.

    ``((v_0 + v_1) + v_2) + ...``: the order an agent adds messages as they
    are stored, whatever the batch shape.
    """
    total = values[..., 0, :].copy()
    for slot in range(1, values.shape[-2]):
        total += values[..., slot, :]
    return total


def pi_round(
    tau: np.ndarray,
    eta: np.ndarray,
    tau0: np.ndarray,
    neighbour_tau_sum: np.ndarray,
    neighbour_eta_sum: np.ndarray,
    in_degree: np.ndarray,
    gains: PIGains,
) -> tuple[np.ndarray, np.ndarray]:
    """One Euler round of the PI consensus.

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


# -- loss-robust variant: ratio consensus with running sums ----------------------------
#
# Hadjicostis, Dominguez-Garcia and Charalambous, "Robust distributed average
# consensus via exchange of running sums", IEEE Trans. Automatic Control 61(6),
# 2016. Each agent keeps a value mass y_k and a weight mass z_k and, every round,
# keeps 1 / (D_k + 1) of both and gives the same share to each of its D_k
# out-neighbours. What it gives is not sent as such but added to running sums
# sigma_k, omega_k (the total ever given to each out-neighbour), and those sums are
# sent. A receiver adds the difference to the last sums it received from that
# neighbour; a lost message's mass arrives with the next one that gets through, so
# sum_k y_k (plus what is in flight) is conserved and y_k / z_k tends to the exact
# average on any strongly connected digraph. A time-varying input enters as its
# change: y_k += tau0_k(t) - tau0_k(t - dt).


def ratio_give(
    y: np.ndarray, z: np.ndarray, sent: np.ndarray, sent_weight: np.ndarray,
    out_degree: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """New running sums ``sigma += y / (D + 1)``, ``omega += z / (D + 1)`` (to send)."""
    share = 1.0 / (np.asarray(out_degree, dtype=float) + 1.0)
    return sent + share[..., None] * y, sent_weight + share * z


def ratio_take(
    y: np.ndarray, z: np.ndarray, out_degree: np.ndarray,
    incoming: np.ndarray, incoming_weight: np.ndarray,
    received: np.ndarray, received_weight: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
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
