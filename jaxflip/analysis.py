"""Measurements on simulation output: oscillation frequency fits and liquid volume.

Used by the experiments and the tests; numpy only, on host arrays.
"""

from __future__ import annotations

import numpy as np


def fit_damped_oscillation(
    t, y, omega_range=(0.5, 50.0), n_omega=4000, n_gamma=81, gamma_max=3.0
) -> tuple[float, float]:
    """Least-squares fit of y(t) ~ c + exp(-gamma t) (a cos(omega t) + b sin(omega t)).

    A grid search over (omega, gamma) with the linear coefficients solved exactly, refined
    once around the best omega. Returns (omega [rad/s], gamma [1/s]).
    """
    t = np.asarray(t, np.float64)
    y = np.asarray(y, np.float64) - np.mean(y)

    def residual(omega, gamma):
        decay = np.exp(-gamma * t)
        basis = np.stack(
            [decay * np.cos(omega * t), decay * np.sin(omega * t), np.ones_like(t)], axis=1
        )
        coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
        return float(np.sum((basis @ coef - y) ** 2))

    gammas = np.linspace(0.0, gamma_max, n_gamma)
    best = (np.inf, None, None)
    for omega in np.linspace(*omega_range, n_omega):
        for gamma in gammas[:: max(1, n_gamma // 20)]:
            r = residual(omega, gamma)
            if r < best[0]:
                best = (r, omega, gamma)
    step = (omega_range[1] - omega_range[0]) / n_omega
    for omega in np.linspace(best[1] - 2 * step, best[1] + 2 * step, 81):
        for gamma in gammas:
            r = residual(omega, gamma)
            if r < best[0]:
                best = (r, omega, gamma)
    return float(best[1]), float(best[2])


def occupied_cells(x, alive, config) -> int:
    """Number of grid cells holding at least one live particle."""
    x = np.asarray(x, np.float64)[np.asarray(alive, bool)]
    ijk = np.floor((x - np.asarray(config.origin)) / config.dx).astype(np.int64)
    ijk = np.clip(ijk, 0, np.asarray(config.shape) - 1)
    return int(len(np.unique(np.ravel_multi_index(ijk.T, config.shape)))) if len(x) else 0
