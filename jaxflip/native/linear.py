"""The hat-kernel splat and gather as linear maps of their values, each the other's transpose.

A transfer's tangent is linear in the transferred values, with the points held fixed:
G2P's in the face velocities (a gather), P2G's in the particle velocities (a splat). XLA
transposes its own stencil expression of that map into 2^d scatter-adds or gathers per
lattice, each with the stencil's weights recomputed. As primitives that JAX knows to be
linear, reverse mode transposes a gather into the splat kernel and a splat into the gather
kernel, one pass over the points each. The tangent by the points goes through the
interpolant's gradient (`gather_gradient`, a kernel too), and a splat's, transposed
(`splat_by_x`), through the same kernel on the cotangent fields. Together the transfers'
transposes had taken ~70 % of the thunk time of a 3D 32^3 rollout's gradient
(experiments/results/performance.md, section 37).

- `gather(x, fields, config, lattices)`: the L fields [M_l, C] interpolated at x [N, d],
  [N, C, L] (what `native.interpolate_faces` computes);
- `splat(x, values, config, lattices)`: values [N, L, C] splatted onto the L lattices, L
  arrays [M_l, C] (what `native.splat_faces` computes).

Both are linear in their second argument only: x enters as a constant (the caller's jvp
rule carries the points' own tangent). They lower to the kernels on the CPU and to the XLA
expression elsewhere; their own derivatives (forward mode through a transposed program, a
Hessian-vector product, say) are exact, from the gradient kernel and the XLA expression.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir

from jaxflip import grid
from jaxflip.config import Config


def attributes(config: Config, lattices) -> dict:
    """The hat kernels' attributes for the lattices ((shape, offset) pairs)."""
    return dict(
        shape=np.asarray([n for shape, _ in lattices for n in shape], np.int64),
        origin=np.asarray(config.origin, np.float64),
        offset=np.asarray([o for _, offset in lattices for o in offset], np.float64),
        dx=float(config.dx),
    )


def reference_gather(x, fields, config: Config, lattices) -> jnp.ndarray:
    """[N, C, L]: `grid.gather` of each field [M_l, C] on its lattice."""
    return jnp.stack(
        [
            grid.gather(f, grid.hat_stencil(x, config, *lattice))
            for f, lattice in zip(fields, lattices, strict=True)
        ],
        axis=-1,
    )


def reference_splat(x, values, config: Config, lattices) -> tuple:
    """L arrays [M_l, C]: `grid.scatter` of values[:, l] on lattice l."""
    return tuple(
        grid.scatter(values[:, l], grid.hat_stencil(x, config, *lattice))
        for l, lattice in enumerate(lattices)
    )


# --- the gather -------------------------------------------------------------------------

gather_p = Primitive("jaxflip_hat_gather")


def gather(x, fields, config: Config, lattices, targets) -> jnp.ndarray:
    """[N, C, L] gather of the L fields [M_l, C] at x [N, d], linear in the fields.

    targets: the kernels' (gather, splat, gather gradient) FFI names for x's dtype.
    """
    return gather_p.bind(x, *fields, config=config, lattices=lattices, targets=targets)


def _gather_shape(x, *fields, config, lattices, targets):
    del config, targets
    return jax.core.ShapedArray((x.shape[0], fields[0].shape[1], len(lattices)), x.dtype)


def _gather_kernel(x, *fields, config, lattices, targets):
    result = jax.ShapeDtypeStruct((x.shape[0], fields[0].shape[1], len(lattices)), x.dtype)
    call = jax.ffi.ffi_call(targets[0], result)
    return call(x, *fields, **attributes(config, lattices))


def _gather_xla(x, *fields, config, lattices, targets):
    del targets
    return reference_gather(x, fields, config, lattices)


def _gather_transpose(ct, x, *fields, config, lattices, targets):
    assert not ad.is_undefined_primal(x), "the gather is linear in its fields only"
    ct = ad.instantiate_zeros(ct)
    cts = splat(x, jnp.swapaxes(ct, 1, 2), config, lattices, targets)
    return (None, *cts)


def _gather_jvp(primals, tangents, *, config, lattices, targets):
    x, *fields = primals
    dx, *d_fields = (ad.instantiate_zeros(t) for t in tangents)
    value = gather(x, fields, config, lattices, targets)
    tangent = gather(x, d_fields, config, lattices, targets)
    slope = gather_gradient(x, tuple(fields), config, lattices, targets)
    return value, tangent + along_x(slope, dx)


