"""The free surface: which cells hold liquid.

A cell is FLUID when a live particle lies in it and it is not solid; every other non-solid
cell is AIR (pressure 0). This is the binary free surface of Foster & Fedkiw / Bridson.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxflip import grid
from jaxflip.config import Config


def particle_counts(x: jnp.ndarray, alive: jnp.ndarray, config: Config) -> jnp.ndarray:
    """[*shape] int32 number of live particles in each cell.

    Args:
      x: [N, d] positions [m]; alive: [N] bool.
    """
    index = grid.cell_index(x, config)
    counts = jnp.zeros((config.n_cells,), jnp.int32).at[index].add(alive.astype(jnp.int32))
    return counts.reshape(config.shape)


def mark_fluid(
    x: jnp.ndarray, alive: jnp.ndarray, solid: jnp.ndarray, config: Config
) -> jnp.ndarray:
    """[*shape] bool, True on cells that hold a live particle and are not solid.

    Args:
      x: [N, d] positions [m]; alive: [N] bool; solid: [*shape] bool solid cells.
    """
    with jax.named_scope("mark_fluid"):
        return (particle_counts(x, alive, config) > 0) & ~solid
