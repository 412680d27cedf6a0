"""Velocity extrapolation into the air."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxflip.extrapolate import extrapolate_component


def test_each_layer_reaches_one_face_further():
    values = jnp.zeros((9, 9)).at[4, 4].set(2.0)
    valid = jnp.zeros((9, 9), bool).at[4, 4].set(True)
    fillable = jnp.ones((9, 9), bool)
    for layers in range(4):
        out, ok = extrapolate_component(values, valid, fillable, layers)
        i, j = np.nonzero(np.asarray(ok))
        # Manhattan ball of radius `layers` around the seed.
        assert np.max(np.abs(i - 4) + np.abs(j - 4)) == layers
        assert ok.sum() == 2 * layers * (layers + 1) + 1
        np.testing.assert_allclose(np.asarray(out)[np.asarray(ok)], 2.0)


@pytest.mark.parametrize("shape", [(8, 7), (6, 5, 7)])
def test_valid_faces_keep_their_values_and_fill_is_a_neighbour_mean(shape, rng):
    values = jnp.asarray(rng.normal(size=shape))
    valid = jnp.asarray(rng.uniform(size=shape) < 0.3)
    out, ok = extrapolate_component(values, valid, jnp.ones(shape, bool), 1)
    np.testing.assert_array_equal(
        np.asarray(out)[np.asarray(valid)], np.asarray(values)[np.asarray(valid)]
    )
    filled = np.argwhere(np.asarray(ok) & ~np.asarray(valid))
    index = tuple(filled[0])
    neighbours = []
    for axis in range(len(shape)):
        for step in (-1, 1):
            n = list(index)
            n[axis] += step
            if 0 <= n[axis] < shape[axis] and bool(valid[tuple(n)]):
                neighbours.append(float(values[tuple(n)]))
    np.testing.assert_allclose(float(out[index]), np.mean(neighbours))


def test_unfillable_faces_stay_untouched():
    values = jnp.ones((5, 5))
    valid = jnp.zeros((5, 5), bool).at[2, 2].set(True)
    fillable = jnp.ones((5, 5), bool).at[2, 3].set(False)
    out, ok = extrapolate_component(values * 0 + values.at[2, 3].set(7.0), valid, fillable, 2)
    assert not bool(ok[2, 3]) and float(out[2, 3]) == 7.0


@pytest.mark.parametrize("odd", [np.nan, np.inf])
def test_a_non_finite_value_on_a_face_that_is_not_valid_spreads_nowhere(odd):
    # The odd face is not fillable either, so it keeps its value while its neighbours fill.
    values = jnp.zeros((6, 6)).at[2, 3].set(1.0).at[2, 2].set(odd)
    valid = jnp.zeros((6, 6), bool).at[2, 3].set(True)
    fillable = jnp.ones((6, 6), bool).at[2, 2].set(False)
    for op_by_op in (False, True):  # the layer loop compiled, and evaluated op by op
        with jax.disable_jit(op_by_op):
            out, ok = extrapolate_component(values, valid, fillable, 2)
        filled = np.asarray(ok) & ~np.asarray(valid)
        # The Manhattan ball of radius 2 round [2, 3] (13 faces), less its centre, the odd
        # face and [2, 1], which only the odd face would have reached.
        assert filled.sum() == 10 and not ok[2, 2] and not ok[2, 1]
        np.testing.assert_array_equal(np.asarray(out)[filled], 1.0)
