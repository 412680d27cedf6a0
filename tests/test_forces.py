"""Colour-group accelerations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxflip import forces
from jaxflip.state import FOAM_COLOUR, WATER_COLOUR, make_params


@pytest.mark.parametrize("dim", [2, 3])
def test_sharp_groups_give_each_colour_its_own_acceleration(dim):
    accel = np.arange(2 * dim, dtype=float).reshape(2, dim)
    params = make_params(dim, group_accel=accel, group_sharpness=200.0)
    colour = jnp.asarray([WATER_COLOUR, FOAM_COLOUR, WATER_COLOUR])
    a = forces.accelerations(colour, params)
    gravity = np.asarray(params.gravity)
    np.testing.assert_allclose(a, gravity + accel[[0, 1, 0]], atol=1e-9)
    assert gravity[1] == pytest.approx(-9.81) and np.count_nonzero(gravity) == 1


def test_group_weights_sum_to_one_and_soften_with_low_sharpness():
    colour = jnp.asarray([[0.65, 0.65, 1.0]])  # half-way between water and foam
    soft = forces.group_weights(colour, make_params(2, group_sharpness=0.0))
    np.testing.assert_allclose(soft, [[0.5, 0.5]])
    for sharpness in (1.0, 10.0, 100.0):
        w = forces.group_weights(colour, make_params(2, group_sharpness=sharpness))
        np.testing.assert_allclose(np.sum(w), 1.0)


def test_gradients_reach_group_accel_and_colour():
    params = make_params(2, group_sharpness=5.0)
    colour = jnp.asarray([[0.6, 0.6, 1.0]])

    def loss(accel, c):
        return jnp.sum(forces.accelerations(c, params.replace(group_accel=accel))[:, 0])

    accel = jnp.asarray([[1.0, 0.0], [3.0, 0.0]])
    g_accel, g_colour = jax.grad(loss, argnums=(0, 1))(accel, colour)
    assert np.all(np.asarray(g_accel[:, 0]) > 0)
    assert np.all(np.isfinite(g_colour)) and np.any(np.asarray(g_colour) != 0)


def test_dead_particles_are_not_accelerated():
    params = make_params(2)
    v = jnp.zeros((2, 2))
    out = forces.apply_forces(
        v, jnp.asarray([WATER_COLOUR] * 2), jnp.asarray([True, False]), params, 0.1
    )
    np.testing.assert_allclose(out, [[0.0, -0.981], [0.0, 0.0]])


def test_liveliness_is_off_by_default_and_acts_only_on_surface_particles():
    import jaxflip
    from jaxflip import surface

    scene = jaxflip.scenes.tank(dim=2, resolution=16, fill_height=0.5)
    params = scene.params
    assert float(params.liveliness_amplitude) == 0.0
    x, v, alive = scene.state.x, scene.state.v, scene.state.alive
    solid = jnp.zeros(scene.config.shape, bool)
    fluid = surface.mark_fluid(x, alive, solid, scene.config)
    top = forces.surface_particles(x, alive, fluid, solid, scene.config)
    y = np.asarray(x)[:, 1]
    # The surface particles are those in the top fluid row (y in [7/16, 8/16)).
    np.testing.assert_array_equal(np.asarray(top), y >= 7 / 16)
    off = forces.apply_liveliness(v, x, top, 0.3, params, 0.01)
    np.testing.assert_array_equal(np.asarray(off), np.asarray(v))
    on = forces.apply_liveliness(v, x, top, 0.3, params.replace(liveliness_amplitude=2.0), 0.01)
    kick = np.asarray(on - v)
    assert np.all(kick[:, 0] == 0) and np.all(kick[~np.asarray(top)] == 0)
    assert np.any(kick[np.asarray(top), 1] > 0) and np.any(kick[np.asarray(top), 1] < 0)
    assert np.all(np.abs(kick[:, 1]) <= 2.0 * 0.01 + 1e-12)  # |pattern| <= 1


@pytest.mark.parametrize("dim", [2, 3])
def test_liveliness_gradients_match_finite_differences(dim, rng):
    params = make_params(
        dim, liveliness_amplitude=1.5, liveliness_frequency=3.0, liveliness_phase=0.4,
        liveliness_noise=0.3,
    )  # fmt: skip
    x = jnp.asarray(rng.uniform(0, 1, size=(200, dim)))
    w = jnp.asarray(rng.normal(size=200))

    def loss(p):
        return jnp.sum(w * p.liveliness_amplitude * forces.liveliness(x, 0.7, p))

    grad = jax.grad(loss)(params)
    for name in ("liveliness_amplitude", "liveliness_frequency", "liveliness_phase",
                 "liveliness_noise", "gravity"):  # fmt: skip
        leaf = getattr(params, name)
        analytic = np.asarray(getattr(grad, name))
        assert np.all(np.isfinite(analytic)) and np.any(analytic != 0), name
        for index in np.ndindex(leaf.shape):
            if name == "gravity" and index[0] != 1:
                continue  # only |g| enters (through the wave speed)
            eps = 1e-6
            bump = jnp.zeros(leaf.shape).at[index].set(eps)
            plus = loss(params.replace(**{name: leaf + bump}))
            minus = loss(params.replace(**{name: leaf - bump}))
            np.testing.assert_allclose(analytic[index], (plus - minus) / (2 * eps), rtol=1e-6)


@pytest.mark.parametrize(
    "name, value, match",
    [
        ("liveliness_amplitude", -1.0, r"liveliness_amplitude must be >= 0.0, got"),
        ("liveliness_frequency", 0.0, r"liveliness_frequency must be > 0.0, got"),
        ("liveliness_noise", 1.5, r"liveliness_noise must be <= 1.0, got"),
        ("liveliness_phase", np.nan, r"liveliness_phase must be finite"),
    ],
)
def test_bad_liveliness_params(name, value, match):
    with pytest.raises(ValueError, match=match):
        make_params(2, **{name: value})


@pytest.mark.parametrize("dim", [2, 3])
def test_liveliness_gradient_is_exact_at_the_default_amplitude_zero(dim):
    """The forward pass skips the pattern at amplitude 0, yet the derivative with respect
    to the amplitude is s(x, t) dt there, so an optimisation can switch the force on."""
    rng = np.random.default_rng(dim)
    x = jnp.asarray(rng.uniform(0.1, 0.9, (50, dim)))
    v = jnp.asarray(rng.normal(size=(50, dim)))
    at_surface = jnp.asarray(rng.uniform(size=50) < 0.5)
    t, dt = 0.3, 0.01
    params = make_params(dim)  # float64: the tests enable x64

    def kick_sum(amplitude):
        p = params.replace(liveliness_amplitude=amplitude)
        return jnp.sum(forces.apply_liveliness(v, x, at_surface, t, p, dt)[:, 1])

    zero = jnp.asarray(0.0, jnp.float64)
    assert float(kick_sum(zero)) == pytest.approx(float(jnp.sum(v[:, 1])), abs=1e-12)
    expected = float(jnp.sum(jnp.where(at_surface, forces.liveliness(x, t, params) * dt, 0.0)))
    assert expected != 0.0
    assert float(jax.grad(kick_sum)(zero)) == pytest.approx(expected, rel=1e-12)
    # The kick is linear in the amplitude: a one-sided difference is exact.
    eps = 1e-3
    difference = (float(kick_sum(zero + eps)) - float(kick_sum(zero))) / eps
    assert difference == pytest.approx(expected, rel=1e-9)
    # Reverse mode through jit and vmap as well.
    batched = jax.jit(jax.vmap(jax.grad(kick_sum)))(jnp.asarray([0.0, 1.0], jnp.float64))
    np.testing.assert_allclose(batched, [expected, expected], rtol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("amplitude", [0.0, 1.5])
def test_the_gated_kick_has_the_derivatives_of_the_kick(dim, amplitude):
    """Reverse and forward mode through the amplitude gate give the ungated kick's
    derivatives by every Params leaf, v and x: at amplitude 0 the gate carries the tangents
    of the amplitude and v only, the others entering the kick times the amplitude."""
    rng = np.random.default_rng(10 + dim)
    x = jnp.asarray(rng.uniform(0.1, 0.9, (40, dim)))
    v = jnp.asarray(rng.normal(size=(40, dim)))
    top = jnp.asarray(rng.uniform(size=40) < 0.5)
    w = jnp.asarray(rng.normal(size=(40, dim)))
    params = make_params(dim, liveliness_amplitude=amplitude, liveliness_phase=0.3)
    t, dt = 0.3, 0.01

    def gated(params, v, x):
        return forces.apply_liveliness(v, x, top, t, params, dt)

    def ungated(params, v, x):
        return forces._kicked(params, v, x, top, jnp.asarray(t), jnp.asarray(dt))

    def loss(kick):
        return lambda *args: jnp.sum(w * kick(*args))

    expected = jax.grad(loss(ungated), argnums=(0, 1, 2))(params, v, x)
    got = jax.jit(jax.grad(loss(gated), argnums=(0, 1, 2)))(params, v, x)
    for e, g in zip(jax.tree_util.tree_leaves(expected), jax.tree_util.tree_leaves(got)):
        np.testing.assert_allclose(g, e, rtol=1e-12, atol=1e-15)
    assert float(got[0].liveliness_amplitude) != 0.0
    if amplitude:
        assert float(jnp.max(jnp.abs(got[0].liveliness_frequency))) > 0.0
    tangents = jax.tree_util.tree_map(
        lambda a: jnp.asarray(rng.normal(size=np.shape(a))), (params, v, x)
    )
    _, d_expected = jax.jvp(ungated, (params, v, x), tangents)
    _, d_got = jax.jit(lambda p, t: jax.jvp(gated, p, t))((params, v, x), tangents)
    np.testing.assert_allclose(d_got, d_expected, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("dim", [2, 3])
def test_the_step_s_liveliness_finds_the_surface_only_when_on_and_keeps_its_gradient(dim):
    """`apply_surface_liveliness` (the step's: surface particles found inside the amplitude
    gate) gives `apply_liveliness` on `surface_particles`, on and off, and the same
    derivative with respect to the amplitude at its default 0."""
    import jaxflip
    from jaxflip import surface

    scene = jaxflip.scenes.tank(dim=dim, resolution=12, fill_height=0.5)
    config, params = scene.config, scene.params
    x, alive = scene.state.x, scene.state.alive
    v = jnp.asarray(np.random.default_rng(dim).normal(size=x.shape))
    solid = jnp.zeros(config.shape, bool)
    fluid = surface.mark_fluid(x, alive, solid, config)
    top = forces.surface_particles(x, alive, fluid, solid, config)
    assert 0 < int(jnp.sum(top)) < int(jnp.sum(alive))
    t, dt = 0.3, 0.01

    def explicit(amplitude):
        p = params.replace(liveliness_amplitude=amplitude)
        return forces.apply_liveliness(v, x, top, t, p, dt)

    def gated(amplitude):
        p = params.replace(liveliness_amplitude=amplitude)
        return forces.apply_surface_liveliness(v, x, alive, fluid, solid, t, p, dt, config)

    for amplitude in (0.0, 2.0):
        a = jnp.asarray(amplitude, jnp.float64)
        np.testing.assert_array_equal(np.asarray(jax.jit(gated)(a)), jax.jit(explicit)(a))
    zero = jnp.asarray(0.0, jnp.float64)
    np.testing.assert_array_equal(np.asarray(gated(zero)), np.asarray(v))
    d_gated = jax.grad(lambda a: jnp.sum(gated(a)[:, 1]))(zero)
    d_explicit = jax.grad(lambda a: jnp.sum(explicit(a)[:, 1]))(zero)
    assert float(d_gated) != 0.0
    assert float(d_gated) == pytest.approx(float(d_explicit), rel=1e-12)


def test_two_groups_take_the_softmax_with_one_exponential_and_its_derivative():
    """With two groups the weights are the closed form of `_two_group_weights`: the softmax
    of the two logits (checked against jax.nn.softmax) to rounding, including logit gaps
    far past exp's range and a colour half-way between the groups (gap 0), and so is the
    derivative with respect to every input there."""
    params = make_params(2, group_sharpness=1e4)
    water, foam = np.asarray(WATER_COLOUR), np.asarray(FOAM_COLOUR)
    colour = jnp.asarray(
        [water, foam, 0.5 * (water + foam), 0.49 * water + 0.51 * foam, [0.0, 0.0, 0.0]]
    )

    def softmax(colour, group_colour, sharpness):
        d2 = jnp.sum((colour[:, None, :] - group_colour[None]) ** 2, axis=-1)
        return jax.nn.softmax(-sharpness * d2, axis=1)

    def ours(colour, group_colour, sharpness):
        p = params.replace(group_colour=group_colour, group_sharpness=sharpness)
        return forces.group_weights(colour, p)

    args = (colour, params.group_colour, params.group_sharpness)
    weights = ours(*args)
    np.testing.assert_allclose(weights, softmax(*args), rtol=1e-13, atol=1e-300)
    np.testing.assert_allclose(weights[2], [0.5, 0.5], rtol=1e-11)
    assert float(weights[0, 1]) == 0.0 and float(weights[1, 0]) == 0.0  # gaps ~1e3
    probe = jnp.asarray(np.random.default_rng(1).normal(size=weights.shape))
    for argnum in range(3):
        ours_grad = jax.grad(lambda *a: jnp.sum(probe * ours(*a)), argnums=argnum)(*args)
        soft_grad = jax.grad(lambda *a: jnp.sum(probe * softmax(*a)), argnums=argnum)(*args)
        assert np.all(np.isfinite(ours_grad))
        np.testing.assert_allclose(ours_grad, soft_grad, rtol=1e-10, atol=1e-12)
    # At a gap of exactly 0 the derivative is the softmax's (w_0 w_1 = 1/4 per unit gap):
    # grey is as far from black as from white: d gap / d grey_c = -2 s, so d w_0 / d grey_c
    # = -2 s / 4 = -1 at s = 2 (abs's derivative at 0 would have given 0).
    black_white = jnp.asarray([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    grey = jnp.full((1, 3), 0.5)
    np.testing.assert_array_equal(ours(grey, black_white, 2.0), [[0.5, 0.5]])
    d_grey = jax.grad(lambda c: ours(c, black_white, 2.0)[0, 0])(grey)
    np.testing.assert_allclose(d_grey, [[-1.0, -1.0, -1.0]], rtol=1e-15)
