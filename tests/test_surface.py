"""The free surface: fluid cells, the particle SDF, the ghost-fluid surface."""

import dataclasses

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


def test_a_tank_filled_to_a_height_that_cuts_the_top_cells_stays_at_rest():
    """0.47 m at 32 cells leaves the top row 4 % full: the seeding fills all of its cells
    alike (here none), so the binary surface is flat and nothing moves."""
    scene = jaxflip.scenes.tank(dim=2, resolution=32, fill_height=0.47)
    assert _max_speed(scene) < 1e-4 * np.sqrt(9.81 * 0.47)


def test_ghost_fluid_tank_at_rest_has_less_spurious_motion_than_binary():
    """A tank with a few stray particles just inside the row above its surface: the binary
    surface is ragged by whole cells there; the ghost-fluid surface follows the particles
    between cell centres."""
    rng = np.random.default_rng(0)
    columns = np.flatnonzero(rng.uniform(size=32) < 0.15)
    stray = (
        np.stack(
            [
                columns + rng.uniform(0.0, 1.0, columns.size),
                16 + rng.uniform(0.0, 0.04, columns.size),
            ],
            axis=1,
        )
        / 32
    )
    speeds = {}
    for free_surface in ("binary", "ghost"):
        scene = jaxflip.scenes.tank(
            dim=2, resolution=32, fill_height=0.5, free_surface=free_surface, capacity=4096 + 32
        )
        n = scene.n_particles
        x = np.asarray(scene.state.x).copy()
        alive = np.asarray(scene.state.alive).copy()
        x[n : n + columns.size] = stray
        alive[n : n + columns.size] = True
        state = scene.state.replace(x=jnp.asarray(x, scene.state.x.dtype), alive=jnp.asarray(alive))
        speeds[free_surface] = _max_speed(dataclasses.replace(scene, state=state))
    assert columns.size > 2
    assert speeds["ghost"] < speeds["binary"]
    assert speeds["ghost"] < 0.03 * np.sqrt(9.81 * 0.5)


@pytest.mark.parametrize("passes", [0, 1, 3])
def test_binomial_filter_is_repeated_121_smoothing_of_the_field_extended_by_zeros(passes, rng):
    field = rng.uniform(size=(12, 11, 10))
    repeated = np.pad(field, passes)  # extended by zeros, far enough that nothing is cut
    for _ in range(passes):
        for axis in range(3):
            repeated = np.apply_along_axis(np.convolve, axis, repeated, [0.25, 0.5, 0.25], "same")
    repeated = repeated[tuple(slice(passes, n - passes) for n in repeated.shape)]
    once = surface.binomial_filter(jnp.asarray(field), passes)
    np.testing.assert_allclose(once, repeated, rtol=1e-12, atol=1e-15)
    inner = (slice(passes, -passes or None),) * 3
    np.testing.assert_allclose(  # away from the edges, the same as `smooth`
        once[inner], _smoothed(jnp.asarray(field), passes)[inner], rtol=1e-12
    )


def _smoothed(field, passes):
    for _ in range(passes):
        field = surface.smooth(field)
    return field


def test_masked_smoothing_averages_over_the_mask_only():
    rng = np.random.default_rng(1)
    mask = np.zeros((10, 9), bool)
    mask[2:8, 1:7] = True
    field = np.where(mask, 1.5, rng.uniform(-50.0, 50.0, mask.shape))
    (out,) = surface.masked_smooth(jnp.asarray(field), (jnp.asarray(mask),), 1)
    out = np.asarray(out)
    np.testing.assert_allclose(out[mask], 1.5, rtol=1e-12)  # what lies outside adds nothing
    reached = np.zeros_like(mask)
    reached[1:9, 0:8] = True  # one pass reaches one cell beyond the mask along each axis
    np.testing.assert_allclose(out[reached], 1.5, rtol=1e-12)
    np.testing.assert_array_equal(out[~reached], field[~reached])
    noisy = np.where(mask, 1.0 + 0.2 * rng.standard_normal(mask.shape), 0.0)
    smoothed = np.asarray(surface.masked_smooth(jnp.asarray(noisy), (jnp.asarray(mask),), 3)[0])
    assert abs(smoothed[mask].mean() - noisy[mask].mean()) < 0.05
    assert smoothed[mask].std() < 0.5 * noisy[mask].std()


