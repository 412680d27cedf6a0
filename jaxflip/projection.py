"""Pressure projection: the thesis' Gas Project Non Divergent.

We find the pressure p (scaled by dt / rho, units m^2/s) that makes the face velocity
divergence-free on fluid cells,

    u <- u - grad p,     div u = 0 on FLUID cells,

with p = 0 on AIR cells (the free surface, Dirichlet) and no flux through solid faces
(Neumann). Multiplying the Poisson equation by dx^2 gives the system

    A p = b,   (A p)_c = sum over faces f of c of c_f (p_c - p_nb(f)),   b_c = -dx * sum_a d(w u)_a,

where `d(w u)_a` is the difference of the weighted velocities on the two `a`-faces of cell c
and `w_f` is the face's open fraction: 1 on open faces, 0 on solid faces, in between on faces
a collider cuts (Batty, Bertails & Bridson 2007: the weighted divergence sum_f w_f u_f is
what must vanish, and the pressure gradient corrects every face with w_f > 0). The face
coefficient is c_f = w_f, times 1/theta on the free surface with the ghost-fluid method. On
non-fluid cells A is the identity, so A is symmetric positive definite on a fixed-shape
array (jax-cfd's trick) and is never assembled: `apply_pressure_operator` is the matrix.

The solve is preconditioned conjugate gradients (a multigrid V-cycle by default, see
`multigrid`; or the diagonal, Jacobi) in a `lax.while_loop`, wrapped in
`lax.custom_linear_solve(..., symmetric=True)`: reverse mode solves one more system with the
same operator instead of differentiating through the iterations (implicit function theorem),
so gradients are exact to the solver tolerance and cost one extra solve. On the CPU the
multigrid-preconditioned solve runs as one compiled call by default
(`Config.multigrid_kernel`, `multigrid.native_solve`); the iteration is the same.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.ad_checkpoint import checkpoint_name

from jaxflip.config import Config
from jaxflip.transfer import MACVelocity

# Name of the solved pressure in checkpointed code: rollouts keep it as a residual so that
# recomputing a step for its gradient does not redo the CG solve.
PRESSURE_NAME = "jaxflip_pressure"


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PressureSystem:
    """The pressure operator of one step, as data.

    Attributes:
      fluid: [*shape] bool, cells where the Poisson equation is solved (FLUID cells that have
        at least one open face).
      air: [*shape] bool, AIR cells (Dirichlet p = 0); cells neither fluid nor air are solid.
      face_weight: tuple of d face arrays, the open fraction of each face: 1 on open faces,
        0 on solid faces (no flux), in (0, 1) on faces a collider cuts.
      coefficient: tuple of d face arrays, the face coefficients of A: the open fraction,
        times 1/theta on fluid-air faces with the ghost-fluid free surface.
      gradient_scale: tuple of d face arrays multiplying grad p in the velocity correction
        (1 on open faces, 1/theta on ghost-fluid surface faces, 0 on solid faces).
      diagonal: [*shape] diagonal of A on fluid cells (1 elsewhere).
    """

    fluid: jax.Array
    air: jax.Array
    face_weight: tuple
    coefficient: tuple
    gradient_scale: tuple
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


def _face_sum(weights: tuple, ndim: int) -> jnp.ndarray:
    """[*shape] sum over each cell's 2d faces of a per-face quantity."""
    return sum(
        w[tuple(slice(0, -1) if k == axis else slice(None) for k in range(ndim))]
        + w[tuple(slice(1, None) if k == axis else slice(None) for k in range(ndim))]
        for axis, w in enumerate(weights)
    )


def make_pressure_system(
    fluid: jnp.ndarray,
    solid_face: tuple | None = None,
    face_weight: tuple | None = None,
    *,
    weights: tuple | None = None,
    air: jnp.ndarray | None = None,
    ghost_scale: tuple | None = None,
) -> PressureSystem:
    """Build the operator.

    Args:
      fluid: [*shape] bool fluid cells.
      solid_face: per-component bool solid face masks (0/1 open-face weights by default).
      face_weight: optional open fractions in [0, 1] per face (fractional faces cut by a
        collider); forced to 0 on `solid_face`.
      weights: the face coefficients directly (used for the coarse multigrid levels).
      air: [*shape] bool air cells (default: non-fluid cells with an open face).
      ghost_scale: per-component face factors 1/theta for the ghost-fluid surface
        (default 1: the binary free surface).
    """
    dtype = jnp.result_type(float)
    if weights is None:
        if face_weight is None:
            weights = tuple((~s).astype(dtype) for s in solid_face)
        else:
            weights = tuple(
                jnp.where(s, 0.0, jnp.asarray(w, dtype))
                for s, w in zip(solid_face, face_weight, strict=True)
            )
    open_count = _face_sum(weights, fluid.ndim)
    # A fluid cell walled in on every side has an all-zero row; it takes no part in the solve.
    fluid = fluid & (open_count > 0)
    air = (~fluid & (open_count > 0)) if air is None else (air & ~fluid)
    if ghost_scale is None:
        coefficient = tuple(weights)
        gradient_scale = tuple((w > 0).astype(dtype) for w in weights)
    else:
        coefficient = tuple(w * g for w, g in zip(weights, ghost_scale, strict=True))
        gradient_scale = tuple(
            jnp.where(w > 0, g, 0.0) for w, g in zip(weights, ghost_scale, strict=True)
        )
    diagonal = jnp.where(fluid, _face_sum(coefficient, fluid.ndim), 1.0)
    return PressureSystem(
        fluid=fluid,
        air=air,
        face_weight=tuple(weights),
        coefficient=coefficient,
        gradient_scale=gradient_scale,
        diagonal=diagonal,
    )


