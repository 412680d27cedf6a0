"""Geometric multigrid V-cycle as a conjugate-gradient preconditioner (MGPCG).

McAdams, Sifakis & Teran, "A parallel multigrid Poisson solver for fluids simulation on
large grids" (SCA 2010): Jacobi-preconditioned CG needs O(n) iterations on an n-cell-wide
grid, while CG preconditioned by one multigrid V-cycle needs a nearly constant number.

The hierarchy is rebuilt inside the step from the fine pressure system (cheap reductions):

- cells: a coarse cell is AIR (Dirichlet) if any of its 2^d children is air, else FLUID if
  any child is fluid, else SOLID — Dirichlet first keeps every coarse problem
  non-singular;
- faces: a coarse face's coefficient is the mean of the 2^(d-1) fine face coefficients it
  covers (solid = 0, open = 1; fractional or ghost-fluid values average the same way);
- transfers: cell-centred (bi/tri)linear prolongation P (weights 3/4, 1/4 per axis, clamped
  at the domain walls) and restriction R = 2^(2-d) P^T, which is the averaging restriction
  rescaled to the coarse grid's dx^2-scaled equation;
- smoothing: damped Jacobi (omega = 2/3), `sweeps` before and after the coarse correction,
  `coarse_sweeps` Jacobi sweeps on the coarsest level;
- the bottom of the cycle: from the first level with at most `DENSE_CELLS` cells down, the
  cycle is a fixed linear map of that level's residual, so it is tabulated once per solve
  as a dense matrix (the cycle applied to each unit vector) and applied as one product.
  The result is the same operator; only the many tiny kernels and loop iterations of the
  coarse levels are gone (the 24 sweeps on the 4 x 4 level of a 128 x 128 grid took as
  long as the fine level's smoothing).

Every piece is linear and R is proportional to P^T, with the same smoother before and
after, so the V-cycle is a fixed symmetric positive definite operator: a valid CG
preconditioner, and the adjoint solve of `lax.custom_linear_solve` uses it unchanged.

With `Config.multigrid_kernel == "native"` (the default) the hierarchy is still built here,
but the whole preconditioned CG runs in one compiled call (`jaxflip.native.mgpcg`, see
`native_solve`): the same cycle down to the coarsest level (no tabulated bottom: in C++
the tiny levels cost next to nothing), the same iterates up to float rounding. Unlike the
XLA cycle, which computes every cell of every level, the kernel only visits each row's span
of solved cells.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import lax

from jaxflip.projection import PressureSystem, apply_pressure_operator, make_pressure_system

OMEGA = 2.0 / 3.0  # Jacobi damping: smooths the high frequencies of the 2d+1 point stencil
COARSE_SWEEPS = 24  # Jacobi sweeps on the coarsest level (at most 7 cells along an axis)
# Levels this small (and all below them) are applied as one tabulated matrix. Building the
# table costs a batched cycle per unit vector, every solve: at 256 cells (16 x 16) that cost
# more than it saved at 2D 128^2 (6.9 vs 5.4 ms per step); 64 gains at every size measured.
DENSE_CELLS = 64


def coarse_shape(shape: tuple[int, ...]) -> tuple[int, ...]:
    return tuple((n + 1) // 2 for n in shape)


def level_shapes(shape: tuple[int, ...], coarsest: int = 4) -> list[tuple[int, ...]]:
    """Grid shapes from fine to coarse; coarsen while every axis has >= 2 * coarsest cells."""
    shapes = [tuple(shape)]
    while min(shapes[-1]) >= 2 * coarsest:
        shapes.append(coarse_shape(shapes[-1]))
    return shapes


def _pad_to_even(a: jnp.ndarray, value) -> jnp.ndarray:
    pad = [(0, n % 2) for n in a.shape]
    return jnp.pad(a, pad, constant_values=value)


def _pair_reduce(a: jnp.ndarray, axis: int, op) -> jnp.ndarray:
    """Combine neighbouring pairs (2i, 2i+1) along `axis` (length must be even)."""
    shape = a.shape[:axis] + (a.shape[axis] // 2, 2) + a.shape[axis + 1 :]
    return op(a.reshape(shape), axis=axis + 1)


def coarsen_cells(fluid: jnp.ndarray, air: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Coarse (fluid, air) masks: air wins over fluid, fluid over solid."""
    fluid = _pad_to_even(fluid, False)
    air = _pad_to_even(air, False)  # padding cells count as solid
    for axis in range(fluid.ndim):
        fluid = _pair_reduce(fluid, axis, jnp.any)
        air = _pair_reduce(air, axis, jnp.any)
    return fluid & ~air, air


def coarsen_faces(weight: jnp.ndarray, axis: int) -> jnp.ndarray:
    """Coarse face coefficients of component `axis` from the fine ones (mean of the covered
    fine faces; faces outside the fine grid count as solid)."""
    ndim = weight.ndim
    n_fine = weight.shape[axis] - 1  # fine cells along the axis
    n_coarse = (n_fine + 1) // 2
    # Coarse face I sits on fine face 2I; pad so fine face 2 * n_coarse exists (a wall).
    pad = [(0, 0)] * ndim
    pad[axis] = (0, 2 * n_coarse + 1 - weight.shape[axis])
    w = jnp.pad(weight, pad)
    index = [slice(None)] * ndim
    index[axis] = slice(0, None, 2)
    w = w[tuple(index)]
    for other in range(ndim):
        if other != axis:
            w = _pair_reduce(_pad_to_even_axis(w, other), other, jnp.mean)
    return w


