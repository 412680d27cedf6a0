"""The staggered (MAC) grid: where each array lives and the (bi/tri)linear hat kernel.

Layout, for a grid of `shape = (n_0, ..., n_{d-1})` cells of size `dx` starting at `origin`:

- cell-centred arrays (pressure, cell types) have shape `shape`; cell `i` has its centre at
  `origin + (i + 1/2) dx`.
- velocity component `a` lives on the faces normal to axis `a`: an array of shape
  `shape` with `n_a + 1` along axis `a`; face `i` sits at `origin + i dx` along `a` and at
  the cell centre along the other axes. Faces `0` and `n_a` are the domain walls.

A MAC velocity is the tuple `(u_0, ..., u_{d-1})` of these face arrays.

The hat kernel: a point at lattice coordinate `s` (in units of `dx`, relative to node 0)
touches nodes `floor(s)` and `floor(s) + 1` along each axis with weights `1 - f` and `f`,
`f = s - floor(s)`; the 2^d products are the (bi/tri)linear weights, which sum to one.
Coordinates are clamped to the lattice, so a point in the half cell between the outermost
tangential node and the wall takes that node's value (constant extrapolation).
"""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from jaxflip.config import Config


def face_shape(shape: tuple[int, ...], axis: int) -> tuple[int, ...]:
    """Shape of the face array of velocity component `axis`."""
    return tuple(n + (1 if k == axis else 0) for k, n in enumerate(shape))


def face_offset(dim: int, axis: int) -> tuple[float, ...]:
    """Position of node 0 of the `axis`-face lattice relative to `origin`, in cells."""
    return tuple(0.0 if k == axis else 0.5 for k in range(dim))


CELL_OFFSET = 0.5  # cell centres sit half a cell in from the origin on every axis


