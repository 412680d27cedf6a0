"""Solid faces, boundary enforcement and the velocity limit."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxflip import boundary, grid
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