def _pad_to_even_axis(a: jnp.ndarray, axis: int) -> jnp.ndarray:
    pad = [(0, 0)] * a.ndim
    pad[axis] = (0, a.shape[axis] % 2)
    return jnp.pad(a, pad)


def _take(a, axis, sl):
    index = [slice(None)] * a.ndim
    index[axis] = sl
    return a[tuple(index)]


def prolong_axis(c: jnp.ndarray, axis: int, n_fine: int) -> jnp.ndarray:
    """Cell-centred linear interpolation along `axis`: coarse length N -> fine `n_fine`."""
    lower = jnp.concatenate([_take(c, axis, slice(0, 1)), _take(c, axis, slice(0, -1))], axis)
    upper = jnp.concatenate([_take(c, axis, slice(1, None)), _take(c, axis, slice(-1, None))], axis)
    even = 0.75 * c + 0.25 * lower
    odd = 0.75 * c + 0.25 * upper
    fine = jnp.stack([even, odd], axis=axis + 1)
    shape = c.shape[:axis] + (2 * c.shape[axis],) + c.shape[axis + 1 :]
    return _take(fine.reshape(shape), axis, slice(0, n_fine))


def restrict_axis(f: jnp.ndarray, axis: int, n_coarse: int) -> jnp.ndarray:
    """The transpose of `prolong_axis`: fine length n -> coarse `n_coarse`."""
    pad = [(0, 0)] * f.ndim
    pad[axis] = (0, 2 * n_coarse - f.shape[axis])
    f = jnp.pad(f, pad)
    even = _take(f, axis, slice(0, None, 2))
    odd = _take(f, axis, slice(1, None, 2))
    zero = jnp.zeros_like(_take(even, axis, slice(0, 1)))
    # Transposes of the clamped shifts in `prolong_axis`.
    t_lower = jnp.concatenate([_take(even, axis, slice(1, None)), zero], axis)
    t_lower = t_lower + jnp.concatenate(
        [_take(even, axis, slice(0, 1)), jnp.zeros_like(_take(even, axis, slice(1, None)))], axis
    )
    t_upper = jnp.concatenate([zero, _take(odd, axis, slice(0, -1))], axis)
    t_upper = t_upper + jnp.concatenate(
        [jnp.zeros_like(_take(odd, axis, slice(0, -1))), _take(odd, axis, slice(-1, None))], axis
    )
    return 0.75 * (even + odd) + 0.25 * (t_lower + t_upper)


def prolong(c: jnp.ndarray, fine_shape: tuple[int, ...]) -> jnp.ndarray:
    for axis, n in enumerate(fine_shape):
        c = prolong_axis(c, axis, n)
    return c


def restrict(f: jnp.ndarray, coarse: tuple[int, ...]) -> jnp.ndarray:
    """2^(2-d) P^T f: the residual of the fine dx^2-scaled system as the coarse one's rhs."""
    for axis, n in enumerate(coarse):
        f = restrict_axis(f, axis, n)
    return f * 2.0 ** (2 - f.ndim)


def build_hierarchy(system: PressureSystem, coarsest: int = 4) -> list[PressureSystem]:
    """Fine-to-coarse list of pressure systems (see the module docstring)."""
    levels = [system]
    shapes = level_shapes(system.fluid.shape, coarsest)
    fluid, air = system.fluid, system.air
    weights = system.coefficient
    for _ in shapes[1:]:
        fluid, air = coarsen_cells(fluid, air)
        weights = tuple(coarsen_faces(w, axis) for axis, w in enumerate(weights))
        levels.append(make_pressure_system(fluid, weights=weights, air=air))
    return levels


def jacobi(
    system: PressureSystem, r: jnp.ndarray, z: jnp.ndarray | None, sweeps: int
) -> jnp.ndarray:
    """`sweeps` damped Jacobi sweeps on A z = r (0 off the fluid cells); z = None starts
    from zero, whose first sweep needs no operator application (A 0 = 0)."""
    inverse_diagonal = jnp.where(system.fluid, OMEGA / system.diagonal, 0.0)

    def sweep(_, z):
        return z + inverse_diagonal * (r - apply_pressure_operator(z, system))

    if z is None:
        z, sweeps = inverse_diagonal * r, sweeps - 1
    # A rolled loop keeps the compiled V-cycle small (many sweeps on the coarsest level);
    # unrolling the two sweeps of the fine levels measured no faster.
    return lax.fori_loop(0, sweeps, sweep, z)


