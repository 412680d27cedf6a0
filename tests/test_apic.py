"""APIC: affine fields transfer exactly; rotation is kept; gradients are exact."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflip
from jaxflip import grid, transfer
from jaxflip.config import Config


def _affine_mac(config, b, m):
    return tuple(jnp.asarray(b[a] + grid.face_centres(config, a) @ m[a]) for a in range(config.dim))


@pytest.mark.parametrize("dim", [2, 3])
def test_apic_p2g_reproduces_an_affine_field_from_scattered_particles(dim, rng):
    """With v_p = b + M x_p and C_p = M the splatted affine velocity at node i is exactly
    b + M x_i, wherever the particles are (PIC only manages that on a regular lattice)."""
    config = Config(dim=dim, shape=(8, 7, 6)[:dim], dx=0.125, dt=0.01, transfer="apic")
    b, m = rng.normal(size=dim), rng.normal(size=(dim, dim))
    x = rng.uniform(0, 1, size=(4000, dim)) * np.asarray(config.domain_size)
    v = b + x @ m.T
    affine = np.broadcast_to(m, (len(x), dim, dim))
    u, valid = transfer.p2g(
        jnp.asarray(x), jnp.asarray(v), jnp.ones(len(x), bool), config, jnp.asarray(affine)
    )
    expected = _affine_mac(config, b, m)
    for a in range(dim):
        ok = np.asarray(valid[a])
        np.testing.assert_allclose(
            np.asarray(u[a])[ok], np.asarray(expected[a])[ok], rtol=1e-10, atol=1e-10
        )


@pytest.mark.parametrize("dim", [2, 3])
def test_apic_g2p_recovers_velocity_and_gradient_of_an_affine_field(dim, rng):
    config = Config(dim=dim, shape=(8, 7, 6)[:dim], dx=0.125, dt=0.01, transfer="apic")
    b, m = rng.normal(size=dim), rng.normal(size=(dim, dim))
    size = np.asarray(config.domain_size)
    x = config.dx / 2 + rng.uniform(size=(300, dim)) * (size - config.dx)
    n = len(x)
    v, c = transfer.g2p_apic(
        jnp.asarray(x),
        jnp.zeros((n, dim)),
        jnp.zeros((n, dim, dim)),
        jnp.ones(n, bool),
        _affine_mac(config, b, m),
        config,
    )
    np.testing.assert_allclose(v, b + x @ m.T, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(c, np.broadcast_to(m, (n, dim, dim)), rtol=1e-9, atol=1e-9)


def _angular_momentum(state):
    alive = np.asarray(state.alive)
    x = np.asarray(state.x)[alive]
    v = np.asarray(state.v)[alive]
    r = x - x.mean(axis=0)
    return float(np.sum(r[:, 0] * v[:, 1] - r[:, 1] * v[:, 0]))


def _spin(transfer_kind, flip_ratio):
    scene = jaxflip.scenes.blob(
        dim=2, resolution=32, radius=0.2, gravity=0.0, transfer=transfer_kind, flip_ratio=flip_ratio
    )
    r = np.asarray(scene.state.x) - 0.5
    state = scene.state.replace(v=jnp.asarray(np.stack([-2.0 * r[:, 1], 2.0 * r[:, 0]], 1)))
    step = jaxflip.make_step(scene.config)
    final, _ = jaxflip.rollout(step, state, scene.params, n_steps=120, every=120)
    return _angular_momentum(final) / _angular_momentum(state)


def test_apic_keeps_the_angular_momentum_of_a_spinning_blob_far_better_than_pic():
    kept_apic = _spin("apic", 0.0)
    kept_pic = _spin("flip", 0.0)  # flip_ratio 0: pure PIC
    assert kept_apic > 0.85
    assert kept_pic < 0.4
    assert (1 - kept_apic) < 0.2 * (1 - kept_pic)


def test_rollout_gradient_through_apic_matches_finite_differences():
    scene = jaxflip.scenes.dam_break(
        dim=2, resolution=12, transfer="apic", cg_tol=1e-13, group_sharpness=3.0, max_substeps=1
    )
    step = jaxflip.make_step(scene.config)
    w = jnp.asarray(np.random.default_rng(5).normal(size=scene.state.x.shape))

    def loss(params, v):
        final, _ = jaxflip.rollout(step, scene.state.replace(v=v), params, n_steps=4, every=4)
        return jnp.mean(w * final.x) + 0.1 * jnp.mean(w * final.v)

    grad_params, grad_v = jax.jit(jax.grad(loss, argnums=(0, 1)))(scene.params, scene.state.v)
    loss = jax.jit(loss)
    eps = 1e-5
    rng = np.random.default_rng(6)
    for name in ("gravity", "group_accel"):
        leaf = getattr(scene.params, name)
        d = jnp.asarray(rng.normal(size=leaf.shape))
        fd = (
            loss(scene.params.replace(**{name: leaf + eps * d}), scene.state.v)
            - loss(scene.params.replace(**{name: leaf - eps * d}), scene.state.v)
        ) / (2 * eps)
        np.testing.assert_allclose(
            float(jnp.sum(getattr(grad_params, name) * d)), float(fd), rtol=1e-5
        )
    d = jnp.asarray(rng.normal(size=scene.state.v.shape))
    fd = (
        loss(scene.params, scene.state.v + eps * d) - loss(scene.params, scene.state.v - eps * d)
    ) / (2 * eps)
    np.testing.assert_allclose(float(jnp.sum(grad_v * d)), float(fd), rtol=1e-5)
