"""The multigrid V-cycle preconditioner (MGPCG)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflip
from jaxflip import boundary, extrapolate, multigrid, projection, surface, transfer


@pytest.mark.parametrize("n_fine", [8, 9])
def test_restriction_is_the_transpose_of_prolongation(n_fine, rng):
    n_coarse = (n_fine + 1) // 2
    for axis in (0, 1):
        shape_c = [5, 6]
        shape_c[axis] = n_coarse
        shape_f = [5, 6]
        shape_f[axis] = n_fine
        c = jnp.asarray(rng.normal(size=shape_c))
        f = jnp.asarray(rng.normal(size=shape_f))
        lhs = jnp.sum(multigrid.prolong_axis(c, axis, n_fine) * f)
        rhs = jnp.sum(c * multigrid.restrict_axis(f, axis, n_coarse))
        np.testing.assert_allclose(lhs, rhs, rtol=1e-12)


def test_prolongation_reproduces_constants_and_linear_fields_inside():
    c = jnp.arange(6.0)
    fine = multigrid.prolong_axis(c, 0, 12)
    # Cell-centred linear interpolation: fine centre j sits at coarse coordinate j/2 - 1/4.
    np.testing.assert_allclose(fine[1:-1], np.arange(1, 11) / 2 - 0.25)
    np.testing.assert_allclose(multigrid.prolong_axis(jnp.ones(5), 0, 9), 1.0)


def _dam_break_system(dim, resolution, preconditioner):
    scene = jaxflip.scenes.dam_break(
        dim=dim, resolution=resolution, cg_tol=1e-8, preconditioner=preconditioner
    )
    config, state = scene.config, scene.state
    v = state.v + config.dt * scene.params.gravity
    u, valid = transfer.p2g(state.x, v, state.alive, config)
    faces = tuple(
        jnp.asarray(f) for f in boundary.solid_faces(np.zeros(config.shape, bool), config)
    )
    u, _ = extrapolate.extrapolate(u, valid, faces, 2)
    u = boundary.enforce_boundary(u, faces)
    fluid = surface.mark_fluid(state.x, state.alive, jnp.zeros(config.shape, bool), config)
    return config, u, fluid, faces


def test_the_v_cycle_is_symmetric_positive_definite(rng):
    config, u, fluid, faces = _dam_break_system(2, 32, "multigrid")
    system = projection.make_pressure_system(fluid, faces)
    precondition = jax.jit(lambda r: multigrid.make_preconditioner(system)(r))
    mask = np.asarray(system.fluid)
    a, b = (jnp.asarray(np.where(mask, rng.normal(size=config.shape), 0.0)) for _ in range(2))
    np.testing.assert_allclose(
        jnp.sum(precondition(a) * b), jnp.sum(a * precondition(b)), rtol=1e-10
    )
    assert float(jnp.sum(a * precondition(a))) > 0


@pytest.mark.parametrize("dim, resolution", [(2, 32), (2, 128), (3, 16)])
def test_mgpcg_needs_few_iterations_and_agrees_with_jacobi(dim, resolution):
    results = {}
    for preconditioner in ("jacobi", "multigrid"):
        config, u, fluid, faces = _dam_break_system(dim, resolution, preconditioner)
        results[preconditioner] = jax.jit(
            lambda u, fluid, config=config, faces=faces: projection.project(u, fluid, faces, config)
        )(u, fluid)
    _, p_jacobi, info_jacobi = results["jacobi"]
    _, p_mg, info_mg = results["multigrid"]
    assert int(info_mg.iterations) <= 15 < int(info_jacobi.iterations)
    assert float(info_mg.residual) <= 1e-8
    scale = float(jnp.max(jnp.abs(p_jacobi)))
    np.testing.assert_allclose(p_mg, p_jacobi, atol=1e-6 * scale)


def test_gradient_through_mgpcg_matches_finite_differences(rng):
    config, u, fluid, faces = _dam_break_system(2, 12, "multigrid")
    config = config.replace(cg_tol=1e-14)
    weights = tuple(jnp.asarray(rng.normal(size=c.shape)) for c in u)

    def loss(scale):
        scaled = tuple(c * (1.0 + scale * w) for c, w in zip(u, weights))
        u_new, _, _ = projection.project(scaled, fluid, faces, config)
        return sum(jnp.sum(jnp.sin(c) * w) for c, w in zip(u_new, weights))

    eps = 1e-5
    value = jax.jit(loss)
    fd = (value(eps) - value(-eps)) / (2 * eps)
    np.testing.assert_allclose(jax.jit(jax.grad(loss))(0.0), fd, rtol=1e-6)


@pytest.mark.parametrize("dim, resolution, level", [(2, 64, 3), (3, 16, 2)])
def test_the_tabulated_bottom_of_the_cycle_is_the_cycle(dim, resolution, level, rng):
    config, u, fluid, faces = _dam_break_system(dim, resolution, "multigrid")
    system = projection.make_pressure_system(fluid, faces)
    levels = multigrid.build_hierarchy(system)
    start, table = jax.jit(multigrid.dense_bottom)(levels)
    assert int(start) == level
    assert levels[level].fluid.size <= multigrid.DENSE_CELLS < levels[level - 1].fluid.size
    r = jnp.asarray(np.where(np.asarray(system.fluid), rng.normal(size=config.shape), 0.0))
    looped = jax.jit(multigrid.v_cycle)(levels, r)
    tabulated = jax.jit(
        lambda levels, r, table: multigrid.v_cycle(levels, r, bottom=(level, table))
    )(levels, r, table)
    np.testing.assert_allclose(tabulated, looped, rtol=1e-10, atol=1e-12 * float(jnp.max(looped)))
    # A grid already that small has nothing below it to tabulate.
    assert multigrid.dense_bottom(levels[level:]) is None