def v_cycle(
    levels: list[PressureSystem],
    r: jnp.ndarray,
    sweeps: int = 2,
    coarse_sweeps: int = COARSE_SWEEPS,
    level: int = 0,
    bottom: tuple[int, jnp.ndarray] | None = None,
) -> jnp.ndarray:
    """z = M^-1 r for the system levels[level], by one V-cycle from z = 0.

    Args:
      bottom: optional (level, matrix) from `dense_bottom`: at that level the rest of the
        cycle is the tabulated matrix.
    """
    system = levels[level]
    if bottom is not None and level == bottom[0]:
        return (r.reshape(-1) @ bottom[1]).reshape(r.shape)
    if level == len(levels) - 1:
        return jacobi(system, r, None, coarse_sweeps)
    z = jacobi(system, r, None, sweeps)
    residual = jnp.where(system.fluid, r - apply_pressure_operator(z, system), 0.0)
    coarse = levels[level + 1]
    r_coarse = jnp.where(coarse.fluid, restrict(residual, coarse.fluid.shape), 0.0)
    e_coarse = v_cycle(levels, r_coarse, sweeps, coarse_sweeps, level + 1, bottom)
    z = z + jnp.where(system.fluid, prolong(e_coarse, r.shape), 0.0)
    return jacobi(system, r, z, sweeps)


def dense_bottom(
    levels: list[PressureSystem],
    sweeps: int = 2,
    coarse_sweeps: int = COARSE_SWEEPS,
    max_cells: int = DENSE_CELLS,
) -> tuple[int, jnp.ndarray] | None:
    """(level, T) with T [n, n] the V-cycle from `level` down as a matrix, z = r @ T, for the
    first level of at most `max_cells` cells; None when that is the finest level (there is
    nothing to save) or no level is that small.

    Row i of T is the cycle applied to the i-th unit vector, so r @ T = sum_i r_i M^-1 e_i
    is exactly the cycle of r (up to rounding), symmetric or not.
    """
    small = [k for k, system in enumerate(levels) if system.fluid.size <= max_cells]
    if not small or small[0] == 0:
        return None
    start = small[0]
    shape = levels[start].fluid.shape
    n = math.prod(shape)
    basis = jnp.eye(n, dtype=levels[start].diagonal.dtype).reshape((n, *shape))
    table = jax.vmap(lambda e: v_cycle(levels, e, sweeps, coarse_sweeps, start).reshape(-1))(basis)
    return start, table


def kernel_levels(levels: list[PressureSystem]) -> list[tuple]:
    """The hierarchy as the compiled V-cycle takes it: per level (the diagonal on the solved
    cells and 0 elsewhere, the d face coefficients). The kernel divides by the diagonal
    itself where it smooths: one array fewer to read in every sweep."""
    return [(jnp.where(s.fluid, s.diagonal, 0.0), *s.coefficient) for s in levels]


def make_preconditioner(
    system: PressureSystem,
    sweeps: int = 2,
    coarsest: int = 4,
    kernel: str = "xla",
    levels: list[PressureSystem] | None = None,
):
    """The V-cycle preconditioner r -> M^-1 r of `system`.

    Args:
      kernel: "xla" - the cycle as jax.numpy code (`v_cycle`); "native" - the compiled
        kernel of `jaxflip.native` on the CPU (the same operator up to float rounding; the
        XLA cycle elsewhere, and where the kernel cannot be built).
      levels: the hierarchy, when the caller has built it already (`build_hierarchy`).
    """
    levels = build_hierarchy(system, coarsest) if levels is None else levels
    bottom = dense_bottom(levels, sweeps)

    def xla_cycle(r):
        return v_cycle(levels, r, sweeps, bottom=bottom)

    if kernel == "xla":
        return xla_cycle
    from jaxflip import native  # native builds on grid, rows and config only

    arrays = kernel_levels(levels)

    def precondition(r):
        # The tabulated bottom feeds only the XLA branch: where the kernel runs, it is dead
        # code that XLA removes.
        return native.v_cycle(r, arrays, sweeps, COARSE_SWEEPS, OMEGA, default=xla_cycle)

    return precondition


def native_solve(system: PressureSystem, config):
    """The `solve` of `lax.custom_linear_solve` for `system` with the compiled MGPCG kernel.

    The operator is `system`'s, so the matvec that `custom_linear_solve` passes is only used
    by the XLA fallback: with `symmetric=True` its transpose solve (reverse mode) and its
    tangent solves (forward mode) are all solves with this same operator. On platforms
    other than the CPU, and where the kernel cannot be built, the solve is
    `projection.conjugate_gradient` with the XLA V-cycle.
    """
    from jaxflip import native
    from jaxflip.projection import SolveInfo, conjugate_gradient

    levels = build_hierarchy(system)
    precondition = make_preconditioner(system, config.mg_sweeps, levels=levels)
    arrays = kernel_levels(levels)

    def solve(matvec, rhs):
        def xla(rhs):
            x, info = conjugate_gradient(
                matvec, rhs, precondition, config.cg_tol, config.cg_max_iter
            )
            return x, info.iterations, info.residual

        x, iterations, residual = native.mgpcg(
            rhs,
            arrays,
            config.mg_sweeps,
            COARSE_SWEEPS,
            OMEGA,
            config.cg_tol,
            config.cg_max_iter,
            xla,
        )
        return x, SolveInfo(iterations=iterations, residual=residual)

    return solve