@pytest.mark.parametrize("dim", [2, 3])
def test_volume_correction_leaves_seeded_liquid_alone_and_expands_packed_liquid(dim):
    resolution = 32 if dim == 2 else 16
    scene = jaxflip.scenes.tank(
        dim=dim, resolution=resolution, fill_height=0.5, volume_correction=0.2
    )
    config, state = scene.config, scene.state
    solid = jnp.zeros(config.shape, bool)
    fluid = surface.mark_fluid(state.x, state.alive, solid, config)
    target = surface.volume_correction(state.x, state.alive, fluid, solid, config.dt, config)
    # The jittered seeding's cell-to-cell noise (raw density 0.66-1.43) is averaged out to
    # within a few hundredths of the slack: a small correction, none on average.
    excess = np.asarray(target) * config.dt / config.volume_correction
    assert np.abs(excess).max() < 0.05
    assert abs(excess[np.asarray(fluid)].mean()) < 2e-3
    packed = state.x.at[:, 1].multiply(0.8)  # the same particles in 80 % of the height
    fluid = surface.mark_fluid(packed, state.alive, solid, config)
    target = np.asarray(
        surface.volume_correction(packed, state.alive, fluid, solid, config.dt, config)
    )
    interior = np.asarray(
        surface.interior_cells(surface.particle_counts(packed, state.alive, config), solid)
    )
    assert np.all(target >= 0) and np.all(target[~np.asarray(fluid)] == 0)
    # Density 1.25 in the interior: div u = strength (1.25 - 1 - slack) / dt there.
    expected = 0.2 * (0.25 - config.volume_slack) / config.dt
    np.testing.assert_allclose(np.median(target[interior]), expected, rtol=0.1)
    assert np.mean(target[interior] > 0.5 * expected) > 0.9


@pytest.mark.parametrize("reseed_every", [0, 1])
def test_volume_correction_reads_a_one_cell_hole_only_with_reseeding(reseed_every):
    """Reseeding fills holes of one cell, so with it on the correction closes them itself
    (reading each cell's density); without, the averaged density hardly sees one."""
    scene = jaxflip.scenes.tank(
        dim=2, resolution=32, fill_height=0.5, volume_correction=0.2, reseed_every=reseed_every
    )
    config, state = scene.config, scene.state
    cell = np.floor(np.asarray(state.x) / config.dx).astype(int)
    in_hole = np.flatnonzero((cell[:, 0] == 10) & (cell[:, 1] == 8))
    alive = np.asarray(state.alive).copy()
    alive[in_hole[1:]] = False  # one of the cell's 4 particles left: still liquid
    alive = jnp.asarray(alive)
    solid = jnp.zeros(config.shape, bool)
    fluid = surface.mark_fluid(state.x, alive, solid, config)
    target = np.asarray(surface.volume_correction(state.x, alive, fluid, solid, config.dt, config))
    excess = target[10, 8] * config.dt / config.volume_correction
    if reseed_every:
        assert excess < -0.3  # the hole's own density is ~0.6 of nominal: it contracts
    else:
        assert -0.1 < excess <= 0.0


def _zero_levels(scene, shift=0.0):
    """Per column along y, where the liquid SDF crosses zero [cells], the particles raised
    by `shift` cells (linear between the centres either side of the first crossing)."""
    n = scene.config.shape[1]
    x = scene.state.x.at[:, 1].add(shift * scene.config.dx)
    phi = np.asarray(surface.liquid_sdf(x, scene.state.alive, scene.config)) / scene.config.dx
    columns = np.moveaxis(phi, 1, -1).reshape(-1, n)
    levels = []
    for column in columns:
        j = np.flatnonzero((column[:-1] < 0) & (column[1:] >= 0))[0]
        levels.append(j + 0.5 + column[j] / (column[j] - column[j + 1]))
    return np.asarray(levels)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("fraction, top", [(0.0, 8.0), (0.3, 8.5), (0.9, 9.0)])
def test_averaged_sdf_puts_a_flat_surface_where_the_seeded_liquid_ends(dim, fraction, top):
    """A tank filled to 8 + fraction cells: the 2^d seeding keeps whole sub-cells (half a
    cell high), so the liquid ends at `top`. The averaged SDF's zero is there in every
    column, the wall columns included (the walls are mirrors): within 0.08 cells on average
    (measured 0.002-0.069 below it, the interpolation between centres of a curved phi; the
    closest-particle SDF's zero is 0.2-0.6 cells above it)."""
    scene = jaxflip.scenes.tank(
        dim=dim, resolution=16, fill_height=(8 + fraction) / 16, free_surface="ghost"
    )
    levels = _zero_levels(scene)
    assert abs(levels.mean() - top) < 0.08, levels.mean()
    assert np.abs(levels - top).max() < 0.15, np.abs(levels - top).max()


