"""Pressure projection: the operator, the solve, the divergence it leaves, its gradient."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxflip import boundary, colliders, grid, projection, transfer
from jaxflip.config import Config


def _setup(dim, rng, tol=1e-10):
    shape = (12, 10, 8)[:dim]
    config = Config(dim=dim, shape=shape, dx=0.1, dt=0.01, cg_tol=tol)
    # A dam-break-like fluid region plus a few stray fluid cells (droplets) and one solid cell.
    centres = grid.cell_centres(config)
    fluid = (centres[..., 0] < 0.6) & (centres[..., 1] < 0.7)
    fluid |= rng.uniform(size=shape) < 0.05
    solid = np.zeros(shape, bool)
    solid[(8, 2, 3)[:dim]] = True
    fluid &= ~solid
    faces = boundary.solid_faces(solid, config)
    u = tuple(jnp.asarray(rng.normal(size=grid.face_shape(shape, a))) for a in range(dim))
    u = boundary.enforce_boundary(u, faces)
    return config, jnp.asarray(fluid), tuple(jnp.asarray(f) for f in faces), u


@pytest.mark.parametrize("dim", [2, 3])
def test_pressure_operator_is_symmetric_positive_definite(dim, rng):
    config, fluid, faces, _ = _setup(dim, rng)
    system = projection.make_pressure_system(fluid, faces)
    a, b = (jnp.asarray(rng.normal(size=config.shape)) for _ in range(2))
    lhs = jnp.sum(projection.apply_pressure_operator(a, system) * b)
    rhs = jnp.sum(a * projection.apply_pressure_operator(b, system))
    np.testing.assert_allclose(lhs, rhs, rtol=1e-12)
    assert float(jnp.sum(a * projection.apply_pressure_operator(a, system))) > 0


@pytest.mark.parametrize("dim", [2, 3])
def test_divergence_after_projection_is_at_the_solver_tolerance(dim, rng):
    config, fluid, faces, u = _setup(dim, rng, tol=1e-10)
    before = projection.max_divergence(u, fluid)
    u_new, p, info = projection.project(u, fluid, faces, config)
    after = projection.max_divergence(u_new, fluid)
    system = projection.make_pressure_system(fluid, faces)
    b_norm = float(jnp.linalg.norm(projection.pressure_rhs(u, system, config.dx)))
    assert float(info.residual) <= config.cg_tol
    # |r_c| = dx * |div_c| <= ||r|| <= tol * ||b||  (plus float64 round-off)
    assert float(after) * config.dx <= 10 * config.cg_tol * b_norm + 1e-13
    assert float(after) < 1e-8 * float(before)
    # Air and solid cells carry no pressure; solid faces are untouched by the projection.
    assert np.all(np.asarray(p)[~np.asarray(system.fluid)] == 0)
    for c_old, c_new, s in zip(u, u_new, faces):
        np.testing.assert_array_equal(
            np.asarray(c_new)[np.asarray(s)], np.asarray(c_old)[np.asarray(s)]
        )


def test_hydrostatic_column_comes_to_rest():
    """A fluid layer that gravity accelerated by -g dt is stopped by the floor everywhere."""
    config = Config(dim=2, shape=(8, 8), dx=0.1, dt=0.01, cg_tol=1e-12)
    fluid = jnp.asarray(grid.cell_centres(config)[..., 1] < 0.45)
    faces = tuple(jnp.asarray(f) for f in boundary.solid_faces(np.zeros((8, 8), bool), config))
    u = (jnp.zeros((9, 8)), jnp.full((8, 9), -9.81 * config.dt))
    u = boundary.enforce_boundary(u, faces)
    u_new, p, _ = projection.project(u, fluid, faces, config)
    assert int(np.asarray(fluid).sum()) == 8 * 4  # four fluid rows
    uy = np.asarray(u_new[1])[:, :5]  # the faces below, between and on top of them
    np.testing.assert_allclose(uy, 0.0, atol=1e-10)
    # Hydrostatic: p (x rho/dt) grows by g dt dx per cell of depth from p = 0 in the air.
    column = np.asarray(p)[3, :5]
    np.testing.assert_allclose(
        column, 9.81 * config.dt * config.dx * np.arange(4, -1, -1), rtol=1e-9
    )


def test_uniform_flow_in_a_free_blob_is_already_divergence_free(rng):
    config = Config(dim=3, shape=(8, 8, 8), dx=0.1, dt=0.01, cg_tol=1e-12)
    centres = grid.cell_centres(config)
    fluid = jnp.asarray(np.sum((centres - 0.4) ** 2, axis=-1) < 0.2**2)
    faces = tuple(jnp.asarray(f) for f in boundary.solid_faces(np.zeros((8,) * 3, bool), config))
    u = boundary.enforce_boundary(
        tuple(jnp.full(grid.face_shape(config.shape, a), 1.0 + a) for a in range(3)), faces
    )
    u_new, p, info = projection.project(u, fluid, faces, config)
    np.testing.assert_allclose(p, 0.0, atol=1e-12)
    assert int(info.iterations) == 0


def test_projection_gradient_matches_finite_differences(rng):
    """Implicit (adjoint-solve) gradient of a scalar of the projected field."""
    config, fluid, faces, u = _setup(2, rng, tol=1e-14)
    weights = tuple(jnp.asarray(rng.normal(size=c.shape)) for c in u)

    def loss(scale):
        scaled = tuple(c * (1.0 + scale * w) for c, w in zip(u, weights))
        u_new, _, _ = projection.project(scaled, fluid, faces, config)
        return sum(jnp.sum(jnp.sin(c) * w) for c, w in zip(u_new, weights))

    grad = jax.grad(loss)(0.0)
    eps = 1e-5
    fd = (loss(eps) - loss(-eps)) / (2 * eps)
    np.testing.assert_allclose(grad, fd, rtol=1e-6)


def test_cg_stops_at_the_iteration_cap():
    config = Config(dim=2, shape=(16, 16), dx=0.1, dt=0.01, cg_tol=1e-14, cg_max_iter=3)
    rng = np.random.default_rng(1)
    _, fluid, faces, u = _setup(2, rng)
    fluid = jnp.ones((16, 16), bool)
    faces = tuple(jnp.asarray(f) for f in boundary.solid_faces(np.zeros((16, 16), bool), config))
    u = tuple(jnp.asarray(rng.normal(size=grid.face_shape((16, 16), a))) for a in range(2))
    u = boundary.enforce_boundary(u, faces)
    fluid = fluid.at[0, -1].set(False)  # one air cell: the system is non-singular
    _, _, info = projection.project(u, fluid, faces, config)
    assert int(info.iterations) == 3 and float(info.residual) > 1e-6


def _flow_past_a_disc(n, faces):
    """A rotation about the box centre, projected in a closed box holding a disc below the
    centre: the flow must go around the disc."""
    disc = colliders.Sphere((0.5, 0.3), 0.15)
    config = Config(
        dim=2, shape=(n, n), dx=1 / n, dt=0.01, cg_tol=1e-12, colliders=(disc,),
        collider_faces=faces,
    )  # fmt: skip
    geometry = boundary.make_geometry(config)
    fluid = jnp.asarray(~geometry.solid).at[0, -1].set(False)  # one air cell: p reference
    centres = [grid.face_centres(config, a) for a in range(2)]
    u = (jnp.asarray(0.5 - centres[0][..., 1]), jnp.asarray(centres[1][..., 0] - 0.5))
    solid_face = tuple(jnp.asarray(s) for s in geometry.solid_face)
    weight = tuple(jnp.asarray(w) for w in geometry.face_weight)
    u = boundary.enforce_boundary(u, solid_face)
    u_new, _, info = projection.project(u, fluid, solid_face, config, face_weight=weight)
    return config, disc, geometry, fluid, u_new, info


@pytest.mark.parametrize("faces", ["fractional", "binary"])
def test_projection_with_a_collider_leaves_no_flux_through_solid_faces(faces):
    config, _, geometry, fluid, u_new, info = _flow_past_a_disc(32, faces)
    assert float(info.residual) <= config.cg_tol
    for c, s in zip(u_new, geometry.solid_face):
        assert np.all(np.asarray(c)[s] == 0.0)  # zero normal velocity on every solid face
    weighted = projection.max_divergence(u_new, fluid, face_weight=geometry.face_weight)
    speed = max(float(jnp.max(jnp.abs(c))) for c in u_new)
    assert float(weighted) < 1e-9 * speed
    if faces == "fractional":
        assert any(np.any((w > 0) & (w < 1)) for w in geometry.face_weight)


def test_fractional_faces_make_the_flow_follow_a_curved_wall():
    """Normal / tangential speed just outside the disc (half a cell off its surface): smaller
    with fractional face areas than with voxel faces, and shrinking with the cell size."""
    ratios = {}
    for faces in ("fractional", "binary"):
        for n in (32, 64):
            config, disc, _, _, u_new, _ = _flow_past_a_disc(n, faces)
            theta = np.linspace(0, 2 * np.pi, 256, endpoint=False)
            normal = np.stack([np.cos(theta), np.sin(theta)], axis=1)
            points = np.asarray(disc.centre) + (disc.radius + 0.5 * config.dx) * normal
            v = np.asarray(transfer.sample_velocity(u_new, jnp.asarray(points), config))
            v_n = np.abs(np.sum(v * normal, axis=1))
            v_t = np.abs(v[:, 1] * normal[:, 0] - v[:, 0] * normal[:, 1])
            ratios[faces, n] = v_n.mean() / v_t.mean()
    assert ratios["fractional", 32] < 0.75 * ratios["binary", 32]
    assert ratios["fractional", 64] < 0.75 * ratios["binary", 64]
    assert ratios["fractional", 64] < 0.7 * ratios["fractional", 32]


def test_fractional_pressure_operator_is_symmetric_positive_definite(rng):
    config, _, geometry, fluid, _, _ = _flow_past_a_disc(16, "fractional")
    system = projection.make_pressure_system(
        fluid, tuple(jnp.asarray(s) for s in geometry.solid_face), geometry.face_weight
    )
    a, b = (jnp.asarray(rng.normal(size=config.shape)) for _ in range(2))
    lhs = jnp.sum(projection.apply_pressure_operator(a, system) * b)
    rhs = jnp.sum(a * projection.apply_pressure_operator(b, system))
    np.testing.assert_allclose(lhs, rhs, rtol=1e-12)
    assert float(jnp.sum(a * projection.apply_pressure_operator(a, system))) > 0
