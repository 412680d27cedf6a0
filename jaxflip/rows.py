"""Reductions over the short last axis of per-particle arrays: [..., k] -> [...].

Written as explicit sums (and ands, ors) of the k columns instead of `jnp.sum(a, axis=1)`:
XLA:CPU (jax 0.10) hands a reduction over a minor axis of length 2-3 to a YNNPACK library
call that cannot fuse with the elementwise work around it. Measured in the dam-break step
at 3D 64^3 (experiments/results/performance.md), those calls took ~19 ms of a ~120 ms
step; the column form stays inside the surrounding loop fusion. The results are the same
sums, so values and gradients are unchanged.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp


def row_dot(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """[..., k], [..., k] -> [...], the row-wise dot product."""
    return functools.reduce(jnp.add, [a[..., k] * b[..., k] for k in range(a.shape[-1])])


def row_norm2(a: jnp.ndarray) -> jnp.ndarray:
    """[..., k] -> [...], the squared Euclidean norm of each row."""
    return row_dot(a, a)


def row_all(a: jnp.ndarray) -> jnp.ndarray:
    """[..., k] bool -> [...] bool, True where every entry of the row is."""
    return functools.reduce(jnp.logical_and, [a[..., k] for k in range(a.shape[-1])])


def row_any(a: jnp.ndarray) -> jnp.ndarray:
    """[..., k] bool -> [...] bool, True where some entry of the row is."""
    return functools.reduce(jnp.logical_or, [a[..., k] for k in range(a.shape[-1])])


def row_scale(s: jnp.ndarray, a: jnp.ndarray) -> jnp.ndarray:
    """[...], [..., k] -> [..., k]: each row of a times its s, a column at a time.

    `s[..., None] * a` gives the same products, but reverse mode transposes that broadcast
    into a sum over the short minor axis, the library call above; column by column the
    transpose is k products and their sum."""
    return jnp.stack([s * a[..., k] for k in range(a.shape[-1])], axis=-1)
