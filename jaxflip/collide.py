"""Particle collisions: push particles out of solids and give them a damped response.

The thesis detects hits with POP Collision Detect and runs the VEX wrangle

    if (@hitnum == 1) v@v = -v@v * 0.7;  if (v@v.y < 0) v@v.y = -v@v.y;

i.e. reverse and damp the whole velocity, then make sure it no longer points into the solid.
`collision_response` offers that rule ("thesis"), the usual physical one ("reflect":
reverse and damp only the inward normal component, keep the tangential part minus friction)
and "slip" (drop the inward normal component, keep the tangential part minus friction).
The domain walls are a solid box around the grid; `collide_walls` clamps particles inside it.

`collide_colliders` handles `Config.colliders` (signed distance fields): a particle inside a
solid (phi < 0) is moved along the SDF gradient g to `collider_margin * dx` outside, by the
Newton step x <- x + (margin - phi(x)) g / |g|^2 (twice, so corners of unions and sampled
fields converge), and gets the `collider_response` with the normal g / |g| at its new
position. A particle resting
at the margin is not hit again until it moves inside.
Everything is differentiable: the normal is `jax.grad` of the SDF, normalised with the
double-`where` guard, so damper and friction gradients are finite and match finite
differences (tests/test_gradients.py).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxflip import colliders as collider_sdf
from jaxflip import native, rows
from jaxflip.config import Config

PUSH_ITERATIONS = 2


def collision_response(
    v: jnp.ndarray, normal: jnp.ndarray, hit: jnp.ndarray, damping, friction, mode: str
) -> jnp.ndarray:
    """Velocity of particles after touching a solid.

    Args:
      v: [N, d] velocities [m/s].
      normal: [N, d] unit normals pointing out of the solid (into the liquid).
      hit: [N] bool, particles in contact; others keep `v`.
      damping: [] the damper in [0, 1] (fraction of normal speed kept; thesis 0.7).
      friction: [] in [0, 1], fraction of tangential speed removed ("reflect", "slip").
      mode: "reflect", "thesis" or "slip" (see module docstring).
    """
    # Normal components [N] scale the normals row by row (`rows.row_scale`), which reverse
    # mode transposes without a reduction over the short axis.
    v_normal = rows.row_dot(v, normal)
    if mode == "thesis":
        reversed_v = -damping * v
        still_inward = jnp.minimum(rows.row_dot(reversed_v, normal), 0.0)
        v_new = reversed_v - rows.row_scale(still_inward, normal)
    elif mode == "slip":
        tangential = v - rows.row_scale(v_normal, normal)
        v_new = (1.0 - friction) * tangential + rows.row_scale(jnp.maximum(v_normal, 0.0), normal)
    else:
        tangential = v - rows.row_scale(v_normal, normal)
        new_normal = jnp.where(v_normal < 0, -damping * v_normal, v_normal)
        v_new = (1.0 - friction) * tangential + rows.row_scale(new_normal, normal)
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
        low, high = (jnp.asarray(bound) for bound in wall_bounds(config, x.dtype))
        below, above = x < low, x > high
        # Outward normal of the walls touched, summed over axes (a corner gets the diagonal).
        normal = below.astype(x.dtype) - above.astype(x.dtype)
        hit = alive & rows.row_any(below | above)
        norm2 = rows.row_norm2(normal)[:, None]
        safe = jnp.where(norm2 > 0, norm2, 1.0)
        normal = jnp.where(norm2 > 0, normal / jnp.sqrt(safe), 0.0)
        v_new = collision_response(v, normal, hit, damping, friction, config.wall_response)
        x_new = jnp.where(alive[:, None], jnp.clip(x, low, high), x)
        return x_new, v_new


def wall_bounds(config: Config, dtype) -> tuple[np.ndarray, np.ndarray]:
    """(low, high): [d] corners [m] of the box `collide_walls` keeps particles in,
    `config.wall_margin` cells inside the domain, in `dtype`."""
    dtype = np.dtype(dtype)
    margin = dtype.type(config.wall_margin * config.dx)
    origin = np.asarray(config.origin, dtype)
    return origin + margin, (origin + np.asarray(config.domain_size, dtype)) - margin


def advance_and_collide_walls(
    x: jnp.ndarray,
    u: jnp.ndarray,
    v: jnp.ndarray,
    alive: jnp.ndarray,
    dt,
    damping,
    friction,
    config: Config,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Move live particles by u dt, then `collide_walls`: the end of a substep's advection.

    With `config.transfer_kernels == "native"` this is one compiled pass over the particles
    (`native.move_particles`; XLA took four to six passes over the [N, d] arrays for it),
    with the derivative of the XLA expression.

    Args:
      x: [N, d] positions [m]; u: [N, d] the advection velocity [m/s] (`advect.velocity`);
      v: [N, d] particle velocities [m/s]; alive: [N] bool; dt: [] s; damping, friction:
      [] the `Params` damper and friction.

    Returns: (x, v) after the move and the walls.
    """
    response = config.wall_response

    def reference(x, u, v, alive, dt, damping, friction):
        moved = jnp.where(alive[:, None], x + dt * u, x)
        return collide_walls(moved, v, alive, damping, friction, config)

    with jax.named_scope("advance_and_collide_walls"):
        if config.transfer_kernels != "native":
            return reference(x, u, v, alive, dt, damping, friction)
        bounds = wall_bounds(config, x.dtype)
        return native.move_particles(
            x, u, v, alive, dt, damping, friction, bounds, response, reference
        )


