"""P2G and G2P: exactness on uniform and affine fields."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxflip import grid, transfer
from jaxflip.config import Config


def _config(dim):
    return Config(dim=dim, shape=(8, 9, 10)[:dim], dx=0.125, dt=0.01)


def _affine(dim, rng):
    return rng.normal(size=(dim,)), rng.normal(size=(dim, dim))  # u(x) = b + M x


def _affine_mac(config, b, m):
    return tuple(jnp.asarray(b[a] + grid.face_centres(config, a) @ m[a]) for a in range(config.dim))


@pytest.mark.parametrize("dim", [2, 3])
def test_g2p_interpolates_an_affine_field_exactly(dim, rng):
    config = _config(dim)
    b, m = _affine(dim, rng)
    u = _affine_mac(config, b, m)
    # Inside the span of every face lattice: at least half a cell from the walls.
    size = np.asarray(config.domain_size)
    x = config.dx / 2 + rng.uniform(0, 1, size=(400, dim)) * (size - config.dx)
    sampled = transfer.sample_velocity(u, jnp.asarray(x), config)
    np.testing.assert_allclose(sampled, b + x @ m.T, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_p2g_reproduces_a_uniform_field_exactly(dim, rng):
    config = _config(dim)
    x = rng.uniform(0, 1, size=(3000, dim)) * np.asarray(config.domain_size)
    velocity = rng.normal(size=(dim,))
    v = np.broadcast_to(velocity, x.shape)
    u, valid = transfer.p2g(jnp.asarray(x), jnp.asarray(v), jnp.ones(len(x), bool), config)
    for axis in range(dim):
        values = np.asarray(u[axis])[np.asarray(valid[axis])]
        assert values.size > 0
        np.testing.assert_allclose(values, velocity[axis], rtol=1e-12)


def _lattice_particles(config, per_axis=2):
    """Particles at the sub-cell centres of every cell: a regular lattice."""
    dim = config.dim
    offsets = (np.arange(per_axis) + 0.5) / per_axis
    axes = [
        (np.arange(n)[:, None] + offsets[None, :]).reshape(-1) * config.dx for n in config.shape
    ]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)


@pytest.mark.parametrize("dim", [2, 3])
def test_p2g_reproduces_an_affine_field_exactly_on_a_regular_lattice(dim, rng):
    config = _config(dim)
    b, m = _affine(dim, rng)
    x = _lattice_particles(config)
    v = b + x @ m.T
    u, _ = transfer.p2g(jnp.asarray(x), jnp.asarray(v), jnp.ones(len(x), bool), config)
    expected = _affine_mac(config, b, m)
    for axis in range(dim):
        # Interior faces: the full kernel support is covered symmetrically by particles.
        interior = tuple(slice(1, -1) for _ in range(dim))
        np.testing.assert_allclose(
            np.asarray(u[axis])[interior],
            np.asarray(expected[axis])[interior],
            rtol=1e-11,
            atol=1e-12,
        )


def test_dead_particles_weigh_nothing(rng):
    config = _config(2)
    x = rng.uniform(0.2, 0.8, size=(200, 2))
    v = rng.normal(size=(200, 2))
    alive = np.arange(200) < 100
    u_all, _ = transfer.p2g(jnp.asarray(x[:100]), jnp.asarray(v[:100]), jnp.ones(100, bool), config)
    # The dead half carries huge velocities; they must not leak into the grid.
    v_mixed = np.where(alive[:, None], v, v * 1e6)
    u_mixed, _ = transfer.p2g(jnp.asarray(x), jnp.asarray(v_mixed), jnp.asarray(alive), config)
    for a in range(2):
        np.testing.assert_allclose(u_mixed[a], u_all[a], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("flip_ratio", [0.0, 0.5, 1.0])
def test_g2p_blends_flip_and_pic(flip_ratio, rng):
    config = _config(2)
    b_old, m_old = _affine(2, rng)
    b_new, m_new = _affine(2, rng)
    u_old, u_new = _affine_mac(config, b_old, m_old), _affine_mac(config, b_new, m_new)
    x = 0.1 + rng.uniform(0, 0.8, size=(50, 2))
    v = rng.normal(size=(50, 2))
    v_new, u_pic = transfer.g2p(
        jnp.asarray(x), jnp.asarray(v), jnp.ones(50, bool), u_old, u_new, flip_ratio, config
    )
    pic = b_new + x @ m_new.T
    flip = v + pic - (b_old + x @ m_old.T)
    np.testing.assert_allclose(u_pic, pic, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(
        v_new, flip_ratio * flip + (1 - flip_ratio) * pic, rtol=1e-11, atol=1e-12
    )
