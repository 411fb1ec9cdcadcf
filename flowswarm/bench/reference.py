"""A straightforward per-agent numpy implementation of the method.

Written as one would first write it from the note: loops over agents and
their neighbours, the information matrices as full ``l x l`` arrays in the
consensus, ``numpy.linalg.solve`` for the estimate. It shares nothing with
:mod:`agent.step` but the basis, so it is both the baseline of
``flowswarm bench engine`` and an independent check of the engine (same
measurements, same answers up to rounding). Only the default choices are
supported: the Laplacian formation law and the ``exact`` measurement.
"""

from __future__ import annotations

import numpy as np
from simworld.scenario import Scenario

from agent.errors import ConfigError
from simworld.truth import Truth


def run_reference(scenario: Scenario, steps: int | None = None) -> dict[str, np.ndarray]:
    """Run ``steps`` world steps (default: the whole run); return estimates and commands."""
    params = scenario.params
    if params.law != "laplacian" or params.measurement != "exact":
        raise ConfigError("the reference implementation supports law=laplacian, exact only")
    basis, gains = params.basis, params.gains
    n, size = params.agents, basis.size
    steps = scenario.config.steps if steps is None else steps
    neighbours = scenario.graph.in_neighbours
    variance = 2.0 * params.sigma**2 / params.dt**2
    truth = Truth(scenario)

    info = [params.eps * np.eye(size) for _ in range(n)]
    info_vec = [np.zeros(size, complex) for _ in range(n)]
    estimate = [np.zeros(size, complex) for _ in range(n)]
    tau_c = [np.zeros((size, size)) for _ in range(n)]
    tau_y = [np.zeros(size, complex) for _ in range(n)]
    eta_c = [np.zeros((size, size)) for _ in range(n)]
    eta_y = [np.zeros(size, complex) for _ in range(n)]
    previous = None
    history_estimates, history_commands = [], []
    for step in range(steps + 1):
        position, heading = truth.fixes()
        input_c, input_y, centres = [], [], []
        for k in range(n):
            if previous is None:
                input_c.append(np.zeros((size, size)))
                input_y.append(np.zeros(size, complex))
            else:
                r0, th0 = previous[0][k], previous[1][k]
                turn = (heading[k] - th0 + np.pi) % (2 * np.pi) - np.pi
                if abs(turn) > 1e-12:
                    self_motion = (np.exp(1j * heading[k]) - np.exp(1j * th0)) / (
                        1j * turn / params.dt
                    )
                else:
                    self_motion = params.dt * np.exp(1j * th0)
                ftilde = (position[k] - r0 - self_motion) / params.dt
                psi = basis.evaluate(0.5 * (r0 + position[k]))
                input_c.append(np.outer(psi, psi) / variance)
                input_y.append(psi * ftilde / variance)
            fhat = _clipped(basis, estimate[k], position[k], params.clip)[0]
            v = np.exp(1j * heading[k]) + fhat
            centres.append(position[k] + 1j / params.omega0 * v / abs(v))
        if previous is None:
            tau_c = [c.copy() for c in input_c]
            tau_y = [y.copy() for y in input_y]
        for _ in range(params.rounds):
            new_c, new_y, new_ec, new_ey = [], [], [], []
            for k in range(n):
                lap_c = sum(tau_c[k] - tau_c[j] for j in neighbours[k])
                lap_y = sum(tau_y[k] - tau_y[j] for j in neighbours[k])
                lap_ec = sum(eta_c[k] - eta_c[j] for j in neighbours[k])
                lap_ey = sum(eta_y[k] - eta_y[j] for j in neighbours[k])
                new_c.append(tau_c[k] + gains.h * (
                    gains.xi * (input_c[k] - tau_c[k]) - gains.k_p * lap_c + gains.k_i * lap_ec
                ))
                new_y.append(tau_y[k] + gains.h * (
                    gains.xi * (input_y[k] - tau_y[k]) - gains.k_p * lap_y + gains.k_i * lap_ey
                ))
                new_ec.append(eta_c[k] - gains.h * gains.k_i * lap_c)
                new_ey.append(eta_y[k] - gains.h * gains.k_i * lap_y)
            tau_c, tau_y, eta_c, eta_y = new_c, new_y, new_ec, new_ey
        commands = np.zeros(n)
        for k in range(n):
            info[k] = info[k] + n * tau_c[k]
            info_vec[k] = info_vec[k] + n * tau_y[k]
            # early consensus values need not be positive semi-definite, so I_k can
            # be indefinite for a few steps; like the engine, keep the last estimate
            if np.all(np.linalg.eigvalsh(info[k]) > 0):
                estimate[k] = np.linalg.solve(info[k], info_vec[k])
            fhat, fx, fy = _clipped(basis, estimate[k], position[k], params.clip)
            v = np.exp(1j * heading[k]) + fhat
            s, e = abs(v), v / abs(v)
            offset = sum(centres[k] - centres[j] for j in neighbours[k])
            nu = params.omega0 * (s + params.formation_gain * (np.conj(offset) * e).real)
            fdot = fx * (s * e).real + fy * (s * e).imag
            commands[k] = (s * nu - (np.conj(1j * e) * fdot).real) / (s - (np.conj(e) * fhat).real)
        history_estimates.append(np.array(estimate))
        history_commands.append(commands)
        previous = (position, heading)
        if step < steps:
            truth.advance(commands)
    return {"estimates": np.array(history_estimates), "commands": np.array(history_commands)}


def _clipped(basis, estimate, position, limit):
    psi, dx, dy = basis.evaluate_with_gradient(position)
    fhat, fx, fy = psi @ estimate, dx @ estimate, dy @ estimate
    if abs(fhat) > limit:
        scale = limit / abs(fhat)
        fhat, fx, fy = fhat * scale, fx * scale, fy * scale
    return fhat, fx, fy
