"""Wall collisions and their velocity response."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxflip import collide, colliders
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


def _collider_config(dim, response="thesis"):
    shapes = (
        colliders.Sphere((0.5, 0.4, 0.5)[:dim], 0.2),
        colliders.Box((0.1, 0.0, 0.1)[:dim], (0.9, 0.15, 0.9)[:dim]),
    )
    return Config(
        dim=dim, shape=(16,) * dim, dx=1 / 16, dt=0.01, colliders=shapes,
        collider_response=response,
    )  # fmt: skip


@pytest.mark.parametrize("dim", [2, 3])
def test_particles_inside_colliders_are_pushed_to_the_margin(dim, rng):
    config = _collider_config(dim)
    x = jnp.asarray(rng.uniform(0.05, 0.95, size=(3000, dim)))
    v = jnp.asarray(rng.normal(size=(3000, dim)))
    alive = jnp.asarray(rng.uniform(size=3000) < 0.9)
    phi0 = colliders.evaluate(config.colliders, np.asarray(x))
    x_new, v_new = collide.collide_colliders(x, v, alive, 0.7, 0.0, config)
    phi = colliders.evaluate(config.colliders, np.asarray(x_new))
    margin = config.collider_margin * config.dx
    hit = np.asarray(alive) & (phi0 < 0)
    assert hit.sum() > 300
    np.testing.assert_allclose(phi[hit], margin, atol=1e-9)
    # The others, and dead particles, do not move or change velocity.
    np.testing.assert_array_equal(np.asarray(x_new)[~hit], np.asarray(x)[~hit])
    np.testing.assert_array_equal(np.asarray(v_new)[~hit], np.asarray(v)[~hit])
    # After the (thesis) response nobody moves into the solid.
    _, normal = colliders.sdf_and_normal(config.colliders, x_new)
    assert np.all(np.sum(np.asarray(v_new) * np.asarray(normal), axis=1)[hit] >= -1e-12)
    moved = np.linalg.norm(np.asarray(x_new) - np.asarray(x), axis=1)
    np.testing.assert_allclose(moved[hit], margin - phi0[hit], rtol=1e-6)  # nearest surface


def test_slip_removes_the_inward_part_and_applies_friction():
    v = jnp.asarray([[1.0, -2.0], [1.0, 2.0]])
    normal = jnp.asarray([[0.0, 1.0], [0.0, 1.0]])
    out = collide.collision_response(v, normal, jnp.asarray([True, True]), 0.7, 0.25, "slip")
    np.testing.assert_allclose(out, [[0.75, 0.0], [0.75, 2.0]])


@pytest.mark.parametrize(
    "response, name", [("thesis", "damping"), ("reflect", "damping"), ("reflect", "friction"),
                       ("slip", "friction")],
)  # fmt: skip
def test_collider_response_gradients_match_finite_differences(response, name, rng):
    config = _collider_config(2, response)
    x = jnp.asarray(rng.uniform(0.05, 0.95, size=(400, 2)))
    v = jnp.asarray(rng.normal(size=(400, 2)))
    alive = jnp.ones(400, bool)
    weights = jnp.asarray(rng.normal(size=(400, 2)))

    def loss(value):
        knobs = {"damping": 0.7, "friction": 0.3, name: value}
        x_new, v_new = collide.collide_colliders(
            x + 0.01 * v, v, alive, knobs["damping"], knobs["friction"], config
        )
        return jnp.sum(weights * (v_new + x_new**2))

    grad = float(jax.grad(loss)(0.4))
    eps = 1e-6
    fd = float((loss(0.4 + eps) - loss(0.4 - eps)) / (2 * eps))
    assert grad != 0 and np.isfinite(grad)
    np.testing.assert_allclose(grad, fd, rtol=1e-7)
    # and through the push-out itself (positions, second derivatives of the SDF)
    g_x = jax.grad(
        lambda x0: jnp.sum(weights * collide.collide_colliders(x0, v, alive, 0.7, 0.3, config)[0])
    )(x)
    assert np.all(np.isfinite(np.asarray(g_x)))
