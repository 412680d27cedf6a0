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


def _wave_fit(surface_sdf):
    scene = jaxflip.scenes.standing_wave(
        dim=2,
        resolution=32,
        depth=0.5,
        amplitude=0.01,
        free_surface="ghost",
        surface_sdf=surface_sdf,
    )
    step = jaxflip.make_step(scene.config)
    theory = jaxflip.scenes.wave_frequency(depth=0.5, mode=1, length=1.0)
    n = round(3 * 2 * np.pi / theory / scene.config.dt)
    _, frames = jaxflip.rollout(step, scene.state, scene.params, n_steps=n, every=1)
    amplitude = analysis.mode_amplitudes(frames.x, frames.alive, length=1.0, depth=0.5)
    fit = analysis.fit_damped_cosine(
        np.asarray(frames.t), amplitude, omega_range=(0.5 * theory, 1.5 * theory)
    )
    return fit.omega / theory - 1, fit.damping_ratio


def test_ghost_surface_carries_a_wave_a_third_of_a_cell_high():
    """Amplitude 0.01 m on a 32^2 grid: a third of a cell. The averaged SDF with the
    level-set fluid cells keeps the linear-theory frequency and hardly damps it (measured:
    -3.8 %, damping ratio 0.0023); the closest-particle SDF's surface sticks over part of
    each cell (-41 %, 0.127), and without the level-set fluid cells the averaged one gave
    +10.5 %, 0.030."""
    error, damping = _wave_fit("averaged")
    assert abs(error) < 0.05, error
    assert damping < 0.01, damping
    _, closest_damping = _wave_fit("closest")
    assert closest_damping > 5 * damping, (closest_damping, damping)
