"""Rollouts: frames, remainders, ensembles with vmap, and batches sharded over devices."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

import jaxflip


@pytest.fixture(scope="module")
def small():
    scene = jaxflip.scenes.dam_break(dim=2, resolution=12)
    return scene, jaxflip.make_step(scene.config)


def test_frames_and_a_remainder(small):
    scene, step = small
    final, frames = jaxflip.rollout(step, scene.state, scene.params, n_steps=7, every=3)
    assert frames.x.shape[0] == 2
    np.testing.assert_allclose(np.asarray(frames.t), [3 * scene.config.dt, 6 * scene.config.dt])
    assert float(final.t) == pytest.approx(7 * scene.config.dt)
    assert int(final.step_index) == 7
    # Stepping by hand gives the same states.
    state = scene.state
    for _ in range(7):
        state = step(state, scene.params)
    np.testing.assert_allclose(np.asarray(state.x), np.asarray(final.x), rtol=1e-12, atol=1e-12)


def _batched_params(scene, n):
    flip = jnp.linspace(0.0, 1.0, n)
    accel = jnp.stack([scene.params.group_accel.at[1, 0].set(a) for a in jnp.linspace(-2, 2, n)])
    batch = jax.tree_util.tree_map(
        lambda leaf: jnp.broadcast_to(leaf, (n, *leaf.shape)), scene.params
    )
    return batch.replace(flip_ratio=flip, group_accel=accel)


def _run(step, state, n_steps):
    def one(params):
        final, _ = jaxflip.rollout(step, state, params, n_steps=n_steps, every=n_steps)
        return final.x

    return one


def test_vmap_over_params_equals_a_python_loop(small):
    scene, step = small
    batch = _batched_params(scene, 4)
    run = _run(step, scene.state, 6)
    vmapped = jax.jit(jax.vmap(run))(batch)
    for k in range(4):
        single = run(jax.tree_util.tree_map(lambda leaf, k=k: leaf[k], batch))
        np.testing.assert_allclose(
            np.asarray(vmapped[k]), np.asarray(single), rtol=1e-10, atol=1e-12
        )
    assert not np.allclose(np.asarray(vmapped[0]), np.asarray(vmapped[-1]))


def test_a_batch_sharded_over_two_devices_equals_the_unsharded_batch(small):
    devices = jax.devices()
    assert len(devices) >= 2, "conftest sets --xla_force_host_platform_device_count=2"
    scene, step = small
    batch = _batched_params(scene, 4)
    run = jax.jit(jax.vmap(_run(step, scene.state, 6)))
    mesh = Mesh(np.array(devices[:2]), ("batch",))
    sharded = jax.device_put(batch, NamedSharding(mesh, P("batch")))
    out = run(sharded)
    assert len(out.sharding.device_set) == 2  # each device simulated half the ensemble
    np.testing.assert_allclose(np.asarray(out), np.asarray(run(batch)), rtol=1e-10, atol=1e-12)
