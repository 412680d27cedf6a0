"""Particle collisions: push particles out of solids and give them a damped response.

The thesis detects hits with POP Collision Detect and runs the VEX wrangle

    if (@hitnum == 1) v@v = -v@v * 0.7;  if (v@v.y < 0) v@v.y = -v@v.y;

i.e. reverse and damp the whole velocity, then make sure it no longer points into the solid.
`collision_response` offers that rule ("thesis") and the usual physical one ("reflect":
reverse and damp only the inward normal component, keep the tangential part minus friction).
The domain walls are a solid box around the grid; `collide_walls` clamps particles inside it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxflip.config import Config


def collision_response(
    v: jnp.ndarray, normal: jnp.ndarray, hit: jnp.ndarray, damping, friction, mode: str
) -> jnp.ndarray:
    """Velocity of particles after touching a solid.

    Args:
      v: [N, d] velocities [m/s].
      normal: [N, d] unit normals pointing out of the solid (into the liquid).
      hit: [N] bool, particles in contact; others keep `v`.
      damping: [] the damper in [0, 1] (fraction of normal speed kept; thesis 0.7).
      friction: [] in [0, 1], fraction of tangential speed removed ("reflect" only).
      mode: "reflect" or "thesis" (see module docstring).
    """
    v_normal = jnp.sum(v * normal, axis=1, keepdims=True)
    if mode == "thesis":
        reversed_v = -damping * v
        still_inward = jnp.minimum(jnp.sum(reversed_v * normal, axis=1, keepdims=True), 0.0)
        v_new = reversed_v - still_inward * normal
    else:
        tangential = v - v_normal * normal
        new_normal = jnp.where(v_normal < 0, -damping * v_normal, v_normal)
        v_new = (1.0 - friction) * tangential + new_normal * normal
    return jnp.where(hit[:, None], v_new, v)


def collide_walls(
    x: jnp.ndarray, v: jnp.ndarray, alive: jnp.ndarray, damping, friction, config: Config
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Keep particles `config.wall_margin` cells inside the domain box.

    Args:
      x: [N, d] positions [m]; v: [N, d] velocities [m/s]; alive: [N] bool.

    Returns: (x, v) with escaped particles put back and their velocity responded.
    """
    with jax.named_scope("collide_walls"):
        margin = config.wall_margin * config.dx
        low = jnp.asarray(config.origin, x.dtype) + margin
        high = jnp.asarray(config.origin, x.dtype) + jnp.asarray(config.domain_size, x.dtype)
        high = high - margin
        below, above = x < low, x > high
        # Outward normal of the walls touched, summed over axes (a corner gets the diagonal).
        normal = below.astype(x.dtype) - above.astype(x.dtype)
        hit = alive & jnp.any(below | above, axis=1)
        norm2 = jnp.sum(normal**2, axis=1, keepdims=True)
        safe = jnp.where(norm2 > 0, norm2, 1.0)
        normal = jnp.where(norm2 > 0, normal / jnp.sqrt(safe), 0.0)
        v_new = collision_response(v, normal, hit, damping, friction, config.wall_response)
        x_new = jnp.where(alive[:, None], jnp.clip(x, low, high), x)
        return x_new, v_new