def cell_centres(config: Config) -> np.ndarray:
    """[*shape, d] world positions of the cell centres [m] (host array)."""
    axes = [config.origin[k] + (np.arange(n) + 0.5) * config.dx for k, n in enumerate(config.shape)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def face_centres(config: Config, axis: int) -> np.ndarray:
    """[*face_shape, d] world positions of the `axis` faces [m] (host array)."""
    offset = face_offset(config.dim, axis)
    shape = face_shape(config.shape, axis)
    axes = [config.origin[k] + (np.arange(n) + offset[k]) * config.dx for k, n in enumerate(shape)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def zero_velocity(config: Config, dtype=None) -> tuple[jnp.ndarray, ...]:
    """A MAC velocity of zeros."""
    dtype = dtype or jnp.result_type(float)
    return tuple(jnp.zeros(face_shape(config.shape, a), dtype) for a in range(config.dim))


def strides(shape: tuple[int, ...]) -> tuple[int, ...]:
    """Row-major strides, for flat indices into an array of `shape`."""
    return tuple(math.prod(shape[k + 1 :]) for k in range(len(shape)))


class Stencil(NamedTuple):
    """The 2^d lattice nodes around each of N points and their hat-kernel weights.

    Kept as per-corner lists of [N] arrays rather than [N, 2^d] blocks: XLA:CPU fuses the
    per-corner index arithmetic into each 1D gather, which is an order of magnitude faster
    than materialising and gathering the stacked block.

    Attributes:
      index: 2^d arrays [N] int32, flat index of each corner node (row-major).
      weight: 2^d arrays [N], the corner weights (in [0, 1], summing to one per point).
      n_nodes: number of lattice nodes.
      corners: 2^d tuples of d bits, which side of the cell each corner is on per axis.
      frac: d arrays [N], the clamped lattice coordinate minus the lower node, in [0, 1].
      lower: d arrays [N] int32, the lower node index per axis.
      coord: d arrays [N], the unclamped lattice coordinate of the point per axis.
      inside: d arrays [N] bool, the point lies within the lattice span along that axis
        (else it was clamped and the weights do not change with the position there).
    """

    index: tuple
    weight: tuple
    n_nodes: int
    corners: tuple
    frac: tuple
    lower: tuple
    coord: tuple
    inside: tuple


def hat_stencil(
    x: jnp.ndarray, config: Config, lattice_shape: tuple[int, ...], offset: tuple[float, ...]
) -> Stencil:
    """Nodes and hat-kernel weights of points on a lattice.

    Args:
      x: [N, d] world positions [m].
      lattice_shape: nodes per axis of the lattice (cell or face shape).
      offset: position of node 0 relative to `config.origin`, in cells.
    """
    dim = config.dim
    stride = strides(lattice_shape)
    bases, fracs, coords, insides = [], [], [], []
    for k in range(dim):
        coord = (x[:, k] - config.origin[k]) / config.dx - offset[k]
        s = jnp.clip(coord, 0.0, lattice_shape[k] - 1.0)
        b = jnp.clip(jnp.floor(s), 0.0, lattice_shape[k] - 2.0)
        bases.append(b.astype(jnp.int32))
        fracs.append(s - b)
        coords.append(coord)
        insides.append((coord > 0.0) & (coord < lattice_shape[k] - 1.0))
    base = sum(bases[k] * stride[k] for k in range(dim))
    index, weight = [], []
    corners = tuple(itertools.product((0, 1), repeat=dim))
    for corner in corners:
        index.append(base + sum(corner[k] * stride[k] for k in range(dim)))
        weight.append(math.prod(fracs[k] if corner[k] else 1.0 - fracs[k] for k in range(dim)))
    return Stencil(
        tuple(index),
        tuple(weight),
        math.prod(lattice_shape),
        corners,
        tuple(fracs),
        tuple(bases),
        tuple(coords),
        tuple(insides),
    )


def face_stencil(x: jnp.ndarray, config: Config, axis: int) -> Stencil:
    """`hat_stencil` on the face lattice of velocity component `axis`."""
    return hat_stencil(x, config, face_shape(config.shape, axis), face_offset(config.dim, axis))


def cell_stencil(x: jnp.ndarray, config: Config) -> Stencil:
    """`hat_stencil` on the cell-centre lattice."""
    return hat_stencil(x, config, config.shape, (CELL_OFFSET,) * config.dim)


def gather(flat_field: jnp.ndarray, stencil: Stencil) -> jnp.ndarray:
    """Interpolate a flattened lattice array at the stencil's points.

    Args:
      flat_field: [M] or [M, C], the lattice array reshaped to one node axis (row-major).

    Returns: [N] or [N, C].
    """
    total = 0.0
    for index, weight in zip(stencil.index, stencil.weight, strict=True):
        w = weight if flat_field.ndim == 1 else weight[:, None]
        total = total + w * flat_field[index]
    return total


def weight_gradients(stencil: Stencil, dx: float) -> tuple:
    """Per corner, the [N, d] gradient of its weight with respect to the point [1/m]."""
    dim = len(stencil.frac)
    gradients = []
    for corner in stencil.corners:
        factors = [stencil.frac[k] if corner[k] else 1.0 - stencil.frac[k] for k in range(dim)]
        components = []
        for k in range(dim):
            others = math.prod(factors[j] for j in range(dim) if j != k)
            sign = 1.0 if corner[k] else -1.0
            components.append(jnp.where(stencil.inside[k], sign * others / dx, 0.0))
        gradients.append(jnp.stack(components, axis=1))
    return tuple(gradients)


def gather_gradient(flat_field: jnp.ndarray, stencil: Stencil, dx: float) -> jnp.ndarray:
    """[N, d] gradient of the interpolated field at the points [field units / m]."""
    total = 0.0
    for index, gradient in zip(stencil.index, weight_gradients(stencil, dx), strict=True):
        total = total + gradient * flat_field[index][:, None]
    return total


def node_offsets(stencil: Stencil, dx: float) -> tuple:
    """Per corner, the [N, d] vector from the point to the corner node, x_i - x_p [m]."""
    dim = len(stencil.frac)
    return tuple(
        jnp.stack(
            [(stencil.lower[k] + corner[k] - stencil.coord[k]) * dx for k in range(dim)], axis=1
        )
        for corner in stencil.corners
    )


def scatter(values: jnp.ndarray, stencil: Stencil) -> jnp.ndarray:
    """Splat per-point values onto a flattened lattice with the hat weights.

    Args:
      values: [N] or [N, C] per-point quantities.

    Returns: [M] or [M, C], the sums sum_p w_pk * values_p over the points touching node k.
    """
    channels = values[:, None] if values.ndim == 1 else values
    total = scatter_corners(tuple(w[:, None] * channels for w in stencil.weight), stencil)
    return total[:, 0] if values.ndim == 1 else total


def scatter_corners(contributions: tuple, stencil: Stencil) -> jnp.ndarray:
    """Splat a different [N, C] contribution to each corner node; returns [M, C].

    One scatter-add per corner, all into the same [M, C] buffer. Measured on XLA:CPU
    (experiments/results/performance.md) this beats a single [N, 2^d C] row scatter at the
    lower corner followed by shifted block sums: the row buffer is 2^d times larger than
    the result and the block sums stream through it 2^d times.
    """
    total = jnp.zeros((stencil.n_nodes, contributions[0].shape[1]), contributions[0].dtype)
    for index, rows in zip(stencil.index, contributions, strict=True):
        total = total.at[index].add(rows, mode="promise_in_bounds")
    return total


def cell_index(x: jnp.ndarray, config: Config) -> jnp.ndarray:
    """[N] int32 flat index of the cell containing each point (clamped to the grid)."""
    origin = jnp.asarray(config.origin, x.dtype)
    upper = jnp.asarray(config.shape, jnp.int32) - 1
    ijk = jnp.clip(jnp.floor((x - origin) / config.dx).astype(jnp.int32), 0, upper)
    stride = strides(config.shape)
    return sum(ijk[:, k] * stride[k] for k in range(config.dim))
