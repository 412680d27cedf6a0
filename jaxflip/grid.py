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


def hat_stencil(
    x: jnp.ndarray, config: Config, lattice_shape: tuple[int, ...], offset: tuple[float, ...]
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Flat node indices and hat-kernel weights of points on a lattice.

    Args:
      x: [N, d] world positions [m].
      lattice_shape: nodes per axis of the lattice (cell or face shape).
      offset: position of node 0 relative to `config.origin`, in cells.

    Returns:
      index: [N, 2^d] int32 flat indices into an array of `lattice_shape`.
      weight: [N, 2^d] weights in [0, 1], summing to one per point.
    """
    dim = config.dim
    origin = jnp.asarray(config.origin, x.dtype)
    shift = jnp.asarray(offset, x.dtype)
    upper = jnp.asarray([n - 1 for n in lattice_shape], x.dtype)
    s = jnp.clip((x - origin) / config.dx - shift, 0.0, upper)
    base = jnp.clip(jnp.floor(s), 0.0, upper - 1.0)
    frac = s - base
    base = base.astype(jnp.int32)
    stride = strides(lattice_shape)
    indices, weights = [], []
    for corner in itertools.product((0, 1), repeat=dim):
        flat = sum((base[:, k] + corner[k]) * stride[k] for k in range(dim))
        w = math.prod(frac[:, k] if corner[k] else 1.0 - frac[:, k] for k in range(dim))
        indices.append(flat)
        weights.append(w)
    return jnp.stack(indices, axis=1), jnp.stack(weights, axis=1)


def face_stencil(x: jnp.ndarray, config: Config, axis: int):
    """`hat_stencil` on the face lattice of velocity component `axis`."""
    return hat_stencil(x, config, face_shape(config.shape, axis), face_offset(config.dim, axis))


def cell_stencil(x: jnp.ndarray, config: Config):
    """`hat_stencil` on the cell-centre lattice."""
    return hat_stencil(x, config, config.shape, (CELL_OFFSET,) * config.dim)


def gather(flat_field: jnp.ndarray, index: jnp.ndarray, weight: jnp.ndarray) -> jnp.ndarray:
    """Interpolate a flattened lattice array at points.

    Args:
      flat_field: [M] or [M, C], the lattice array reshaped to one node axis (row-major).
      index, weight: [N, K] from `hat_stencil`.

    Returns: [N] or [N, C].
    """
    values = flat_field[index]  # [N, K] or [N, K, C]
    if values.ndim == 3:
        return jnp.einsum("nk,nkc->nc", weight, values)
    return jnp.sum(weight * values, axis=1)


def scatter(
    values: jnp.ndarray, index: jnp.ndarray, weight: jnp.ndarray, n_nodes: int
) -> jnp.ndarray:
    """Splat per-point values onto a flattened lattice with the hat weights.

    Args:
      values: [N] or [N, C] per-point quantities.
      index, weight: [N, K] from `hat_stencil`.
      n_nodes: number of lattice nodes M.

    Returns: [M] or [M, C], the weighted sums sum_p w_pk * values_p.
    """
    if values.ndim == 1:
        contrib = weight * values[:, None]
        out = jnp.zeros((n_nodes,), values.dtype)
        return out.at[index.reshape(-1)].add(contrib.reshape(-1))
    contrib = weight[:, :, None] * values[:, None, :]
    out = jnp.zeros((n_nodes, values.shape[1]), values.dtype)
    return out.at[index.reshape(-1)].add(contrib.reshape(-1, values.shape[1]))


def cell_index(x: jnp.ndarray, config: Config) -> jnp.ndarray:
    """[N] int32 flat index of the cell containing each point (clamped to the grid)."""
    origin = jnp.asarray(config.origin, x.dtype)
    upper = jnp.asarray(config.shape, jnp.int32) - 1
    ijk = jnp.clip(jnp.floor((x - origin) / config.dx).astype(jnp.int32), 0, upper)
    stride = strides(config.shape)
    return sum(ijk[:, k] * stride[k] for k in range(config.dim))
