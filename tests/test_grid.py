"""The MAC layout and the hat kernel."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxflip import grid
from jaxflip.config import Config


@pytest.mark.parametrize("dim", [2, 3])
def test_face_shapes_have_one_more_face_along_their_axis(dim):
    shape = (5, 6, 7)[:dim]
    for axis in range(dim):
        expected = list(shape)
        expected[axis] += 1
        assert grid.face_shape(shape, axis) == tuple(expected)


@pytest.mark.parametrize("dim", [2, 3])
def test_hat_weights_sum_to_one_and_are_nonnegative(dim, rng):
    config = Config(dim=dim, shape=(6, 7, 8)[:dim], dx=0.1, dt=0.01)
    x = rng.uniform(0, 1, size=(500, dim)) * np.asarray(config.domain_size)
    for axis in range(dim):
        weight = np.stack(grid.face_stencil(jnp.asarray(x), config, axis).weight)
        np.testing.assert_allclose(np.sum(weight, axis=0), 1.0, atol=1e-12)
        assert np.all(weight >= 0)
    weight = np.stack(grid.cell_stencil(jnp.asarray(x), config).weight)
    np.testing.assert_allclose(np.sum(weight, axis=0), 1.0, atol=1e-12)


def test_stencil_indices_address_the_nodes_around_the_point():
    config = Config(dim=2, shape=(4, 5), dx=0.5, dt=0.01)
    # x-faces sit at (i dx, (j + 1/2) dx); the point (0.6, 0.8) is between i=1,2 and j=1,2.
    stencil = grid.face_stencil(jnp.asarray([[0.6, 0.8]]), config, axis=0)
    lattice = grid.face_shape(config.shape, 0)
    nodes = {
        np.unravel_index(int(i[0]), lattice): float(w[0])
        for i, w in zip(stencil.index, stencil.weight)
    }
    np.testing.assert_allclose(nodes[(1, 1)], (1 - 0.2) * (1 - 0.1))
    np.testing.assert_allclose(nodes[(2, 2)], 0.2 * 0.1)


def test_cell_index_of_points():
    config = Config(dim=3, shape=(4, 5, 6), dx=0.25, dt=0.01)
    x = jnp.asarray([[0.1, 0.3, 0.6], [0.99, 1.2, 1.49]])
    flat = np.asarray(grid.cell_index(x, config))
    assert [np.unravel_index(i, config.shape) for i in flat] == [(0, 1, 2), (3, 4, 5)]


@pytest.mark.parametrize("dim", [2, 3])
def test_scatter_equals_a_direct_scatter_add_and_gather_is_its_transpose(dim, rng):
    config = Config(dim=dim, shape=(5, 6, 7)[:dim], dx=0.2, dt=0.01)
    x = jnp.asarray(rng.uniform(-0.1, 1.5, size=(300, dim)))
    values = jnp.asarray(rng.normal(size=(300, 2)))
    stencil = grid.face_stencil(x, config, dim - 1)
    direct = jnp.zeros((stencil.n_nodes, 2))
    for index, weight in zip(stencil.index, stencil.weight):
        direct = direct.at[index].add(weight[:, None] * values)
    splat = grid.scatter(values, stencil)
    np.testing.assert_allclose(splat, direct, rtol=1e-12, atol=1e-12)
    field = jnp.asarray(rng.normal(size=(stencil.n_nodes,)))
    # <scatter(v), f> == <v, gather(f)>: the two transfers are adjoint.
    lhs = jnp.sum(grid.scatter(values[:, 0], stencil) * field)
    rhs = jnp.sum(values[:, 0] * grid.gather(field, stencil))
    np.testing.assert_allclose(lhs, rhs, rtol=1e-12)