def push_out(x: jnp.ndarray, alive: jnp.ndarray, colliders: tuple, margin) -> tuple:
    """Move live points inside the union of `colliders` out to `margin` [m] outside its
    surface, along the SDF gradient g.

    Each of the `PUSH_ITERATIONS` moves is the Newton step x += (margin - phi) g / |g|^2 on
    the points still short of the margin: the projection to the surface for an exact SDF
    (|g| = 1), and quick to converge for sampled fields, whose |g| is not exactly 1. When no
    point is inside (most substeps of a calm scene) only the first SDF evaluation is paid:
    the rest sits behind a `lax.cond`.

    Args:
      x: [N, d] positions [m]; alive: [N] bool (dead points never move).

    Returns: (x, hit, normal): new positions [N, d], which points were moved [N] bool, and
      the unit outward normal g / |g| at the new positions [N, d] (0 where not hit).
    """
    phi = collider_sdf.sdf(colliders, x)
    hit = alive & (phi < 0)

    def push(x):
        phi, grad = collider_sdf.sdf_and_gradient(colliders, x)
        for _ in range(PUSH_ITERATIONS):
            grad2 = rows.row_norm2(grad)
            move = hit & (phi < margin) & (grad2 > 0)
            safe = jnp.where(move, grad2, 1.0)
            step = jnp.where(move, (margin - phi) / safe, 0.0)
            x = x + step[:, None] * grad
            phi, grad = collider_sdf.sdf_and_gradient(colliders, x)
        norm2 = rows.row_norm2(grad)[:, None]
        ok = hit[:, None] & (norm2 > 0)
        normal = jnp.where(ok, grad / jnp.sqrt(jnp.where(ok, norm2, 1.0)), 0.0)
        return x, normal

    def keep(x):
        return x, jnp.zeros_like(x)

    x, normal = lax.cond(jnp.any(hit), push, keep, x)
    return x, hit, normal


def collide_colliders(
    x: jnp.ndarray, v: jnp.ndarray, alive: jnp.ndarray, damping, friction, config: Config
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Push live particles out of `config.colliders` and give them the collision response.

    Args:
      x: [N, d] positions [m]; v: [N, d] velocities [m/s]; alive: [N] bool;
      damping, friction: [] the `Params` damper and friction.

    Returns: (x, v); unchanged when there are no colliders.
    """
    if not config.colliders:
        return x, v
    with jax.named_scope("collide_colliders"):
        margin = config.collider_margin * config.dx
        x_new, hit, normal = push_out(x, alive, config.colliders, margin)
        v_new = collision_response(v, normal, hit, damping, friction, config.collider_response)
        return x_new, v_new


def clamp_to_domain(x: jnp.ndarray, alive: jnp.ndarray, config: Config) -> jnp.ndarray:
    """Positions of live particles clipped to `config.wall_margin` cells inside the domain
    (after a collider pushed one through a wall); no velocity response."""
    margin = config.wall_margin * config.dx
    low = jnp.asarray(config.origin, x.dtype) + margin
    high = low - 2 * margin + jnp.asarray(config.domain_size, x.dtype)
    return jnp.where(alive[:, None], jnp.clip(x, low, high), x)
