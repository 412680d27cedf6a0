"""Frequency fitting and volume measures."""

import numpy as np

from jaxflip import analysis


def test_fit_recovers_a_damped_oscillation():
    t = np.linspace(0, 4, 400)
    y = 0.3 + 0.02 * np.exp(-0.4 * t) * np.cos(5.3 * t + 0.7)
    omega, gamma = analysis.fit_damped_oscillation(t, y, omega_range=(2, 10))
    assert abs(omega - 5.3) < 0.01 and abs(gamma - 0.4) < 0.05
