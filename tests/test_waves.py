"""A small-amplitude standing wave oscillates at the linear-theory frequency."""

import numpy as np
import pytest

import jaxflip
from jaxflip import analysis


def _measured_frequency(resolution, **options):
    scene = jaxflip.scenes.standing_wave(
        dim=2, resolution=resolution, depth=0.5, amplitude=0.02, **options
    )
    step = jaxflip.make_step(scene.config)
    n = round(3.0 / scene.config.dt)
    _, frames = jaxflip.rollout(step, scene.state, scene.params, n_steps=n, every=1)
    # Mode 1 rocks the liquid from wall to wall: its centroid's x oscillates at omega.
    alive = np.asarray(frames.alive)
    x = np.where(alive, np.asarray(frames.x)[:, :, 0], 0).sum(1) / alive.sum(1)
    return analysis.fit_damped_oscillation(np.asarray(frames.t), x, omega_range=(2, 10))


@pytest.mark.slow
def test_standing_wave_frequency_matches_linear_theory_within_5_percent():
    theory = jaxflip.scenes.wave_frequency(depth=0.5, mode=1, length=1.0)
    omega, damping = _measured_frequency(64, free_surface="ghost")
    assert abs(omega / theory - 1) < 0.05, (omega, theory)
    assert 0 <= damping < 1.0