def ghost_fluid_scale(
    fluid: jnp.ndarray,
    air: jnp.ndarray,
    phi: jnp.ndarray,
    theta_min: float,
    beyond_air: bool = False,
) -> tuple:
    """Per-component face factors 1/theta of the ghost-fluid free surface (Gibou et al. 2002,
    Enright et al. 2003).

    On a face between a fluid cell and an air cell the surface p = 0 is placed at the
    fraction theta = phi_f / (phi_f - phi_a) of the way from the fluid centre (phi_f < 0 <
    phi_a), clamped to [theta_min, 1]; the flux through the face is then (p_f - 0) / theta.
    With `beyond_air` (the averaged SDF, whose fluid cells lie inside the level set by more
    than theta_min cells, so no surface face needs the clamp) an air cell that is still
    inside the level set but nearer its zero than the fluid cell gets the zero of phi's
    linear extrapolation beyond its centre (theta > 1, at most 1 / theta_min): along a level
    surface two such cells barely couple, where p = 0 at the air centre would push the liquid
    sideways. Otherwise the rule stays continuous as particles move: a fluid cell whose
    centre is outside the level set (phi_f >= 0) has its surface at the centre (theta_min),
    and an air cell inside it (without `beyond_air`), or deeper inside than the fluid cell,
    has it at the air centre (theta = 1, the binary case). The factor is positive and only
    changes the diagonal and the couplings to p = 0, so the operator stays symmetric
    positive definite.

    Args:
      fluid, air: [*shape] bool; phi: [*shape] liquid signed distance at cell centres [m]
        (negative inside).
    """
    scales = []
    for axis in range(fluid.ndim):

        def faces(a, fill, axis=axis):
            pad = [(0, 0)] * a.ndim
            pad[axis] = (1, 1)
            padded = jnp.pad(a, pad, constant_values=fill)
            lo = tuple(slice(0, -1) if k == axis else slice(None) for k in range(a.ndim))
            hi = tuple(slice(1, None) if k == axis else slice(None) for k in range(a.ndim))
            return padded[lo], padded[hi]

        fluid_lo, fluid_hi = faces(fluid, False)
        air_lo, air_hi = faces(air, False)
        phi_lo, phi_hi = faces(phi, 0.0)
        fluid_below = fluid_lo & air_hi
        surface = fluid_below | (air_lo & fluid_hi)
        phi_f = jnp.where(fluid_below, phi_lo, phi_hi)
        phi_a = jnp.where(fluid_below, phi_hi, phi_lo)
        # The zero of phi's linear extrapolation along the face: between the centres when the
        # air cell is outside (theta <= 1), beyond it when the air cell is still inside but
        # nearer the surface (theta > 1: a weaker link, none along a level surface).
        crossing = surface & (phi_f < 0) & (phi_a > (phi_f if beyond_air else 0.0))
        gap = jnp.where(crossing, phi_f - phi_a, -1.0)  # double where: no 0/0 elsewhere
        theta = jnp.where(crossing, phi_f / gap, 1.0)
        theta = jnp.where(surface & (phi_f >= 0), theta_min, theta)
        theta = jnp.clip(theta, theta_min, 1.0 / theta_min if beyond_air else 1.0)
        scales.append(1.0 / theta)
    return tuple(scales)


def apply_pressure_operator(p: jnp.ndarray, system: PressureSystem) -> jnp.ndarray:
    """A p: the dx^2-scaled negative Laplacian on fluid cells, identity elsewhere.

    (A p)_c = sum over the 2d faces f of c of c_f (p_c - p_nb(f)). Air neighbours enter with
    p = 0 (Dirichlet), solid faces carry no flux (c_f = 0, Neumann). Written as one zero
    pad of p and 2d slices of it: on XLA:CPU that is 1.4x faster at 64^3 than a pad and a
    difference per axis, and the V-cycle, made of these, 1.7x (performance.md).
    """
    q = jnp.where(system.fluid, p, 0.0)
    padded = jnp.pad(q, 1)
    out = jnp.zeros_like(p)
    for axis, w in enumerate(system.coefficient):
        for start, faces in ((0, slice(0, -1)), (2, slice(1, None))):  # lower, upper face
            neighbour = tuple(
                slice(start, start + n) if k == axis else slice(1, 1 + n)
                for k, n in enumerate(p.shape)
            )
            face = tuple(faces if k == axis else slice(None) for k in range(p.ndim))
            out = out + w[face] * (q - padded[neighbour])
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


