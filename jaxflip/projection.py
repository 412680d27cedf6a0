"""Pressure projection: the thesis' Gas Project Non Divergent.

We find the pressure p (scaled by dt / rho, units m^2/s) that makes the face velocity
divergence-free on fluid cells,

    u <- u - grad p,     div u = 0 on FLUID cells,

with p = 0 on AIR cells (the free surface, Dirichlet) and no flux through solid faces
(Neumann). Multiplying the Poisson equation by dx^2 gives the system

    A p = b,   (A p)_c = sum over faces f of c of w_f (p_c - p_nb(f)),   b_c = -dx * sum_a d(w u)_a,

where `d(w u)_a` is the difference of the weighted velocities on the two `a`-faces of cell c
and `w_f` is the face's open fraction: 1 on open faces, 0 on solid faces, in between on faces
a collider cuts (Batty, Bertails & Bridson 2007: the weighted divergence sum_f w_f u_f is
what must vanish, and the pressure gradient corrects every face with w_f > 0). On non-fluid
cells A is the identity, so A is symmetric positive definite on a fixed-shape array
(jax-cfd's trick) and is never assembled: `apply_pressure_operator` is the matrix.

The solve is Jacobi-preconditioned conjugate gradients in a `lax.while_loop`, wrapped in
`lax.custom_linear_solve(..., symmetric=True)`: reverse mode solves one more system with the
same operator instead of differentiating through the iterations (implicit function theorem),
so gradients are exact to the solver tolerance and cost one extra solve.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxflip.config import Config
from jaxflip.transfer import MACVelocity


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PressureSystem:
    """The pressure operator of one step, as data.

    Attributes:
      fluid: [*shape] bool, cells where the Poisson equation is solved (FLUID cells that have
        at least one open face).
      face_weight: tuple of d face arrays, the open fraction of each face: 1 on open faces,
        0 on solid faces (no flux), in (0, 1) on faces a collider cuts.
      diagonal: [*shape] diagonal of A on fluid cells (1 elsewhere).
    """

    fluid: jax.Array
    face_weight: tuple
    diagonal: jax.Array


class SolveInfo(NamedTuple):
    iterations: jax.Array  # [] int32
    residual: jax.Array  # [] relative residual ||b - A x|| / ||b|| (recurrence estimate)


def _pad_axis(q: jnp.ndarray, axis: int) -> jnp.ndarray:
    pad = [(0, 0)] * q.ndim
    pad[axis] = (1, 1)
    return jnp.pad(q, pad)


def cell_gradient(q: jnp.ndarray, axis: int) -> jnp.ndarray:
    """Face differences q_i - q_{i-1} of a cell array, with q = 0 outside the domain.

    [*shape] -> face array of component `axis`.
    """
    return jnp.diff(_pad_axis(q, axis), axis=axis)


def face_divergence(u: MACVelocity, face_weight: tuple | None = None) -> jnp.ndarray:
    """[*shape] sum over axes of the face-velocity differences: dx * div u [m/s]; with
    `face_weight`, of the weighted velocities w * u (the flux through the open area)."""
    if face_weight is not None:
        u = tuple(w * c for w, c in zip(face_weight, u, strict=True))
    return sum(jnp.diff(c, axis=axis) for axis, c in enumerate(u))


def make_pressure_system(
    fluid: jnp.ndarray, solid_face: tuple, face_weight: tuple | None = None
) -> PressureSystem:
    """Build the operator for fluid cells `fluid` [*shape] bool and `solid_face` masks.

    `face_weight` (optional, d face arrays in [0, 1], 0 where `solid_face`) gives fractional
    open areas; by default every non-solid face is fully open.
    """
    dtype = jnp.result_type(float)
    if face_weight is None:
        face_weight = tuple((~s).astype(dtype) for s in solid_face)
    else:
        face_weight = tuple(
            jnp.where(s, 0.0, jnp.asarray(w, dtype))
            for s, w in zip(solid_face, face_weight, strict=True)
        )
    open_count = sum(
        w[tuple(slice(0, -1) if k == axis else slice(None) for k in range(fluid.ndim))]
        + w[tuple(slice(1, None) if k == axis else slice(None) for k in range(fluid.ndim))]
        for axis, w in enumerate(face_weight)
    )
    # A fluid cell walled in on every side has an all-zero row; it takes no part in the solve.
    fluid = fluid & (open_count > 0)
    diagonal = jnp.where(fluid, open_count, 1.0)
    return PressureSystem(fluid=fluid, face_weight=face_weight, diagonal=diagonal)


def apply_pressure_operator(p: jnp.ndarray, system: PressureSystem) -> jnp.ndarray:
    """A p: the dx^2-scaled negative Laplacian on fluid cells, identity elsewhere.

    Air neighbours enter with p = 0 (Dirichlet), solid faces carry no flux (Neumann).
    """
    q = jnp.where(system.fluid, p, 0.0)
    out = jnp.zeros_like(p)
    for axis, w in enumerate(system.face_weight):
        flux = w * cell_gradient(q, axis)
        out = out - jnp.diff(flux, axis=axis)
    return jnp.where(system.fluid, out, p)


def pressure_rhs(u: MACVelocity, system: PressureSystem, dx: float) -> jnp.ndarray:
    """b = -dx^2 div(w u) = -dx * (sum of weighted face differences) on fluid cells, 0
    elsewhere [m^2/s]."""
    return jnp.where(system.fluid, -dx * face_divergence(u, system.face_weight), 0.0)


def conjugate_gradient(matvec, b, precondition, tol: float, max_iter: int):
    """Preconditioned CG for SPD `matvec`, from x = 0, in a `lax.while_loop`.

    Stops when ||r|| <= tol * ||b|| or after `max_iter` iterations.
    Returns (x, SolveInfo). Not differentiable itself; use through `custom_linear_solve`.
    """

    def dot(a, c):
        return jnp.sum(a * c)

    b_norm2 = dot(b, b)
    threshold = (tol**2) * b_norm2
    x0 = jnp.zeros_like(b)
    z0 = precondition(b)
    rz0 = dot(b, z0)

    def cond(carry):
        k, _, _, _, _, r_norm2 = carry
        return (k < max_iter) & (r_norm2 > threshold)

    def body(carry):
        k, x, r, d, rz, _ = carry
        ad = matvec(d)
        d_ad = dot(d, ad)
        alpha = jnp.where(d_ad > 0, rz / jnp.where(d_ad > 0, d_ad, 1.0), 0.0)
        x = x + alpha * d
        r = r - alpha * ad
        z = precondition(r)
        rz_new = dot(r, z)
        beta = jnp.where(rz > 0, rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)
        d = z + beta * d
        return k + 1, x, r, d, rz_new, dot(r, r)

    k, x, _, _, _, r_norm2 = lax.while_loop(
        cond, body, (jnp.zeros((), jnp.int32), x0, b, z0, rz0, b_norm2)
    )
    safe_b = jnp.where(b_norm2 > 0, b_norm2, 1.0)
    residual = jnp.where(b_norm2 > 0, jnp.sqrt(r_norm2 / safe_b), 0.0)
    return x, SolveInfo(iterations=k, residual=residual)


def solve_pressure(
    b: jnp.ndarray, system: PressureSystem, config: Config
) -> tuple[jnp.ndarray, SolveInfo]:
    """Solve A p = b with implicit (adjoint-solve) gradients.

    Args:
      b: [*shape] right-hand side (0 off the fluid cells).

    Returns: p [*shape] (0 off the fluid cells) and the forward `SolveInfo`.
    """
    if config.preconditioner == "jacobi":
        inverse_diagonal = 1.0 / system.diagonal

        def precondition(r):
            return r * inverse_diagonal
    else:

        def precondition(r):
            return r

    def matvec(p):
        return apply_pressure_operator(p, system)

    def solve(mv, rhs):
        return conjugate_gradient(mv, rhs, precondition, config.cg_tol, config.cg_max_iter)

    p, info = lax.custom_linear_solve(matvec, b, solve, symmetric=True, has_aux=True)
    return p, info


def project(
    u: MACVelocity,
    fluid: jnp.ndarray,
    solid_face: tuple,
    config: Config,
    face_weight: tuple | None = None,
) -> tuple[MACVelocity, jnp.ndarray, SolveInfo]:
    """Make `u` divergence-free on the fluid cells (the weighted divergence with fractional
    `face_weight`).

    Args:
      u: MAC velocity [m/s] with solid faces already enforced.
      fluid: [*shape] bool fluid cells; solid_face: per-component solid face masks.
      face_weight: optional open fractions per face (see `make_pressure_system`).

    Returns:
      u_new: projected MAC velocity [m/s] (solid faces unchanged);
      p: [*shape] pressure times dt / rho [m^2/s] (0 on air and solid cells);
      info: CG iterations and relative residual.
    """
    with jax.named_scope("project"):
        system = make_pressure_system(fluid, solid_face, face_weight)
        b = pressure_rhs(u, system, config.dx)
        p, info = solve_pressure(b, system, config)
        p = jnp.where(system.fluid, p, 0.0)
        u_new = tuple(
            jnp.where(w > 0, c - cell_gradient(p, axis) / config.dx, c)
            for axis, (c, w) in enumerate(zip(u, system.face_weight, strict=True))
        )
        return u_new, p, info


def max_divergence(
    u: MACVelocity, fluid: jnp.ndarray, face_weight: tuple | None = None
) -> jnp.ndarray:
    """[] max over fluid cells of |div u| * dx [m/s] (0 when there is no fluid); with
    `face_weight`, of the weighted divergence the projection removes."""
    return jnp.max(jnp.where(fluid, jnp.abs(face_divergence(u, face_weight)), 0.0))
