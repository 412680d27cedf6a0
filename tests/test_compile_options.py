"""The suite's compiler option (conftest) changes how fast XLA compiles, and results by rounding
at most.

The suite compiles with XLA:CPU's older loop emitters (`--xla_cpu_use_fusion_emitters=false`
in conftest's XLA_FLAGS); users get the default ones. Here each program is compiled both ways
in this process (a per-program compiler option overrides the flag) and the results compared:

- on the default path (the compiled transfer kernels, either free surface, 2D and 3D,
  float32 and float64) they agree bit for bit, so the other tests' numbers are the numbers
  users get;
- XLA's own G2P gather (the `transfer_kernels="xla"` fallback, and APIC's G2P) rounds
  differently: 1-4 ulp in one G2P, ~3e-16 m after 10 float64 steps. There the check is that
  the difference stays at rounding level.
- so does a gradient, which runs XLA's own gathers and scatters (the kernels' derivatives
  are the XLA expressions'): bit for bit on the earlier AVX2 hosts, 1 ulp apart (2.3e-16
  relative, dL/dg_x) on an AVX-512 host.
"""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import USERS_EMITTERS

import jaxflip

# (dim, resolution, scene options, steps), bit for bit: the native kernels, the ghost-fluid
# surface, 3D.
EXACT = {
    "2d": (2, 16, {}, 10),
    "2d-ghost-surface": (2, 16, {"free_surface": "ghost"}, 10),
    "3d": (3, 8, {}, 5),
}
# Where XLA's G2P gather runs: to rounding (module docstring).
ROUNDED = {
    "2d-xla-transfers": (2, 16, {"transfer_kernels": "xla"}, 10),
    "2d-apic": (2, 16, {"transfer": "apic"}, 10),
}


def _both_ways(f, *args):
    """f(*args) compiled with the suite's flags and with the users' default emitters."""
    suite = jax.jit(f).lower(*args).compile()
    users = jax.jit(f, compiler_options=USERS_EMITTERS).lower(*args).compile()
    return suite(*args), users(*args)


def _assert_bitwise_equal(a, b):
    leaves_a, leaves_b = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(leaves_a) == len(leaves_b)
    for x, y in zip(leaves_a, leaves_b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _rollout_both_ways(dim, resolution, options, n_steps):
    scene = jaxflip.scenes.dam_break(dim=dim, resolution=resolution, **options)
    step = jaxflip.make_step(scene.config)

    def run(state, params):
        return jaxflip.rollout(step, state, params, n_steps=n_steps, every=n_steps)[0]

    suite, users = _both_ways(run, scene.state, scene.params)
    assert int(suite.n_alive) > 0 and np.all(np.isfinite(np.asarray(suite.x)))
    return suite, users


def test_the_suite_compiles_with_the_older_emitters():
    assert "--xla_cpu_use_fusion_emitters=false" in os.environ["XLA_FLAGS"].split()


@pytest.mark.parametrize("case", EXACT)
def test_a_float64_rollout_is_the_same_with_the_default_emitters(case):
    _assert_bitwise_equal(*_rollout_both_ways(*EXACT[case]))


@pytest.mark.parametrize("case", ROUNDED)
def test_xlas_g2p_gather_differs_between_the_emitters_by_rounding_only(case):
    suite, users = _rollout_both_ways(*ROUNDED[case])
    np.testing.assert_array_equal(suite.alive, users.alive)
    np.testing.assert_allclose(suite.x, users.x, rtol=0, atol=1e-13)  # m; measured 3e-16
    np.testing.assert_allclose(suite.v, users.v, rtol=0, atol=1e-12)  # m/s


@pytest.mark.parametrize("dim, resolution", [(2, 16), (3, 8)])
def test_a_float32_rollout_is_the_same_with_the_default_emitters(dim, resolution):
    with jax.enable_x64(False):
        suite, users = _rollout_both_ways(dim, resolution, {}, 10 if dim == 2 else 5)
        assert suite.x.dtype == jnp.float32
        _assert_bitwise_equal(suite, users)


def test_a_rollout_gradient_differs_between_the_emitters_by_rounding_at_most(rng):
    scene = jaxflip.scenes.dam_break(dim=2, resolution=12, cg_tol=1e-13)
    step = jaxflip.make_step(scene.config)
    w = jnp.asarray(rng.normal(size=scene.state.x.shape))

    def loss(params):
        final, _ = jaxflip.rollout(step, scene.state, params, n_steps=3, every=3)
        return jnp.sum(w * final.x)

    suite, users = _both_ways(jax.grad(loss), scene.params)
    assert np.all(np.isfinite(np.asarray(suite.gravity)))
    assert float(jnp.linalg.norm(suite.gravity)) > 1e-3  # a gradient that means something
    for ours, theirs in zip(jax.tree_util.tree_leaves(suite), jax.tree_util.tree_leaves(users)):
        np.testing.assert_allclose(ours, theirs, rtol=1e-13, atol=1e-18)  # measured 2.3e-16