def along_x(slope, dx) -> jnp.ndarray:
    """[N, C, L] sum_k slope[:, k] dx[:, k] for slope [N, d, C, L] and dx [N, d].

    Column by column: written as a product summed over d, reverse mode takes its transpose
    as a reduction over the short C and L axes, a library call that cost more than the
    gradient kernel."""
    dim, channels, count = slope.shape[1:]
    return jnp.stack(
        [
            jnp.stack(
                [sum(slope[:, k, j, l] * dx[:, k] for k in range(dim)) for l in range(count)],
                axis=1,
            )
            for j in range(channels)
        ],
        axis=1,
    )


# --- the splat --------------------------------------------------------------------------

splat_p = Primitive("jaxflip_hat_splat")
splat_p.multiple_results = True


def splat(x, values, config: Config, lattices, targets) -> tuple:
    """L arrays [M_l, C]: values [N, L, C] splatted from x [N, d], linear in the values."""
    return tuple(splat_p.bind(x, values, config=config, lattices=lattices, targets=targets))


def _splat_shape(x, values, *, config, lattices, targets):
    del config, targets
    return [
        jax.core.ShapedArray((math.prod(shape), values.shape[2]), x.dtype) for shape, _ in lattices
    ]


def _splat_kernel(x, values, *, config, lattices, targets):
    results = tuple(
        jax.ShapeDtypeStruct((math.prod(shape), values.shape[2]), x.dtype) for shape, _ in lattices
    )
    call = jax.ffi.ffi_call(targets[1], results)
    return tuple(call(x, values, **attributes(config, lattices)))


def _splat_xla(x, values, *, config, lattices, targets):
    del targets
    return reference_splat(x, values, config, lattices)


def _splat_transpose(cts, x, values, *, config, lattices, targets):
    assert not ad.is_undefined_primal(x), "the splat is linear in its values only"
    cts = tuple(ad.instantiate_zeros(ct) for ct in cts)
    return None, jnp.swapaxes(gather(x, cts, config, lattices, targets), 1, 2)


def _splat_jvp(primals, tangents, *, config, lattices, targets):
    x, values = primals
    dx, d_values = (ad.instantiate_zeros(t) for t in tangents)
    value = splat(x, values, config, lattices, targets)
    tangent = splat(x, d_values, config, lattices, targets)
    by_x = splat_by_x(x, values, dx, config, lattices, targets)
    return value, [t + b for t, b in zip(tangent, by_x, strict=True)]


# --- the splat's tangent by the points ------------------------------------------------------

splat_by_x_p = Primitive("jaxflip_hat_splat_by_x")
splat_by_x_p.multiple_results = True


def splat_by_x(x, values, dx, config: Config, lattices, targets) -> tuple:
    """L arrays [M_l, C]: the tangent of the splat of values [N, L, C] from x [N, d] along
    dx [N, d], sum_p (grad w_ip . dx_p) values_p; linear in dx.

    Evaluated (forward mode) it is the XLA expression's tangent; transposed (reverse mode)
    it is the gradient kernel on the cotangent fields, contracted with the values."""
    return tuple(
        splat_by_x_p.bind(x, values, dx, config=config, lattices=lattices, targets=targets)
    )


def _reference_splat_by_x(x, values, dx, config, lattices) -> tuple:
    _, tangent = jax.jvp(lambda x: reference_splat(x, values, config, lattices), (x,), (dx,))
    return tangent


def _splat_by_x_shape(x, values, dx, *, config, lattices, targets):
    return _splat_shape(x, values, config=config, lattices=lattices, targets=targets)


def _splat_by_x_xla(x, values, dx, *, config, lattices, targets):
    del targets
    return _reference_splat_by_x(x, values, dx, config, lattices)


def _splat_by_x_transpose(cts, x, values, dx, *, config, lattices, targets):
    assert not ad.is_undefined_primal(x) and not ad.is_undefined_primal(values), (
        "the splat's tangent by the points is linear in dx only"
    )
    cts = tuple(ad.instantiate_zeros(ct) for ct in cts)
    slope = gather_gradient(x, cts, config, lattices, targets)  # [N, d, C, L]
    channels, count = slope.shape[2:]
    ct_dx = jnp.stack(
        [
            sum(values[:, l, j] * slope[:, k, j, l] for l in range(count) for j in range(channels))
            for k in range(config.dim)
        ],
        axis=1,
    )
    return None, None, ct_dx


def _splat_by_x_jvp(primals, tangents, *, config, lattices, targets):
    # Second derivatives from the XLA expression.
    value = splat_by_x(*primals, config, lattices, targets)
    tangents = tuple(ad.instantiate_zeros(t) for t in tangents)
    _, tangent = jax.jvp(lambda *a: _reference_splat_by_x(*a, config, lattices), primals, tangents)
    return value, list(tangent)