def test_averaged_sdf_surface_moves_with_the_particles():
    """Raising the liquid by s cells raises the averaged SDF's zero by s (no dead zone); the
    closest-particle SDF's zero lags and then jumps (shown, not asserted: its zero rises
    0.15 cells over the first half cell and 0.42 at once near s = 0.55)."""
    scene = jaxflip.scenes.tank(dim=2, resolution=16, fill_height=0.5, free_surface="ghost")
    start = _zero_levels(scene).mean()
    for shift in np.linspace(0.1, 1.0, 10):
        risen = _zero_levels(scene, shift).mean() - start
        assert abs(risen - shift) < 0.05, (shift, risen)


def test_averaged_sdf_gradient_matches_central_differences(rng):
    config = Config(dim=2, shape=(8, 8), dx=0.125, dt=0.01, free_surface="ghost")
    x = jnp.asarray(rng.uniform(0.1, 0.9, size=(40, 2)) * [1.0, 0.5])
    alive = jnp.ones(40, bool).at[3].set(False)
    weights = jnp.asarray(rng.normal(size=(8, 8)))

    def loss(x):
        return jnp.sum(weights * surface.averaged_sdf(x, alive, config))

    direction = jnp.asarray(rng.normal(size=x.shape))
    eps = 1e-6
    numeric = (loss(x + eps * direction) - loss(x - eps * direction)) / (2 * eps)
    analytic = jnp.vdot(jax.grad(loss)(x), direction)
    assert abs(float(analytic)) > 1e-3
    np.testing.assert_allclose(analytic, numeric, rtol=1e-6)


def test_liquid_beside_a_collider_that_pierces_the_ghost_surface_stays_at_rest():
    """A box standing out of a tank at rest (2D 32^2, 2 s, float64). Measured against the
    open cells' mean, the averaged SDF keeps the surface level along the box: max speed
    0.089 sqrt(gH), in the last quarter 0.011 (the particles in the box's 24 %-open cut
    cells sink about a cell at the start). Measured from the cell centres, the box's side of
    the kernel (no particles) read the surface low there: 0.18, and 0.14 at the end. (The
    closest-particle SDF: 0.011 and 0.006.)"""
    from jaxflip import colliders

    box = colliders.Box((0.31, 0.13), (0.68, 0.8))
    scene = jaxflip.scenes.tank(
        dim=2, resolution=32, fill_height=0.47, colliders=(box,), free_surface="ghost"
    )
    step = jaxflip.make_step(scene.config)
    n = round(2.0 / scene.config.dt)
    _, frames = jaxflip.rollout(step, scene.state, scene.params, n, every=n // 8)
    speeds = np.where(np.asarray(frames.alive), np.linalg.norm(np.asarray(frames.v), axis=-1), 0)
    scale = np.sqrt(9.81 * 0.47)
    assert speeds.max() < 0.12 * scale, speeds.max() / scale
    assert speeds[-2:].max() < 0.03 * scale, speeds[-2:].max() / scale


def test_ghost_theta_extrapolates_beyond_an_air_cell_still_inside_the_liquid():
    """A row of two cells, fluid then air. The air cell outside the SDF: theta between the
    centres; inside it but nearer its zero: theta beyond the air centre, the link weaker;
    level with the fluid cell: theta capped at 1 / theta_min (hardly any link)."""
    fluid = jnp.asarray([[True], [False]])
    air = ~fluid
    cases = [(0.3, 0.4, 0.4), (-0.1, 2.0, 1.0), (-0.195, 20.0, 1.0), (-0.5, 1.0, 1.0)]
    for phi_air, beyond, thesis in cases:  # theta with beyond_air (averaged SDF), without
        phi = jnp.asarray([[-0.2], [phi_air]])
        for flag, theta in ((True, beyond), (False, thesis)):
            scale = projection.ghost_fluid_scale(fluid, air, phi, 0.05, beyond_air=flag)[0]
            np.testing.assert_allclose(scale[1, 0], 1.0 / theta, rtol=1e-12, err_msg=str(phi_air))


def test_a_ghost_tank_whose_surface_lies_at_the_cell_centres_starts_at_rest():
    """Filled to 0.5 m + 0.6 dx, the seeding ends the liquid at the top cells' centres,
    where noise puts each centre a little inside or outside the SDF. A cell just inside used
    to be fluid with its surface theta clamped to theta_min, its pressure too high, and the
    liquid ran sideways at the start: 4.1e-2 sqrt(gH) in the first second here (float64),
    2.0e-2 now that such a cell is air."""
    scene = jaxflip.scenes.tank(
        dim=2, resolution=32, fill_height=0.5 + 0.6 / 32, free_surface="ghost"
    )
    assert _max_speed(scene, seconds=1.0) < 0.03 * np.sqrt(9.81 * 0.5)
