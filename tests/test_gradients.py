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
