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
    """Sum of masked values and count of masked neighbours over the 2d axis neighbours.

    Both arrays are zero-padded by one face on every side once, and each neighbour is a
    slice of the padded array: on XLA:CPU this is 3x faster at 64^3 than padding once per
    neighbour (experiments/results/performance.md). The count is kept in the value dtype.
    """
    weight = mask.astype(values.dtype)
    # A select, not values * weight: a face that is not valid adds nothing even where it
    # holds a NaN or an inf. (Jitted, XLA rewrote the product into this select anyway;
    # evaluated op by op, NaN * 0 would have spread.)
    padded_values = jnp.pad(jnp.where(mask, values, 0), 1)
    padded_weight = jnp.pad(weight, 1)
    ndim = values.ndim
    total = jnp.zeros_like(values)
    count = jnp.zeros_like(values)
    for axis in range(ndim):
        for start in (0, 2):  # neighbour below (0) or above (2) along `axis`
            window = tuple(
                slice(start, start + n) if k == axis else slice(1, 1 + n)
                for k, n in enumerate(values.shape)
            )
            total = total + padded_values[window]
            count = count + padded_weight[window]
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
        safe_count = jnp.where(fill, count, 1.0)
        return jnp.where(fill, total / safe_count, c), ok | fill

    return lax.fori_loop(0, layers, layer, (values, valid))


def extrapolate(
    u: MACVelocity,
    valid: tuple,
    solid_face: tuple,
    layers: int,
    kernel: str = "xla",
    with_valid: bool = True,
) -> tuple[MACVelocity, tuple | None]:
    """Extrapolate every component of a MAC velocity; see `extrapolate_component`.

    Args:
      u: MAC velocity [m/s]; valid: per-component bool masks; solid_face: per-component
        bool masks of solid faces (neither sources nor targets).
      kernel: "xla", the jax.numpy expression; "native", the compiled kernel where it runs
        (`jaxflip.native.extrapolate_component`: the same values bit for bit, all layers of
        a component in one call, touching only the faces near valid ones; the expression
        elsewhere). Derivatives are the expression's either way.
      with_valid: whether to return the valid masks after extrapolation (None if not; the
        step discards them, and the kernel then skips writing them).

    Returns: (u, valid) after extrapolation.
    """

    def reference(values, ok, solid):
        return extrapolate_component(values, ok & ~solid, ~solid, layers)

    with jax.named_scope("extrapolate"):
        out_u, out_valid = [], []
        for c, ok, solid in zip(u, valid, solid_face, strict=True):
            if kernel == "native":
                from jaxflip import native  # native imports grid, rows and config only

                c2, ok2 = native.extrapolate_component(c, ok, solid, layers, reference, with_valid)
            else:
                c2, ok2 = reference(c, ok, solid)
            out_u.append(c2)
            out_valid.append(ok2)
        return tuple(out_u), (tuple(out_valid) if with_valid else None)
