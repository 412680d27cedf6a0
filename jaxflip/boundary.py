"""Solid boundaries on the grid: the thesis' Gas Enforce Boundary.

The domain box is a solid: its wall faces (index 0 and n_a of each face array) carry zero
normal velocity. Solid cells inside the domain (static colliders) make every face they touch a
solid face too. Solid faces are Neumann boundaries of the pressure solve: no flux crosses them
and the projection never changes them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxflip.config import Config
from jaxflip.transfer import MACVelocity


def solid_faces(solid: np.ndarray | jnp.ndarray, config: Config) -> tuple:
    """Per component, the faces that touch a solid cell or lie on the domain walls.

    Args:
      solid: [*shape] bool, solid cells.

    Returns: tuple of d bool face arrays (shapes as in `grid.face_shape`).
    """
    xp = jnp if isinstance(solid, jax.Array) else np
    faces = []
    for axis in range(config.dim):
        pad = [(0, 0)] * config.dim
        pad[axis] = (1, 1)
        walled = xp.pad(solid, pad, constant_values=True)  # domain walls count as solid
        lower = [slice(None)] * config.dim
        upper = [slice(None)] * config.dim
        lower[axis] = slice(0, -1)
        upper[axis] = slice(1, None)
        faces.append(walled[tuple(lower)] | walled[tuple(upper)])
    return tuple(faces)


def enforce_boundary(u: MACVelocity, solid_face: tuple) -> MACVelocity:
    """Zero the velocity on solid faces (static solids have zero normal velocity).

    Args:
      u: MAC velocity [m/s]; solid_face: from `solid_faces`.
    """
    with jax.named_scope("enforce_boundary"):
        return tuple(jnp.where(s, 0.0, c) for c, s in zip(u, solid_face, strict=True))


def limit_velocity(u: MACVelocity, velocity_limit) -> MACVelocity:
    """The thesis' Gas Limit: clamp each face velocity to [-limit, limit] [m/s]."""
    with jax.named_scope("limit_velocity"):
        return tuple(jnp.clip(c, -velocity_limit, velocity_limit) for c in u)
