"""Shared test set-up: float64 everywhere (gradient checks need it), shared compiled steps."""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(scope="session")
def rng():
    return np.random.default_rng(0)


def kinetic_energy(state) -> float:
    """Mean kinetic energy per unit mass of the live particles [m^2/s^2]."""
    v = np.asarray(state.v)[np.asarray(state.alive)]
    return float(0.5 * np.mean(np.sum(v**2, axis=1)))
