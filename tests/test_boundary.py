"""Solid faces, boundary enforcement and the velocity limit."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxflip
from jaxflip import boundary, colliders, grid
from jaxflip.config import Config


@pytest.mark.parametrize("dim", [2, 3])
def test_domain_walls_are_solid_faces(dim):
    config = Config(dim=dim, shape=(4, 5, 6)[:dim], dx=0.1, dt=0.01)
    faces = boundary.solid_faces(np.zeros(config.shape, bool), config)
    for axis, s in enumerate(faces):
        assert s.shape == grid.face_shape(config.shape, axis)
        assert np.all(np.take(s, 0, axis=axis)) and np.all(np.take(s, -1, axis=axis))
        assert not np.any(np.take(s, range(1, config.shape[axis]), axis=axis))


def test_a_solid_cell_makes_its_faces_solid():
    config = Config(dim=2, shape=(5, 5), dx=0.1, dt=0.01)
    solid = np.zeros((5, 5), bool)
    solid[2, 3] = True
    fx, fy = boundary.solid_faces(solid, config)
    assert fx[2, 3] and fx[3, 3] and fy[2, 3] and fy[2, 4]
    assert not fx[1, 3] and not fy[2, 2]


def test_enforce_boundary_zeroes_normal_velocity_on_solid_faces():
    config = Config(dim=2, shape=(4, 4), dx=0.1, dt=0.01)
    faces = boundary.solid_faces(np.zeros(config.shape, bool), config)
    u = tuple(jnp.ones(grid.face_shape(config.shape, a)) for a in range(2))
    out = boundary.enforce_boundary(u, faces)
    for c, s in zip(out, faces):
        assert np.all(np.asarray(c)[s] == 0) and np.all(np.asarray(c)[~s] == 1)


def test_velocity_limit_clamps_each_face():
    u = (jnp.asarray([-5.0, 0.5, 7.0]),)
    (out,) = boundary.limit_velocity(u, 2.0)
    np.testing.assert_allclose(out, [-2.0, 0.5, 2.0])


def test_face_fractions_of_a_tilted_plane_follow_the_cut_length():
    """2D: a face (a vertical or horizontal segment) cut by a straight line is open over the
    part above it; the sampled fraction is exact for a straight cut."""
    config = Config(dim=2, shape=(16, 16), dx=1 / 16, dt=0.01)
    plane = colliders.HalfSpace((-0.3, 1.0), 0.4)  # solid below y = 0.4 + 0.3 x (normalised)
    config = config.replace(colliders=(plane,))
    fractions = boundary.collider_face_fractions(config)
    k = boundary.FACE_SAMPLES[2]
    for axis, fraction in enumerate(fractions):
        centres = grid.face_centres(config, axis)
        t = (np.arange(64 * k) + 0.5) / (64 * k) - 0.5  # fine samples along the face
        along = 1 - axis  # a face normal to x extends along y, and vice versa
        points = centres[..., None, :].repeat(len(t), axis=-2)
        points[..., along] += t * config.dx
        exact = np.mean(colliders.evaluate((plane,), points) > 0, axis=-1)
        cut = (exact > 0) & (exact < 1)
        assert cut.sum() >= 4
        error = np.abs(fraction - exact)
        rounded = (fraction == 0) & (exact < boundary.MIN_FACE_FRACTION + 1 / (64 * k))
        assert np.max(np.where(rounded, 0.0, error)) <= 1 / (64 * k) + 1e-9
        assert np.all((fraction == 0) | (fraction >= boundary.MIN_FACE_FRACTION))


@pytest.mark.parametrize("dim", [2, 3])
def test_a_grid_aligned_box_closes_exactly_its_faces(dim):
    """A box whose faces lie on grid lines: fractional faces are exactly the binary ones."""
    config = Config(dim=dim, shape=(8,) * dim, dx=0.125, dt=0.01)
    box = colliders.Box((0.25,) * dim, (0.625,) * dim)
    fractional = boundary.make_geometry(config.replace(colliders=(box,)))
    binary = boundary.make_geometry(config.replace(colliders=(box,), collider_faces="binary"))
    inside = np.zeros(config.shape, bool)
    inside[(slice(2, 5),) * dim] = True
    np.testing.assert_array_equal(binary.solid, inside)
    np.testing.assert_array_equal(fractional.solid, inside)
    for w_frac, w_bin, s in zip(fractional.face_weight, binary.face_weight, binary.solid_face):
        np.testing.assert_array_equal(w_frac, w_bin)
        np.testing.assert_array_equal(w_bin == 0, s)
    explicit = boundary.make_geometry(config, solid=inside)
    for a, b in zip(explicit.face_weight, binary.face_weight):
        np.testing.assert_array_equal(a, b)
    step = jaxflip.make_step(config, solid=inside)  # extra solid cells, the old way
    np.testing.assert_array_equal(step.solid, inside)
    with pytest.raises(ValueError, match=r"solid must have shape"):
        jaxflip.make_step(config, solid=inside[:-1])
    assert not fractional.cut.any()


def test_geometry_marks_cut_cells_and_keeps_the_walls_closed():
    config = Config(dim=2, shape=(16, 16), dx=1 / 16, dt=0.01)
    config = config.replace(colliders=(colliders.Sphere((0.5, 0.5), 0.2),))
    geometry = boundary.make_geometry(config)
    centres = grid.cell_centres(config)
    inside = np.linalg.norm(centres - 0.5, axis=-1) < 0.2
    np.testing.assert_array_equal(geometry.cut | geometry.solid, inside)
    assert geometry.cut.any() and geometry.solid.any()
    for axis, w in enumerate(geometry.face_weight):
        assert np.all(np.take(w, 0, axis=axis) == 0) and np.all(np.take(w, -1, axis=axis) == 0)
        assert np.any((w > 0) & (w < 1))
    # A cut cell sharing an open face with a fluid cell is wetted; the others are not.
    cut = np.argwhere(geometry.cut)
    i, j = cut[np.argmin(cut[:, 1])]  # the lowest cut cell
    fluid = jnp.zeros(config.shape, bool).at[i, j - 1].set(True)  # just below it
    wet = np.asarray(boundary.wet_cut_cells(fluid, jnp.asarray(geometry.cut), geometry.face_weight))
    assert wet[i, j - 1] and wet[i, j]
    assert wet.sum() == 1 + np.sum(geometry.cut & _neighbours(np.asarray(fluid)))


def _neighbours(mask):
    mask = np.asarray(mask)
    out = np.zeros_like(mask)
    out[1:] |= mask[:-1]
    out[:-1] |= mask[1:]
    out[:, 1:] |= mask[:, :-1]
    out[:, :-1] |= mask[:, 1:]
    return out


@pytest.mark.parametrize("dim", [2, 3])
def test_open_cell_fraction_is_the_part_of_each_cell_outside_the_colliders(dim):
    """A box whose faces cut cells at 0.24 and 0.92 of their width along x, 0.3 along y."""
    low, high = (2.08, 1.0, 1.0)[:dim], (5.76, 3.3, 3.0)[:dim]
    box = colliders.Box(tuple(v / 8 for v in low), tuple(v / 8 for v in high))
    config = Config(dim=dim, shape=(8,) * dim, dx=0.125, dt=0.01, colliders=(box,))
    open_part = boundary.open_cell_fraction(config)
    inside = (3, 2, 2)[:dim]
    assert open_part[inside] == pytest.approx(0.0, abs=1e-9)
    assert open_part[(0,) * dim] == pytest.approx(1.0)
    row = (slice(None), 2, 2)[:dim]
    np.testing.assert_allclose(open_part[row][[2, 5]], [0.08, 0.24], atol=0.01)
    column = (3, slice(None), 2)[:dim]
    np.testing.assert_allclose(open_part[column][3], 0.7, atol=0.01)
    no_colliders = Config(dim=dim, shape=(8,) * dim, dx=0.125, dt=0.01)
    assert np.all(boundary.open_cell_fraction(no_colliders) == 1.0)