# --- the gradient of the gather by the points ---------------------------------------------

gradient_p = Primitive("jaxflip_hat_gather_gradient")


def gather_gradient(x, fields, config: Config, lattices, targets) -> jnp.ndarray:
    """[N, d, C, L]: d/dx of the gather of the L fields [M_l, C] at x [N, d] [field units/m],
    0 along an axis where a point's lattice coordinate is outside (0, n - 1), as in
    `grid.weight_gradients` (the clipped coordinate does not move there)."""
    return gradient_p.bind(x, *fields, config=config, lattices=lattices, targets=targets)


def reference_gather_gradient(x, fields, config: Config, lattices) -> jnp.ndarray:
    """[N, d, C, L]: `grid.gather_gradient` of each channel of each field on its lattice."""
    per_lattice = []
    for field, lattice in zip(fields, lattices, strict=True):
        stencil = grid.hat_stencil(x, config, *lattice)
        channels = [
            grid.gather_gradient(field[:, j], stencil, config.dx) for j in range(field.shape[1])
        ]
        per_lattice.append(jnp.stack(channels, axis=2))  # [N, d, C]
    return jnp.stack(per_lattice, axis=3)


def _gradient_shape(x, *fields, config, lattices, targets):
    del targets
    shape = (x.shape[0], config.dim, fields[0].shape[1], len(lattices))
    return jax.core.ShapedArray(shape, x.dtype)


def _gradient_kernel(x, *fields, config, lattices, targets):
    shape = (x.shape[0], config.dim, fields[0].shape[1], len(lattices))
    call = jax.ffi.ffi_call(targets[2], jax.ShapeDtypeStruct(shape, x.dtype))
    return call(x, *fields, **attributes(config, lattices))


def _gradient_xla(x, *fields, config, lattices, targets):
    del targets
    return reference_gather_gradient(x, fields, config, lattices)


def _gradient_jvp(primals, tangents, *, config, lattices, targets):
    # Second derivatives from the XLA expression.
    x, *fields = primals
    value = gather_gradient(x, tuple(fields), config, lattices, targets)
    tangents = tuple(ad.instantiate_zeros(t) for t in tangents)
    _, tangent = jax.jvp(
        lambda x, *f: reference_gather_gradient(x, f, config, lattices), primals, tangents
    )
    return value, tangent


# --- registration -------------------------------------------------------------------------


def _batched(primitive):
    """vmap by a loop over the batch (`lax.map`), as the kernels' `vmap_method="sequential"`."""

    def rule(args, dims, **params):
        size = next(a.shape[d] for a, d in zip(args, dims, strict=True) if d is not None)
        moved = [
            jnp.broadcast_to(a, (size, *a.shape)) if d is None else jnp.moveaxis(a, d, 0)
            for a, d in zip(args, dims, strict=True)
        ]
        out = lax.map(lambda a: primitive.bind(*a, **params), moved)
        return out, ([0] * len(out) if primitive.multiple_results else 0)

    return rule


def _register(primitive, shape, kernel, xla, jvp, transpose=None):
    primitive.def_abstract_eval(shape)
    primitive.def_impl(functools.partial(_eager, primitive))
    multiple = primitive.multiple_results
    mlir.register_lowering(primitive, mlir.lower_fun(xla, multiple_results=multiple))
    mlir.register_lowering(
        primitive, mlir.lower_fun(kernel, multiple_results=multiple), platform="cpu"
    )
    ad.primitive_jvps[primitive] = jvp
    if transpose is not None:
        ad.primitive_transposes[primitive] = transpose
    batching.primitive_batchers[primitive] = _batched(primitive)


@functools.partial(jax.jit, static_argnums=0, static_argnames=("config", "lattices", "targets"))
def _eager(primitive, *args, config, lattices, targets):
    """An eager call: the primitive compiled alone (once per primitive, shapes and params)."""
    return primitive.bind(*args, config=config, lattices=lattices, targets=targets)


_register(gather_p, _gather_shape, _gather_kernel, _gather_xla, _gather_jvp, _gather_transpose)
_register(splat_p, _splat_shape, _splat_kernel, _splat_xla, _splat_jvp, _splat_transpose)
_register(gradient_p, _gradient_shape, _gradient_kernel, _gradient_xla, _gradient_jvp)
# Evaluated only in forward mode, as the XLA expression: no kernel computes it.
_register(
    splat_by_x_p,
    _splat_by_x_shape,
    _splat_by_x_xla,
    _splat_by_x_xla,
    _splat_by_x_jvp,
    _splat_by_x_transpose,
)
