"""Collider signed distance fields: values, signs, 2D slices, CSG, sampled fields, checks."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxflip import colliders as C
from jaxflip.config import Config


def _eval(collider, x):
    return np.asarray(collider.sdf(jnp.asarray(x)))


SHAPES_3D = [
    C.ground(0.3, 3),
    C.HalfSpace((1.0, 2.0, -0.5), 0.2),
    C.Box((0.2, 0.1, 0.3), (0.6, 0.5, 0.7)),
    C.Sphere((0.5, 0.4, 0.5), 0.25),
    C.Cylinder((0.5, 0.1, 0.4), 0.2, 0.5),
    C.Capsule((0.2, 0.2, 0.3), (0.8, 0.6, 0.5), 0.1),
    C.Prism(((0.2, 0.0), (0.7, 0.1), (0.5, 0.6), (0.4, 0.3)), axis=2, low=0.2, high=0.8),
    C.Prism(((0.0, 0.2), (0.5, 0.1), (0.4, 0.9)), axis=0, low=0.3, high=0.6),
    C.Revolved((0.5, 0.0, 0.5), ((0.3, 0.1), (0.2, 0.5), (0.25, 0.5), (0.0, 0.8))),
]


@pytest.mark.parametrize("shape", SHAPES_3D, ids=lambda s: type(s).__name__)
def test_sdfs_are_1_lipschitz_with_unit_gradients_and_exact_near_the_surface(shape, rng):
    x = jnp.asarray(rng.uniform(-0.2, 1.2, size=(4000, 3)))
    phi, grad = C.sdf_and_gradient((shape,), x)
    phi, grad = np.asarray(phi), np.asarray(grad)
    assert np.all(np.isfinite(grad))
    # |grad phi| = 1 almost everywhere (exact SDFs), so moving by phi along -grad lands on
    # the surface: the value there is ~0 for points close to it.
    np.testing.assert_allclose(np.linalg.norm(grad, axis=1), 1.0, atol=1e-9)
    near = np.abs(phi) < 0.05
    assert near.sum() > 50
    foot = np.asarray(x)[near] - phi[near, None] * grad[near]
    np.testing.assert_allclose(_eval(shape, foot), 0.0, atol=1e-9)
    # 1-Lipschitz: |phi(a) - phi(b)| <= |a - b|.
    a, b = np.asarray(x[:2000]), np.asarray(x[2000:])
    assert np.all(np.abs(phi[:2000] - phi[2000:]) <= np.linalg.norm(a - b, axis=1) + 1e-12)


def test_known_values():
    box = C.Box((0.0, 0.0), (1.0, 2.0))
    np.testing.assert_allclose(
        _eval(box, [[0.5, 1.0], [2.0, 1.0], [2.0, 3.0], [0.1, 1.0]]), [-0.5, 1.0, 2**0.5, -0.1]
    )
    cylinder = C.Cylinder((0.0, 0.0, 0.0), 1.0, 2.0)
    np.testing.assert_allclose(
        _eval(cylinder, [[0, 1, 0], [2, 1, 0], [0, 3, 0], [2, 3, 0]]), [-1, 1, 1, 2**0.5]
    )
    plane = C.ground(0.25, 2)
    np.testing.assert_allclose(_eval(plane, [[0.3, 0.0], [0.9, 1.0]]), [-0.25, 0.75])
    slope = C.HeightField(2, 0.1, (0.5,))
    np.testing.assert_allclose(_eval(slope, [[0.0, 1.1]]), [1.0 / np.sqrt(1.25)])
    # A cylinder is the solid of revolution of a rectangle.
    revolved = C.Revolved((0.0, 0.0, 0.0), ((1.0, 0.0), (1.0, 2.0)))
    pts = np.random.default_rng(1).uniform(-3, 3, size=(300, 3))
    np.testing.assert_allclose(_eval(revolved, pts), _eval(cylinder, pts), atol=1e-12)


@pytest.mark.parametrize(
    "flat, deep",
    [
        (C.Box((0.2, 0.1), (0.6, 0.5)), C.Box((0.2, 0.1, 0.0), (0.6, 0.5, 1.0))),
        (C.Sphere((0.5, 0.4), 0.25), C.Sphere((0.5, 0.4, 0.6), 0.25)),
        (C.Cylinder((0.5, 0.1), 0.2, 0.5), C.Cylinder((0.5, 0.1, 0.6), 0.2, 0.5)),
        (
            C.Revolved((0.5, 0.0), ((0.3, 0.1), (0.0, 0.8))),
            C.Revolved((0.5, 0.0, 0.6), ((0.3, 0.1), (0.0, 0.8))),
        ),
        (
            C.Prism(((0.2, 0.0), (0.7, 0.1), (0.5, 0.6))),
            C.Prism(((0.2, 0.0), (0.7, 0.1), (0.5, 0.6)), axis=2, low=-1.0, high=2.0),
        ),
        (
            C.HeightField(2, 0.1, (0.3,), bump_amplitude=0.05, bump_wavelength=0.3),
            C.HeightField(3, 0.1, (0.3, 0.0), bump_amplitude=0.05, bump_wavelength=0.3),
        ),
    ],
    ids=lambda c: type(c).__name__,
)
def test_a_2d_collider_is_the_mid_slice_of_the_3d_one(flat, deep, rng):
    xy = rng.uniform(-0.2, 1.2, size=(1000, 2))
    # (z = 0.6: a crest line of the height field's cos(2 pi z / 0.3) bumps)
    xyz = np.concatenate([xy, np.full((1000, 1), 0.6)], axis=1)
    np.testing.assert_allclose(_eval(flat, xy), _eval(deep, xyz), atol=1e-12)


def test_csg_union_intersection_difference(rng):
    a, b = C.Sphere((0.4, 0.5), 0.2), C.Box((0.5, 0.3), (0.9, 0.7))
    x = rng.uniform(0, 1, size=(2000, 2))
    pa, pb = _eval(a, x), _eval(b, x)
    np.testing.assert_allclose(_eval(C.Union((a, b)), x), np.minimum(pa, pb))
    np.testing.assert_allclose(_eval(C.Intersection((a, b)), x), np.maximum(pa, pb))
    np.testing.assert_allclose(_eval(C.Difference(a, b), x), np.maximum(pa, -pb))
    assert C.union(a) is a
    inside = (pa < 0) | (pb < 0)
    np.testing.assert_array_equal(C.evaluate((a, b), x) < 0, inside)


def test_grid_sdf_interpolates_a_linear_field_exactly_and_extends_outside(rng):
    nodes = np.stack(np.meshgrid(*[np.arange(6) * 0.1] * 3, indexing="ij"), axis=-1)
    field = C.GridSDF(nodes[..., 1] - 0.23, (0.0, 0.0, 0.0), 0.1)
    plane = C.ground(0.23, 3)
    x = rng.uniform(0, 0.5, size=(500, 3))
    np.testing.assert_allclose(_eval(field, x), _eval(plane, x), atol=1e-12)
    # Outside the box: value at the nearest box point plus the distance to the box.
    np.testing.assert_allclose(_eval(field, [[0.2, 0.3, 0.9]]), [0.07 + 0.4], atol=1e-12)
    assert np.all(np.isfinite(C.sdf_and_normal((field,), jnp.asarray(x))[1]))


def test_grid_sdf_hashes_by_content_and_is_frozen():
    values = np.random.default_rng(0).normal(size=(4, 5))
    a = C.GridSDF(values, (0.0, 0.0), 0.1)
    b = C.GridSDF(values.copy(), (0.0, 0.0), 0.1)
    c = C.GridSDF(values + 1e-9, (0.0, 0.0), 0.1)
    assert a == b and hash(a) == hash(b) and a != c
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.spacing = 0.2
    with pytest.raises(ValueError):
        a.values[0, 0] = 1.0  # read-only
    config = Config(dim=2, shape=(8, 8), dx=0.1, dt=0.01, colliders=(a,))
    same = Config(dim=2, shape=(8, 8), dx=0.1, dt=0.01, colliders=(b,))
    assert config == same and hash(config) == hash(same)
    assert "digest" in repr(a)


def test_normals_and_their_gradients_are_finite_at_kinks_and_centres():
    shapes = (C.Sphere((0.5, 0.5), 0.2), C.Box((0.1, 0.1), (0.3, 0.3)))
    x = jnp.asarray([[0.5, 0.5], [0.2, 0.2], [0.3, 0.3], [0.5, 0.8]])

    def total(points):
        phi, normal = C.sdf_and_normal(shapes, points)
        return jnp.sum(phi) + jnp.sum(normal**2)

    assert np.all(np.isfinite(jax.grad(total)(x)))
    assert np.all(np.isfinite(jax.jacfwd(lambda p: C.sdf_and_normal(shapes, p)[1])(x)))


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: C.Sphere((0.5, 0.5), -0.1), r"Sphere.radius must be > 0.0, got -0.1"),
        (lambda: C.Box((0.0, 0.0), (1.0, 0.0)), r"Box.high\[1\] must be > Box.low\[1\]=0.0"),
        (lambda: C.Box((0.0, 0.0), (1.0, 1.0, 1.0)), r"Box.high must have 2 entries"),
        (lambda: C.HalfSpace((0.0, 0.0), 1.0), r"HalfSpace.normal must be non-zero"),
        (lambda: C.Cylinder((0.5, np.nan), 0.1, 1.0), r"Cylinder.base\[1\] must be finite"),
        (lambda: C.HeightField(3, 0.0, (0.1,)), r"HeightField.slope must have dim - 1 = 2"),
        (lambda: C.Prism(((0, 0), (1, 0), (2, 0))), r"Prism.polygon must enclose a non-zero"),
        (lambda: C.Prism(((0, 0), (1, 0), (1, 1)), low=0.0), r"Prism.low and Prism.high"),
        (lambda: C.Revolved((0, 0), ((-0.1, 0), (0, 1))), r"profile\[0\]\[0\] \(a radius\)"),
        (lambda: C.Union(()), r"Union.children must hold at least one collider"),
        (
            lambda: C.Union((C.Sphere((0, 0), 1.0), C.Sphere((0, 0, 0), 1.0))),
            r"mix dimensions \[2, 3\]",
        ),
        (lambda: C.GridSDF(np.zeros((1, 4)), (0, 0), 0.1), r"GridSDF.values must be a 2D or 3D"),
        (
            lambda: Config(dim=2, shape=(8, 8), dx=0.1, dt=0.01, colliders=(C.ground(0.1, 3),)),
            r"colliders\[0\] is 3-dimensional but dim=2",
        ),
        (
            lambda: Config(dim=2, shape=(8, 8), dx=0.1, dt=0.01, colliders=("box",)),
            r"colliders\[0\] must be a jaxflip.colliders.Collider, got str",
        ),
        (
            lambda: Config(dim=2, shape=(8, 8), dx=0.1, dt=0.01, collider_margin=0.7),
            r"collider_margin must be <= 0.5, got 0.7",
        ),
        (
            lambda: Config(dim=2, shape=(8, 8), dx=0.1, dt=0.01, collider_faces="smooth"),
            r"collider_faces must be one of \('fractional', 'binary'\)",
        ),
    ],
)
def test_bad_colliders_raise_value_errors_naming_the_field(make, match):
    with pytest.raises(ValueError, match=match):
        make()
