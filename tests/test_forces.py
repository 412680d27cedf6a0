"""Colour-group accelerations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxflip import forces
from jaxflip.state import FOAM_COLOUR, WATER_COLOUR, make_params


@pytest.mark.parametrize("dim", [2, 3])
def test_sharp_groups_give_each_colour_its_own_acceleration(dim):
    accel = np.arange(2 * dim, dtype=float).reshape(2, dim)
    params = make_params(dim, group_accel=accel, group_sharpness=200.0)
    colour = jnp.asarray([WATER_COLOUR, FOAM_COLOUR, WATER_COLOUR])
    a = forces.accelerations(colour, params)
    gravity = np.asarray(params.gravity)
    np.testing.assert_allclose(a, gravity + accel[[0, 1, 0]], atol=1e-9)
    assert gravity[1] == pytest.approx(-9.81) and np.count_nonzero(gravity) == 1


def test_group_weights_sum_to_one_and_soften_with_low_sharpness():
    colour = jnp.asarray([[0.65, 0.65, 1.0]])  # half-way between water and foam
    soft = forces.group_weights(colour, make_params(2, group_sharpness=0.0))
    np.testing.assert_allclose(soft, [[0.5, 0.5]])
    for sharpness in (1.0, 10.0, 100.0):
        w = forces.group_weights(colour, make_params(2, group_sharpness=sharpness))
        np.testing.assert_allclose(np.sum(w), 1.0)


def test_gradients_reach_group_accel_and_colour():
    params = make_params(2, group_sharpness=5.0)
    colour = jnp.asarray([[0.6, 0.6, 1.0]])

    def loss(accel, c):
        return jnp.sum(forces.accelerations(c, params.replace(group_accel=accel))[:, 0])

    accel = jnp.asarray([[1.0, 0.0], [3.0, 0.0]])
    g_accel, g_colour = jax.grad(loss, argnums=(0, 1))(accel, colour)
    assert np.all(np.asarray(g_accel[:, 0]) > 0)
    assert np.all(np.isfinite(g_colour)) and np.any(np.asarray(g_colour) != 0)


def test_dead_particles_are_not_accelerated():
    params = make_params(2)
    v = jnp.zeros((2, 2))
    out = forces.apply_forces(
        v, jnp.asarray([WATER_COLOUR] * 2), jnp.asarray([True, False]), params, 0.1
    )
    np.testing.assert_allclose(out, [[0.0, -0.981], [0.0, 0.0]])
