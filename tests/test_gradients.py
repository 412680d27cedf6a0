"""Gradients through `rollout` against central finite differences (float64)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflip
from jaxflip.state import FOAM_RED_THRESHOLD


def _foam_centroid_loss(dim, resolution, n_steps):
    scene = jaxflip.scenes.dam_break(dim=dim, resolution=resolution, cg_tol=1e-13)
    step = jaxflip.make_step(scene.config)
    foam = np.asarray(scene.state.colour)[:, 0] >= FOAM_RED_THRESHOLD
    weights = jnp.asarray(foam / foam.sum())
    direction = jnp.arange(1.0, dim + 1.0)  # mixes every component of the centroid

    def loss(params):
        final, _ = jaxflip.rollout(step, scene.state, params, n_steps=n_steps, every=n_steps)
        return jnp.sum(weights[:, None] * final.x @ direction)

    return scene, jax.jit(loss)


def _central_difference(loss, params, name, index, eps):
    leaf = getattr(params, name)
    bump = jnp.zeros(leaf.shape).at[index].set(eps)
    plus = loss(params.replace(**{name: leaf + bump}))
    minus = loss(params.replace(**{name: leaf - bump}))
    return float((plus - minus) / (2 * eps))


@pytest.mark.parametrize("dim, resolution", [(2, 16), (3, 8)])
def test_foam_centroid_gradient_matches_finite_differences(dim, resolution):
    scene, loss = _foam_centroid_loss(dim, resolution, n_steps=4)
    grad = jax.jit(jax.grad(loss))(scene.params)
    for name in ("group_accel", "gravity"):
        analytic = np.asarray(getattr(grad, name))
        assert np.all(np.isfinite(analytic))
        for index in np.ndindex(analytic.shape):
            fd = _central_difference(loss, scene.params, name, index, eps=1e-4)
            np.testing.assert_allclose(
                analytic[index], fd, rtol=1e-5, atol=1e-12, err_msg=f"{name}{index}"
            )
    # Group weights sum to one, so raising every group's acceleration is raising gravity.
    np.testing.assert_allclose(np.sum(grad.group_accel, axis=0), grad.gravity, rtol=1e-9)


@pytest.mark.parametrize(
    "response, names",
    [
        ("thesis", ("collision_damping",)),
        ("reflect", ("collision_damping", "friction")),
        ("slip", ("friction",)),
    ],
)
def test_collider_damper_and_friction_gradients_match_finite_differences(response, names):
    """A fast 2D blob thrown onto a disc and a box: particles that enter the solids are
    pushed out and respond, so the rollout depends on the damper / friction (float64)."""
    from jaxflip import colliders

    shapes = (colliders.Sphere((0.55, 0.22), 0.12), colliders.Box((0.0, 0.0), (0.3, 0.2)))
    scene = jaxflip.scenes.blob(
        dim=2, resolution=16, centre=(0.5, 0.48), radius=0.12, velocity=(0.5, -6.0),
        dt=1 / 60, max_substeps=1, advection="particle", colliders=shapes,
        collider_response=response, friction=0.3, cg_tol=1e-13,
    )  # fmt: skip
    step = jaxflip.make_step(scene.config)
    weights = jnp.asarray(np.random.default_rng(0).normal(size=scene.state.x.shape))
    n_steps = 6

    def loss_and_frames(params):
        final, frames = jaxflip.rollout(step, scene.state, params, n_steps=n_steps, every=1)
        return jnp.sum(weights * final.x) + 0.1 * jnp.sum(weights * final.v), frames.x

    (_, xs), grad = jax.jit(jax.value_and_grad(loss_and_frames, has_aux=True))(scene.params)
    phi = colliders.evaluate(shapes, np.asarray(xs))
    margin = scene.config.collider_margin * scene.config.dx
    assert np.sum(np.abs(phi - margin) < 1e-9) > 10  # particles were pushed out

    loss = jax.jit(lambda params: loss_and_frames(params)[0])
    for name in names:
        analytic = float(getattr(grad, name))
        assert np.isfinite(analytic) and abs(analytic) > 0.1
        fd = _central_difference(loss, scene.params, name, (), eps=1e-5)
        np.testing.assert_allclose(analytic, fd, rtol=1e-6, err_msg=name)
