"""Particle seeding and the thesis' colour function.

Seeding fills cells with jittered particles (the thesis' Points from Volume on a grid, with
jitter so FLIP does not lock into a lattice): with `k^d` particles per cell each cell is split
into `k^d` sub-cells and one particle is placed uniformly at random inside each; any other
count places that many uniformly random particles per cell. Everything is drawn from a JAX
PRNG key, so a seed gives the same particles on every machine.

The colour function (thesis 4.1.1): particles above a height are foam (white), the others
water (light blue). Colour later picks each particle's acceleration group.
"""

from __future__ import annotations

import math

import jax
import numpy as np

from jaxflip.state import FOAM_COLOUR, WATER_COLOUR


def _per_axis(particles_per_cell: int, dim: int) -> int | None:
    k = round(particles_per_cell ** (1.0 / dim))
    for candidate in (k - 1, k, k + 1):
        if candidate >= 1 and candidate**dim == particles_per_cell:
            return candidate
    return None


def seed_region(inside, low, high, dx: float, particles_per_cell: int, key) -> np.ndarray:
    """Jittered particles in the cells overlapping [low, high], selected by `inside`.

    With k^d particles per cell, a particle is kept when the centre of its sub-cell passes
    `inside` (so cut cells fill by whole sub-cells, alike along a flat edge) and is then
    pulled toward that centre until its own position passes too; with any other count, when
    its position passes.

    Args:
      inside: function [M, d] -> [M] bool selecting the region (e.g. a box or a ball).
      low, high: [d] bounding box of the region [m] (cell-aligned at multiples of dx).
      dx: cell size [m]; particles_per_cell: particles per full cell; key: PRNG key.

    Returns: [N, d] float64 host array of positions [m].
    """
    low = np.asarray(low, np.float64)
    high = np.asarray(high, np.float64)
    dim = low.shape[0]
    first = np.floor(low / dx + 1e-9).astype(int)
    last = np.ceil(high / dx - 1e-9).astype(int)
    cells = np.stack(
        np.meshgrid(*[np.arange(a, b) for a, b in zip(first, last, strict=True)], indexing="ij"),
        axis=-1,
    ).reshape(-1, dim)
    k = _per_axis(particles_per_cell, dim)
    jitter = np.asarray(
        jax.random.uniform(key, (cells.shape[0], particles_per_cell, dim)), np.float64
    )
    if k is not None:
        sub = np.stack(np.meshgrid(*[np.arange(k)] * dim, indexing="ij"), axis=-1)
        sub = sub.reshape(-1, dim)  # [k^d, d] sub-cell indices
        offsets = (sub[None, :, :] + jitter) / k
    else:
        offsets = jitter
    x = ((cells[:, None, :] + offsets) * dx).reshape(-1, dim)
    if k is None:
        return x[inside(x)]
    # With sub-cells, a particle is kept when its sub-cell's centre is inside, not its
    # jittered position: a region whose edge cuts a row of cells then fills every cell of
    # that row alike (by whole sub-cells) instead of leaving some of them empty at random,
    # which a resting tank filled to such a height felt as a bumpy surface and moved.
    centres = ((cells[:, None, :] + (sub[None, :, :] + 0.5) / k) * dx).reshape(-1, dim)
    keep = inside(centres)
    return _pulled_inside(x[keep], centres[keep], inside)


def _pulled_inside(x: np.ndarray, centres: np.ndarray, inside, halvings: int = 8):
    """[M, d] positions x moved toward their (inside) centres, halving the jitter of those
    still outside, so a kept particle never lies outside the region; after `halvings`
    halvings a particle still outside sits at its centre."""
    for _ in range(halvings):
        outside = ~inside(x)
        if not outside.any():
            return x
        x = np.where(outside[:, None], 0.5 * (x + centres), x)
    return np.where(inside(x)[:, None], x, centres)


def in_box(low, high):
    """Selector of the points inside the axis-aligned box [low, high)."""
    low = np.asarray(low, np.float64)
    high = np.asarray(high, np.float64)
    return lambda x: np.all((x >= low) & (x < high), axis=1)


def in_ball(centre, radius: float):
    """Selector of the points inside the ball |x - centre| < radius."""
    centre = np.asarray(centre, np.float64)
    return lambda x: np.sum((x - centre) ** 2, axis=1) < radius**2


def colour_by_height(x: np.ndarray, foam_height: float) -> np.ndarray:
    """[N, 3] thesis colour function: foam (white) where y > foam_height, water below."""
    foam = x[:, 1] > foam_height
    return np.where(foam[:, None], np.asarray(FOAM_COLOUR), np.asarray(WATER_COLOUR))


def count_per_cell_default(dim: int) -> int:
    """Default particles per cell: 2^d (2x2 in 2D, 2x2x2 in 3D)."""
    return int(math.pow(2, dim))
