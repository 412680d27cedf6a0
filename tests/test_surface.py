"""The free surface: fluid cells, the particle SDF, the ghost-fluid surface."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflip
from jaxflip import boundary, grid, projection, surface
from jaxflip.config import Config


@pytest.mark.parametrize("dim", [2, 3])
def test_particle_sdf_is_the_closest_particle_distance_minus_the_radius(dim, rng):
    config = Config(dim=dim, shape=(8,) * dim, dx=0.125, dt=0.01, particle_radius=0.5)
    x = 0.3 + 0.4 * rng.uniform(size=(60, dim))
    alive = np.ones(60, bool)
    alive[:5] = False
    phi = np.asarray(surface.particle_sdf(jnp.asarray(x), jnp.asarray(alive), config))
    centres = grid.cell_centres(config).reshape(-1, dim)
    offsets = centres[:, None, :] - x[None, alive, :]
    distance = np.linalg.norm(offsets, axis=-1)
    exact = distance.min(axis=1) - 0.5 * config.dx
    phi = phi.reshape(-1)
    # Exact wherever the closest particle is within one cell of the centre along every axis
    # (the 2^d centres each particle writes to); elsewhere never below the true SDF (or the
    # cap of 2 dx, whichever is smaller).
    closest = np.argmin(distance, axis=1)
    in_reach = np.max(np.abs(offsets[np.arange(len(centres)), closest]), axis=-1) < config.dx
    assert in_reach.sum() > 10
    np.testing.assert_allclose(phi[in_reach], exact[in_reach], atol=1e-12)
    assert np.all(phi >= np.minimum(exact, 2 * config.dx) - 1e-12)
    assert np.all(phi <= 2 * config.dx + 1e-12)


def test_smoothing_keeps_linear_fields():
    field = jnp.asarray(np.add.outer(np.arange(6.0), 2 * np.arange(7.0)))
    np.testing.assert_allclose(surface.smooth(field)[1:-1, 1:-1], field[1:-1, 1:-1])


@pytest.mark.parametrize("dim", [2, 3])
def test_ghost_fluid_keeps_a_flat_hydrostatic_layer_at_rest(dim):
    config = Config(
        dim=dim, shape=(8,) * dim, dx=0.125, dt=0.01, cg_tol=1e-12, free_surface="ghost"
    )
    centres = grid.cell_centres(config)
    height = 0.47  # between cell centres
    phi = jnp.asarray(centres[..., 1] - height)
    fluid = jnp.asarray(centres[..., 1] < height)
    faces = tuple(
        jnp.asarray(f) for f in boundary.solid_faces(np.zeros(config.shape, bool), config)
    )
    u = [jnp.zeros(grid.face_shape(config.shape, a)) for a in range(dim)]
    u[1] = u[1] - 9.81 * config.dt
    u = boundary.enforce_boundary(tuple(u), faces)
    u_new, p, _ = projection.project(u, fluid, faces, config, phi=phi)
    near = np.asarray(jnp.pad(fluid, [(0, 0), (1, 1)] + [(0, 0)] * (dim - 2)))
    near = near[:, :-1] | near[:, 1:]  # y-faces touching a fluid cell
    np.testing.assert_allclose(np.asarray(u_new[1])[near], 0.0, atol=1e-10)
    # p = 0 sits on the surface: at the top fluid centre p = g dt (h - y_c).
    top = np.asarray(p)[(0, 3, 0)[:dim]]
    np.testing.assert_allclose(top, 9.81 * config.dt * (height - 0.4375), rtol=1e-9)


def test_ghost_fluid_operator_stays_symmetric_and_gradients_flow_to_phi(rng):
    config = Config(dim=2, shape=(10, 10), dx=0.1, dt=0.01, cg_tol=1e-13, free_surface="ghost")
    centres = grid.cell_centres(config)
    fluid = jnp.asarray(centres[..., 1] < 0.55)
    faces = tuple(jnp.asarray(f) for f in boundary.solid_faces(np.zeros((10, 10), bool), config))
    phi0 = jnp.asarray(centres[..., 1] - 0.55 + 0.02 * rng.normal(size=(10, 10)))
    system = projection.make_pressure_system(fluid, faces)
    scale = projection.ghost_fluid_scale(system.fluid, system.air, phi0, 0.05)
    ghost = projection.make_pressure_system(fluid, faces, air=system.air, ghost_scale=scale)
    a, b = (jnp.asarray(rng.normal(size=(10, 10))) for _ in range(2))
    np.testing.assert_allclose(
        jnp.sum(projection.apply_pressure_operator(a, ghost) * b),
        jnp.sum(a * projection.apply_pressure_operator(b, ghost)),
        rtol=1e-12,
    )
    u = boundary.enforce_boundary(
        (jnp.asarray(rng.normal(size=(11, 10))), jnp.asarray(rng.normal(size=(10, 11)))), faces
    )

    def loss(shift):
        u_new, _, _ = projection.project(u, fluid, faces, config, phi=phi0 + shift)
        return jnp.sum(u_new[1] ** 2)

    eps = 1e-6
    fd = (loss(eps) - loss(-eps)) / (2 * eps)
    np.testing.assert_allclose(jax.grad(loss)(0.0), fd, rtol=1e-5)


def _max_speed(scene, seconds=2.0):
    step = jaxflip.make_step(scene.config)
    n = round(seconds / scene.config.dt)
    _, frames = jaxflip.rollout(step, scene.state, scene.params, n_steps=n, every=4)
    return float(np.sqrt(np.sum(np.asarray(frames.v) ** 2, axis=-1)).max())


def test_ghost_fluid_tank_at_rest_has_less_spurious_motion_than_binary():
    """A tank whose top row is 4 % full: which surface cells hold a particle is random, so
    the binary surface is ragged by whole cells; the ghost-fluid surface follows the
    particles between cell centres."""
    speeds = {}
    for free_surface in ("binary", "ghost"):
        scene = jaxflip.scenes.tank(
            dim=2, resolution=32, fill_height=0.47, free_surface=free_surface
        )
        speeds[free_surface] = _max_speed(scene)
    assert speeds["ghost"] < speeds["binary"]
    assert speeds["ghost"] < 0.03 * np.sqrt(9.81 * 0.47)
