"""Dismissal of escaped, too fast and non-finite particles."""

import jax.numpy as jnp
import numpy as np

from jaxflip.config import Config
from jaxflip.dismiss import dismiss


def test_dismiss_rules():
    config = Config(dim=2, shape=(8, 8), dx=0.125, dt=0.01, kill_speed=10.0)
    x = jnp.asarray([[0.5, 0.5], [1.5, 0.5], [0.5, 0.5], [np.nan, 0.5], [0.5, 0.5]])
    v = jnp.asarray([[1.0, 1.0], [0.0, 0.0], [8.0, 8.0], [0.0, 0.0], [0.0, 0.0]])
    alive = jnp.asarray([True, True, True, True, False])
    np.testing.assert_array_equal(dismiss(x, v, alive, config), [True, False, False, False, False])
