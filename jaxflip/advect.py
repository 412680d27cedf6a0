"""Particle advection: the thesis' Gas Linear Combination P += v dt, done more accurately.

The default moves particles through the divergence-free grid velocity with the explicit
midpoint rule (RK2, Bridson 2015 section 3.1), which keeps them from drifting across
streamlines the way forward Euler does in rotating flow.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxflip.config import Config
from jaxflip.transfer import MACVelocity, sample_velocity


def velocity(
    x: jnp.ndarray,
    u: MACVelocity,
    u_at_x: jnp.ndarray,
    v_particle: jnp.ndarray,
    dt,
    config: Config,
) -> jnp.ndarray:
    """[N, d] the velocity [m/s] that moves the particles for one substep, x <- x + dt * it.

    Args:
      x: [N, d] positions [m].
      u: projected MAC velocity [m/s]; u_at_x: [N, d] u sampled at x (reused from G2P).
      v_particle: [N, d] particle velocities after G2P (used by the "particle" scheme).
      dt: [] substep [s].
    """
    with jax.named_scope("advect"):
        if config.advection == "rk2":
            # Column by column, so that XLA:CPU (its default loop emitters) contracts every
            # x + (dt / 2) u into one multiply-add, as the compiled end of a substep does
            # (`native.advance_particles`): over the [N, 3] rows sliced from G2P's [N, 2, 3]
            # gather it left the third column's unfused on an AVX-512 host, for some N
            # (700 and 4096, not 25,183; performance.md, section 43).
            half_dt = 0.5 * dt
            midpoint = jnp.stack(
                [x[:, k] + half_dt * u_at_x[:, k] for k in range(x.shape[1])], axis=1
            )
            return sample_velocity(u, midpoint, config)
        if config.advection == "euler":
            return u_at_x
        return v_particle  # "particle"


def advect(
    x: jnp.ndarray,
    alive: jnp.ndarray,
    u: MACVelocity,
    u_at_x: jnp.ndarray,
    v_particle: jnp.ndarray,
    dt,
    config: Config,
) -> jnp.ndarray:
    """Move live particles for one substep (the step moves them with
    `collide.advance_and_collide_walls` and `velocity`, the same positions before the walls).

    Args:
      x: [N, d] positions [m]; alive: [N] bool; the rest as in `velocity`.

    Returns: [N, d] new positions (dead particles unchanged).
    """
    with jax.named_scope("advect"):
        x_new = x + dt * velocity(x, u, u_at_x, v_particle, dt, config)
        return jnp.where(alive[:, None], x_new, x)
