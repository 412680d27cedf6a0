"""Scene builders: grid sizing, seeding, colours, determinism."""

import jax
import numpy as np
import pytest

import jaxflip
from jaxflip import seeding
from jaxflip.state import FOAM_RED_THRESHOLD


def test_grid_follows_resolution_and_domain_size():
    scene = jaxflip.scenes.dam_break(
        dim=2, resolution=40, domain_size=(2.0, 1.0), column_size=(0.5, 0.5)
    )
    assert scene.config.dx == pytest.approx(0.05)
    assert scene.config.shape == (40, 20)
    scene3 = jaxflip.scenes.dam_break(
        dim=3, resolution=10, domain_size=(1.0, 0.62, 0.5), column_size=(0.4, 0.6, 0.2)
    )
    assert scene3.config.shape == (10, 6, 5)  # round(0.62 / 0.1) = 6


@pytest.mark.parametrize("dim", [2, 3])
def test_column_is_filled_with_2_to_the_d_particles_per_cell(dim):
    column = (0.4, 0.6, 0.3)[:dim]
    scene = jaxflip.scenes.dam_break(dim=dim, resolution=10, column_size=column)
    x = np.asarray(scene.state.x)
    cells = np.prod([round(c / scene.config.dx) for c in column])
    assert x.shape == (cells * 2**dim, dim)
    assert np.all(x >= 0) and np.all(x < np.asarray(column))
    # Stratified jitter: every sub-cell of size dx/2 holds exactly one particle.
    sub = np.floor(x / (scene.config.dx / 2)).astype(int)
    assert len(np.unique(sub, axis=0)) == len(x)
    assert np.all(np.asarray(scene.state.v) == 0) and bool(np.all(scene.state.alive))


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("top_fraction", [0.3, 0.6, 0.8])
def test_a_cut_row_of_cells_is_filled_alike_and_nothing_lies_outside(dim, top_fraction):
    """A region whose edge cuts a row of cells fills every cell of the row with the same
    number of particles (the sub-cells whose centres are inside), so a tank's surface is
    flat; every particle still lies inside the region."""
    dx, cells = 0.1, 6
    height = (cells + top_fraction) * dx
    high = np.array([1.0, height, 0.5][:dim])
    inside = seeding.in_box(np.zeros(dim), high)
    x = seeding.seed_region(inside, np.zeros(dim), high, dx, 2**dim, jax.random.PRNGKey(7))
    assert np.all(inside(x))
    per_cell = np.zeros(np.ceil(high / dx - 1e-9).astype(int), int)
    np.add.at(per_cell, tuple(np.floor(x / dx).astype(int).T), 1)
    top = per_cell[:, cells]
    sub_rows_inside = 1 if top_fraction < 0.75 else 2  # sub-cell centres at 0.25, 0.75 dx
    assert np.all(top == sub_rows_inside * 2 ** (dim - 1))
    assert np.all(per_cell[:, :cells] == 2**dim)
    # The jitter is kept where it fits: the top row's particles are not all at one height.
    y_top = x[np.floor(x[:, 1] / dx).astype(int) == cells, 1]
    assert np.ptp(y_top) > 0.1 * dx


def test_seeding_is_deterministic_per_seed():
    a = jaxflip.scenes.dam_break(dim=2, resolution=16, seed=3)
    b = jaxflip.scenes.dam_break(dim=2, resolution=16, seed=3)
    c = jaxflip.scenes.dam_break(dim=2, resolution=16, seed=4)
    np.testing.assert_array_equal(a.state.x, b.state.x)
    assert not np.array_equal(np.asarray(a.state.x), np.asarray(c.state.x))


def test_particles_per_cell_and_capacity():
    scene = jaxflip.scenes.dam_break(dim=2, resolution=10, particles_per_cell=9, capacity=2000)
    assert scene.state.x.shape[0] == 2000
    assert scene.n_particles == 4 * 6 * 9
    assert not np.any(np.asarray(scene.state.alive)[scene.n_particles :])


@pytest.mark.parametrize("name", sorted(jaxflip.scenes.SCENES))
def test_every_scene_holds_its_liquid_to_the_density_it_was_seeded_with(name):
    """The seeded particles per cell are the nominal density of the config, which the volume
    correction and the reseeding hold the liquid to: the config had kept 2^d whatever the
    scene was seeded with, and at 16 per cell the corrected liquid grew fourfold."""
    for dim, ppc in ((2, 9), (3, 27)):
        scene = jaxflip.scenes.SCENES[name](dim=dim, resolution=16, particles_per_cell=ppc)
        assert scene.config.particles_per_cell == ppc
        assert scene.config.reseed_min == (ppc + 1) // 2 and scene.config.reseed_max == 2 * ppc
    assert jaxflip.scenes.SCENES[name](dim=2, resolution=16).config.particles_per_cell == 4


def test_the_volume_correction_keeps_a_densely_seeded_slosh_at_its_density():
    """16 particles per cell in 2D, corrected: the bulk volume stays within a few per cent
    over 1.5 s (with the config at the default 4 per cell it had ended at +297 %)."""
    import math

    from jaxflip import analysis

    scene = jaxflip.scenes.dam_break(
        dim=2, resolution=32, particles_per_cell=16, volume_correction=0.2
    )
    step = jaxflip.make_step(scene.config)
    n_steps = math.ceil(1.5 / scene.config.dt)
    state = scene.state
    start = float(analysis.bulk_volume(state.x, state.alive, scene.config))
    state, _ = jaxflip.rollout(step, state, scene.params, n_steps=n_steps, every=n_steps)
    end = float(analysis.bulk_volume(state.x, state.alive, scene.config))
    assert abs(end / start - 1) < 0.05


def test_foam_layer_is_the_top_of_the_column():
    scene = jaxflip.scenes.dam_break(dim=2, resolution=20)
    foam = np.asarray(scene.state.colour)[:, 0] >= FOAM_RED_THRESHOLD
    y = np.asarray(scene.state.x)[:, 1]
    assert y[foam].min() > 0.8 * 0.6 >= y[~foam].max()
    assert 0.1 < foam.mean() < 0.3


def test_params_carry_every_knob_with_the_documented_defaults():
    params = jaxflip.scenes.dam_break(dim=3, resolution=8).params
    assert params.gravity.tolist() == pytest.approx([0.0, -9.81, 0.0])
    assert params.group_accel.shape == (2, 3) and not np.any(np.asarray(params.group_accel))
    assert float(params.flip_ratio) == pytest.approx(0.95)
    assert float(params.collision_damping) == pytest.approx(0.7)


def test_options_reach_config_and_params():
    scene = jaxflip.scenes.dam_break(
        dim=2, resolution=16, cg_tol=1e-8, flip_ratio=0.5, extrapolation_layers=3, dt=0.002
    )
    assert scene.config.cg_tol == 1e-8 and scene.config.extrapolation_layers == 3
    assert scene.config.dt == 0.002 and float(scene.params.flip_ratio) == 0.5


def test_default_dt_divides_a_frame_and_respects_cfl():
    scene = jaxflip.scenes.dam_break(dim=2, resolution=64)
    dt = scene.config.dt
    frames = (1 / 60) / dt
    assert frames == pytest.approx(round(frames))
    assert dt * np.sqrt(2 * 9.81 * 0.6) <= scene.config.dx * scene.config.cfl
