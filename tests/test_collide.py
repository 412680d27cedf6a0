"""Wall collisions and their velocity response."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxflip import collide
from jaxflip.config import Config


def test_reflect_reverses_and_damps_only_the_inward_normal_part():
    v = jnp.asarray([[1.0, -2.0], [1.0, 2.0]])
    normal = jnp.asarray([[0.0, 1.0], [0.0, 1.0]])
    out = collide.collision_response(v, normal, jnp.asarray([True, True]), 0.7, 0.25, "reflect")
    np.testing.assert_allclose(out, [[0.75, 1.4], [0.75, 2.0]])


def test_thesis_rule_reverses_everything_then_removes_inward_motion():
    v = jnp.asarray([[1.0, -2.0], [1.0, 2.0]])
    normal = jnp.asarray([[0.0, 1.0], [0.0, 1.0]])
    out = collide.collision_response(v, normal, jnp.asarray([True, True]), 0.7, 0.0, "thesis")
    # v = -0.7 v; a remaining downward (inward) y-component is removed.
    np.testing.assert_allclose(out, [[-0.7, 1.4], [-0.7, 0.0]])


def test_particles_not_in_contact_keep_their_velocity():
    v = jnp.asarray([[1.0, -2.0]])
    out = collide.collision_response(
        v, jnp.asarray([[0.0, 1.0]]), jnp.asarray([False]), 0.7, 0.5, "reflect"
    )
    np.testing.assert_allclose(out, v)


@pytest.mark.parametrize("dim", [2, 3])
def test_walls_put_escaped_particles_back_inside(dim, rng):
    config = Config(dim=dim, shape=(8,) * dim, dx=0.125, dt=0.01)
    x = rng.uniform(-0.5, 1.5, size=(300, dim))
    v = rng.normal(size=(300, dim))
    x_new, v_new = collide.collide_walls(
        jnp.asarray(x), jnp.asarray(v), jnp.ones(300, bool), 0.7, 0.0, config
    )
    margin = config.wall_margin * config.dx
    assert np.all(np.asarray(x_new) >= margin - 1e-15)
    assert np.all(np.asarray(x_new) <= 1.0 - margin + 1e-15)
    outside = np.any((x < margin) | (x > 1 - margin), axis=1)
    np.testing.assert_array_equal(np.asarray(x_new)[~outside], x[~outside])
    # After the response nobody moves further out through the (single) wall they hit.
    below = x < margin
    above = x > 1 - margin
    single = below.sum(1) + above.sum(1) == 1
    vb = np.asarray(v_new)[single]
    assert np.all(vb[below[single]] >= 0) and np.all(vb[above[single]] <= 0)


def test_wall_damping_has_a_gradient():
    config = Config(dim=2, shape=(8, 8), dx=0.125, dt=0.01)
    x = jnp.asarray([[0.5, -0.01]])
    v = jnp.asarray([[0.3, -1.0]])

    def speed_up(damping):
        return collide.collide_walls(x, v, jnp.asarray([True]), damping, 0.0, config)[1][0, 1]

    assert float(jax.grad(speed_up)(0.7)) == pytest.approx(1.0)
