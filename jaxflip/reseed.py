"""Particle count control: keep the particle density of the liquid inside a band.

FLIP particles drift apart in some places and bunch up in others. After a step, holes —
liquid cells whose particle density (hat-weighted, in particles per cell) is below
`reseed_min` while their 2d neighbours are all well filled or solid — are topped up to
`particles_per_cell`, and particles where the density exceeds `reseed_max` are removed at
random so that on average `reseed_max` remain. New particles go into dead slots of the
fixed buffer (in slot order), at uniformly random positions in their cell, copying the
velocity, APIC matrix and colour of a particle already there (so colours stay categorical).
When the buffer has too few dead slots the request is cut short and `StepStats.overflow` is
raised.

Everything random is drawn from `jax.random.fold_in(PRNGKey(config.seed), step_index)`:
the same run gives the same particles, and a resumed run continues identically.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxflip import grid, surface
from jaxflip.config import Config


def reseed(x, v, affine, colour, alive, solid, step_index, config: Config):
    """Top up sparse interior cells and thin out crowded ones.

    Args:
      x, v: [N, d]; affine: [N, d, d] or [N, 0, 0]; colour: [N, 3]; alive: [N] bool;
      solid: [*shape] bool; step_index: [] int32 (seeds the randomness).

    Returns: (x, v, affine, colour, alive, added [] int32, removed [] int32, overflow [] bool).
    """
    with jax.named_scope("reseed"):
        n = x.shape[0]
        key = jax.random.fold_in(jax.random.PRNGKey(config.seed), step_index)
        key_remove, key_position = jax.random.split(key)
        cell = grid.cell_index(x, config)
        counts = surface.particle_counts(x, alive, config).reshape(-1)
        # Decide on the hat-weighted density (in particles per cell): the raw count in one
        # cell swings with every particle crossing a face, the weighted one does not.
        density = surface.particle_density(x, alive, config).reshape(-1)
        density = density * config.particles_per_cell

        # Thin out: a particle where the density exceeds max survives with probability
        # max / density.
        crowded = density[cell]
        keep_probability = jnp.where(
            crowded > config.reseed_max, config.reseed_max / jnp.maximum(crowded, 1e-6), 1.0
        )
        survive = jax.random.uniform(key_remove, (n,)) < keep_probability
        removed_mask = alive & ~survive
        alive = alive & survive

        # Top up: holes — cells below min whose neighbours are all well filled (>= 3/4 of
        # nominal) or solid — get back to nominal. Spray, sheets and the surface, whose
        # neighbours are sparse, are left alone: filling them would invent liquid.
        dense = (density >= 0.75 * config.particles_per_cell).reshape(config.shape)
        interior = (counts > 0) & surface.surrounded(dense | solid).reshape(-1)
        deficit = jnp.round(config.particles_per_cell - density).astype(jnp.int32)
        want = jnp.where(interior & (density < config.reseed_min), jnp.maximum(deficit, 0), 0)
        cumulative = jnp.cumsum(want)
        requested = cumulative[-1]
        # A representative particle per cell: the lowest-index live one.
        index = jnp.arange(n, dtype=jnp.int32)
        representative = jnp.full((config.n_cells,), n, jnp.int32)
        representative = representative.at[cell].min(jnp.where(alive, index, n))
        dead_slots = jnp.nonzero(~alive & ~removed_mask, size=n, fill_value=n)[0]
        available = jnp.sum(~alive & ~removed_mask)
        rank = index  # the rank-th new particle goes into the rank-th free slot
        active = (rank < requested) & (rank < available)
        target_cell = jnp.clip(
            jnp.searchsorted(cumulative, rank, side="right"), 0, config.n_cells - 1
        )
        source = jnp.clip(representative[target_cell], 0, n - 1)
        slot = jnp.where(active, dead_slots, n)  # n: out of range, dropped by the scatter

        ijk = jnp.stack(jnp.unravel_index(target_cell, config.shape), axis=1).astype(x.dtype)
        jitter = jax.random.uniform(key_position, (n, config.dim), x.dtype)
        new_x = jnp.asarray(config.origin, x.dtype) + (ijk + jitter) * config.dx
        x = x.at[slot].set(new_x, mode="drop")
        v = v.at[slot].set(v[source], mode="drop")
        affine = affine.at[slot].set(affine[source], mode="drop")
        colour = colour.at[slot].set(colour[source], mode="drop")
        alive = alive.at[slot].set(True, mode="drop")
        added = jnp.sum(active).astype(jnp.int32)
        overflow = requested > available
        return (
            x,
            v,
            affine,
            colour,
            alive,
            added,
            jnp.sum(removed_mask).astype(jnp.int32),
            overflow,
        )