def _preconditioner(system: PressureSystem, config: Config):
    """r -> M^-1 r for the XLA conjugate gradients: Jacobi, the XLA V-cycle, or none."""
    if config.preconditioner == "jacobi":
        inverse_diagonal = 1.0 / system.diagonal
        return lambda r: r * inverse_diagonal
    if config.preconditioner == "multigrid":
        from jaxflip import multigrid  # multigrid builds on this module

        return multigrid.make_preconditioner(system, sweeps=config.mg_sweeps)
    return lambda r: r


def solve_pressure(
    b: jnp.ndarray, system: PressureSystem, config: Config
) -> tuple[jnp.ndarray, SolveInfo]:
    """Solve A p = b with implicit (adjoint-solve) gradients.

    Args:
      b: [*shape] right-hand side (0 off the fluid cells).

    Returns: p [*shape] (0 off the fluid cells) and the forward `SolveInfo`.
    """

    def matvec(p):
        return apply_pressure_operator(p, system)

    if config.preconditioner == "multigrid" and config.multigrid_kernel == "native":
        from jaxflip import multigrid  # multigrid builds on this module

        solve = multigrid.native_solve(system, config)
    else:
        precondition = _preconditioner(system, config)

        def solve(mv, rhs):
            return conjugate_gradient(mv, rhs, precondition, config.cg_tol, config.cg_max_iter)

    p, info = lax.custom_linear_solve(matvec, b, solve, symmetric=True, has_aux=True)
    return p, info


def project(
    u: MACVelocity,
    fluid: jnp.ndarray,
    solid_face: tuple,
    config: Config,
    *,
    phi: jnp.ndarray | None = None,
    divergence_target: jnp.ndarray | None = None,
    face_weight: tuple | None = None,
) -> tuple[MACVelocity, jnp.ndarray, SolveInfo]:
    """Make `u` divergence-free on the fluid cells.

    Args:
      u: MAC velocity [m/s] with solid faces already enforced.
      fluid: [*shape] bool fluid cells; solid_face: per-component solid face masks.
      phi: [*shape] liquid signed distance [m]; with `config.free_surface == "ghost"` it
        places the p = 0 surface between cell centres (ghost fluid), else unused.
      divergence_target: optional [*shape] div u wanted after projection [1/s] (0 when
        omitted): positive values make crowded cells expand (volume correction).
      face_weight: optional open fractions per face (see `make_pressure_system`).

    Returns:
      u_new: projected MAC velocity [m/s] (solid faces unchanged);
      p: [*shape] pressure times dt / rho [m^2/s] (0 on air and solid cells);
      info: CG iterations and relative residual.
    """
    with jax.named_scope("project"):
        system = make_pressure_system(fluid, solid_face, face_weight)
        if config.free_surface == "ghost":
            if phi is None:
                raise ValueError("the ghost-fluid free surface needs the liquid SDF phi")
            scale = ghost_fluid_scale(
                system.fluid,
                system.air,
                phi,
                config.ghost_theta_min,
                beyond_air=config.surface_sdf == "averaged",
            )
            system = make_pressure_system(
                fluid, solid_face, face_weight, air=system.air, ghost_scale=scale
            )
        b = pressure_rhs(u, system, config.dx)
        if divergence_target is not None:
            b = b + jnp.where(system.fluid, config.dx**2 * divergence_target, 0.0)
        p, info = solve_pressure(b, system, config)
        p = checkpoint_name(jnp.where(system.fluid, p, 0.0), PRESSURE_NAME)
        u_new = tuple(
            c - g * cell_gradient(p, axis) / config.dx
            for axis, (c, g) in enumerate(zip(u, system.gradient_scale, strict=True))
        )
        return u_new, p, info


def max_divergence(
    u: MACVelocity,
    fluid: jnp.ndarray,
    *,
    target: jnp.ndarray | None = None,
    dx: float = 1.0,
    face_weight: tuple | None = None,
) -> jnp.ndarray:
    """[] max over fluid cells of |div(w u) - target| * dx [m/s] (0 when there is no
    fluid): how far the projection is from the divergence it was asked for (0 by default);
    with `face_weight`, of the weighted divergence the projection removes."""
    error = face_divergence(u, face_weight)
    if target is not None:
        error = error - dx * target
    return jnp.max(jnp.where(fluid, jnp.abs(error), 0.0))
