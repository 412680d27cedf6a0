"""Velocity extrapolation into the air.

Faces no particle reaches carry no velocity, yet particles near the surface interpolate from
them (in G2P and in advection). Each layer fills every invalid face that has a valid
neighbour (along any axis, same velocity component) with the mean of those neighbours, and
marks it valid. The thesis uses 2 layers ("maximum extrapolation cells"); so do we by
default. Reverse-mode autodiff goes through the fixed-length layer loop.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from jaxflip.transfer import MACVelocity


def _neighbour_sum(values: jnp.ndarray, mask: jnp.ndarray):
    """Sum of masked values and count of masked neighbours over the 2d axis neighbours."""
    total = jnp.zeros_like(values)
    count = jnp.zeros(values.shape, jnp.int32)
    masked = jnp.where(mask, values, 0.0)
    ndim = values.ndim
    for axis in range(ndim):
        for side in (0, 1):  # neighbour below (side 0) or above (side 1) along `axis`
            pad = [(0, 0)] * ndim
            pad[axis] = (1, 0) if side == 0 else (0, 1)
            keep = [slice(None)] * ndim
            keep[axis] = slice(0, -1) if side == 0 else slice(1, None)
            total = total + jnp.pad(masked, pad)[tuple(keep)]
            count = count + jnp.pad(mask, pad)[tuple(keep)].astype(jnp.int32)
    return total, count


def extrapolate_component(
    values: jnp.ndarray, valid: jnp.ndarray, fillable: jnp.ndarray, layers: int
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Extrapolate one face array `layers` layers outward from its valid faces.

    Args:
      values: face array [m/s]; valid: bool, faces with a trusted value;
      fillable: bool, faces that may be filled (solid faces are not).

    Returns: (values, valid) after extrapolation.
    """

    def layer(_, carry):
        c, ok = carry
        total, count = _neighbour_sum(c, ok)
        fill = ~ok & fillable & (count > 0)
        safe_count = jnp.where(count > 0, count, 1).astype(c.dtype)
        return jnp.where(fill, total / safe_count, c), ok | fill

    return lax.fori_loop(0, layers, layer, (values, valid))


def extrapolate(
    u: MACVelocity, valid: tuple, solid_face: tuple, layers: int
) -> tuple[MACVelocity, tuple]:
    """Extrapolate every component of a MAC velocity; see `extrapolate_component`.

    Args:
      u: MAC velocity [m/s]; valid: per-component bool masks; solid_face: per-component
        bool masks of solid faces (neither sources nor targets).
    """
    with jax.named_scope("extrapolate"):
        out_u, out_valid = [], []
        for c, ok, solid in zip(u, valid, solid_face, strict=True):
            c2, ok2 = extrapolate_component(c, ok & ~solid, ~solid, layers)
            out_u.append(c2)
            out_valid.append(ok2)
        return tuple(out_u), tuple(out_valid)
