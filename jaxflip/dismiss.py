"""Particle dismissal: the thesis' removepoint wrangle.

Particles that left the domain, move faster than the kill speed, or carry a non-finite value
are removed by clearing their `alive` flag; the buffer keeps its shape, and a dismissed
particle stays frozen where it was so it can never feed a NaN into later steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxflip import rows
from jaxflip.config import Config


def dismiss(
    x: jnp.ndarray,
    v: jnp.ndarray,
    alive: jnp.ndarray,
    config: Config,
    x_start: jnp.ndarray | None = None,
) -> jnp.ndarray:
    """[N] bool: `alive` and still inside the domain, slower than `kill_speed`, finite.

    Args:
      x: [N, d] positions [m]; v: [N, d] velocities [m/s]; alive: [N] bool.
      x_start: [N, d] positions at the start of the substep [m], if given: a particle that
        started it at a non-finite position (an imported state) is dismissed too. The wall
        response clamps an infinite position onto the wall, so `x` alone would keep such a
        particle alive, teleported there.
    """
    with jax.named_scope("dismiss"):
        low = jnp.asarray(config.origin, x.dtype)
        high = low + jnp.asarray(config.domain_size, x.dtype)
        inside = rows.row_all((x >= low) & (x <= high))
        # Compare squared speed: no sqrt, so no NaN gradient at v = 0.
        slow = rows.row_norm2(v) < config.kill_speed**2
        finite = rows.row_all(jnp.isfinite(x)) & rows.row_all(jnp.isfinite(v))
        if x_start is not None:
            finite = finite & rows.row_all(jnp.isfinite(x_start))
        return alive & inside & slow & finite
