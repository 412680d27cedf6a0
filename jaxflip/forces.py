"""Body forces: gravity plus a per-colour-group acceleration.

The thesis' SOP solver compares a particle's colour with a threshold and switches between two
acceleration vectors. Here the switch is soft: each particle belongs to group g with weight

    w_g(c) = softmax_g(-sharpness * |c - c_g|^2),

where c is the particle's RGB colour and c_g the group's reference colour. With a large
sharpness this is the thesis' hard assignment; because it is smooth, gradients reach the
group accelerations, the reference colours and the particle colours alike (jax-md's
per-species parameters, made differentiable).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxflip.state import Params


def group_weights(colour: jnp.ndarray, params: Params) -> jnp.ndarray:
    """[N, G] soft membership of each particle in each colour group (rows sum to one).

    Args:
      colour: [N, 3] RGB in [0, 1].
    """
    distance2 = jnp.sum((colour[:, None, :] - params.group_colour[None, :, :]) ** 2, axis=-1)
    return jax.nn.softmax(-params.group_sharpness * distance2, axis=-1)


def accelerations(colour: jnp.ndarray, params: Params) -> jnp.ndarray:
    """[N, d] acceleration of each particle [m/s^2]: gravity + sum_g w_g a_g."""
    with jax.named_scope("forces"):
        return params.gravity[None, :] + group_weights(colour, params) @ params.group_accel


def apply_forces(
    v: jnp.ndarray, colour: jnp.ndarray, alive: jnp.ndarray, params: Params, dt
) -> jnp.ndarray:
    """v += a dt for live particles (the thesis' Gas Linear Combination on v and accel).

    Args:
      v: [N, d] m/s; colour: [N, 3]; alive: [N] bool; dt: [] s.
    """
    a = accelerations(colour, params)
    return jnp.where(alive[:, None], v + dt * a, v)
