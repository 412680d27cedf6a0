"""One FLIP step, operator by operator, in the order of the thesis' Houdini network.

A substep of length dt does (Zhu & Bridson 2005; Bridson, *Fluid Simulation for Computer
Graphics*, 2nd ed. 2015; thesis ch. 4):

 1. forces          v += (g + sum_g w_g(colour) a_g) dt          (SOP solver "accel", 4.1.2-3)
                    (+ optional surface liveliness, off by default)  (Attribute VOP noise, 4.2)
 2. p2g             particles -> MAC faces, hat kernel            (Gas Particle to Field)
 3. mark_fluid      cells holding particles are FLUID, else AIR   (Gas Particle to SDF)
 4. extrapolate     N layers of velocity into the air             (Particle to Field extrap.)
 4b. u_old = u      the FLIP reference field                     (Gas Match Field oldvel)
 5. enforce         zero normal velocity on solid faces           (Gas Enforce Boundary)
 6. project         u <- u - grad p, div(w u) = 0 (Jacobi PCG)    (Gas Project Non Divergent)
                    w: open face fractions of the colliders (Batty et al. 2007)
 7. limit           clamp face velocities                         (Gas Limit)
    extrapolate + enforce again, so advection near the surface sees projected velocity
 8. g2p             v <- beta (v + du) + (1 - beta) u_new          (Gas Field to Particle)
 9. advect          x through u_new, RK2                          (Gas Linear Combination P)
10. collide         walls push particles back in, colliders push   (POP Collision Detect +
                    them out along the SDF gradient; damped        wrangle v = -0.7 v)
                    response
11. dismiss         escaped / too fast / non-finite -> not alive  (removepoint wrangle)

`make_step(config)` binds the static configuration and returns a jitted, pure
`step(state, params) -> state` that advances `config.dt`. The solid geometry (domain walls,
`config.colliders` as open face fractions and solid cells) is derived from the config on the
host, once, by `boundary.make_geometry`. When the fastest particle would
cross more than `config.cfl` cells in dt, the step takes `n = ceil(...)` equal substeps
(at most `config.max_substeps`); the substep loop is a fixed-length `lax.scan` with a
`lax.cond` skip, so it is jit-friendly and reverse-mode differentiable.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxflip import advect as advection
from jaxflip import boundary, collide, dismiss, extrapolate, forces, projection, surface, transfer
from jaxflip.config import Config
from jaxflip.state import Params, State, StepStats, validate_params


def _substep(x, v, alive, colour, params: Params, t, dt, config: Config, geometry):
    """Advance live particles by one substep `dt` [s] from time `t` [s]; see the module
    docstring.

    Args:
      x, v: [N, d]; alive: [N] bool; colour: [N, 3]; t, dt: [] s;
      geometry: `boundary.SolidGeometry` as jax arrays (solid cells, face weights, solid
        face masks).

    Returns: (x, v, alive, stats) with stats a `StepStats` for this substep.
    """
    solid, face_weight, solid_face, cut = geometry
    layers = config.extrapolation_layers
    # Fluid cells depend on positions only, so they are marked first: the liveliness force
    # acts on the particles at the free surface.
    fluid = surface.mark_fluid(x, alive, solid, config)
    if config.colliders and config.collider_faces == "fractional":
        fluid = boundary.wet_cut_cells(fluid, cut, face_weight)
    v = forces.apply_forces(v, colour, alive, params, dt)
    at_surface = forces.surface_particles(x, alive, fluid, solid, config)
    v = forces.apply_liveliness(v, x, at_surface, t, params, dt)
    u, valid = transfer.p2g(x, v, alive, config)
    u, _ = extrapolate.extrapolate(u, valid, solid_face, layers)
    # The FLIP reference field is saved before the boundary is enforced (thesis order: copy
    # vel -> oldvel, then Gas Enforce Boundary): a particle resting on a wall then sees the
    # wall's correction of its velocity in u_new - u_old, instead of falling into the wall.
    u_old = u
    u = boundary.enforce_boundary(u, solid_face)

    u_new, _, info = projection.project(u, fluid, solid_face, config, face_weight)
    divergence = projection.max_divergence(u_new, fluid, face_weight)
    u_new = boundary.limit_velocity(u_new, params.velocity_limit)
    # Faces next to fluid now hold projected velocity; refill the air layers from them.
    near_fluid = _faces_near(fluid, config)
    u_new, _ = extrapolate.extrapolate(u_new, near_fluid, solid_face, layers)
    u_new = boundary.enforce_boundary(u_new, solid_face)

    v_new, u_at_x = transfer.g2p(x, v, alive, u_old, u_new, params.flip_ratio, config)
    x_new = advection.advect(x, alive, u_new, u_at_x, v_new, dt, config)
    x_new, v_new = collide.collide_walls(
        x_new, v_new, alive, params.collision_damping, params.friction, config
    )
    if config.colliders:
        x_new, v_new = collide.collide_colliders(
            x_new, v_new, alive, params.collision_damping, params.friction, config
        )
        x_new = collide.clamp_to_domain(x_new, alive, config)
    alive_new = dismiss.dismiss(x_new, v_new, alive, config)

    displacement2 = jnp.where(alive, jnp.sum((x_new - x) ** 2, axis=1), 0.0)
    max_cfl = jnp.sqrt(jnp.max(lax.stop_gradient(displacement2))) / config.dx
    stats = StepStats(
        cg_iterations=info.iterations,
        cg_residual=info.residual,
        divergence=divergence,
        max_cfl=max_cfl,
        substeps=jnp.ones((), jnp.int32),
    )
    return x_new, v_new, alive_new, jax.tree_util.tree_map(lax.stop_gradient, stats)


def _faces_near(fluid: jnp.ndarray, config: Config) -> tuple:
    """Per component, faces with a fluid cell on at least one side."""
    faces = []
    for axis in range(config.dim):
        pad = [(0, 0)] * config.dim
        pad[axis] = (1, 1)
        padded = jnp.pad(fluid, pad)
        lower = tuple(slice(0, -1) if k == axis else slice(None) for k in range(config.dim))
        upper = tuple(slice(1, None) if k == axis else slice(None) for k in range(config.dim))
        faces.append(padded[lower] | padded[upper])
    return tuple(faces)


def substep_count(state: State, params: Params, config: Config) -> jnp.ndarray:
    """[] int32 substeps needed so no particle crosses more than `cfl` cells per substep.

    Uses the fastest live particle plus what gravity and the group accelerations can add
    within dt; clamped to [1, max_substeps]. Carries no gradient.
    """
    v = lax.stop_gradient(state.v)
    speed2 = jnp.max(jnp.where(state.alive, jnp.sum(v * v, axis=1), 0.0))
    gravity = lax.stop_gradient(params.gravity)
    group_accel = lax.stop_gradient(params.group_accel)
    accel = jnp.linalg.norm(gravity) + jnp.max(jnp.linalg.norm(group_accel, axis=1))
    speed = jnp.sqrt(speed2) + accel * config.dt
    n = jnp.ceil(speed * config.dt / (config.cfl * config.dx))
    return jnp.clip(n, 1, config.max_substeps).astype(jnp.int32)


def step_pure(
    state: State,
    params: Params,
    config: Config,
    solid: np.ndarray | boundary.SolidGeometry | None = None,
) -> State:
    """The un-jitted step: advance `state` by `config.dt` seconds (see `make_step`).

    Args:
      solid: extra solid cells [*shape] bool, or a ready `boundary.SolidGeometry`; the
        walls and `config.colliders` are always included.
    """
    if not isinstance(solid, boundary.SolidGeometry):
        solid = boundary.make_geometry(config, solid)
    dtype = state.x.dtype
    geometry = (
        jnp.asarray(solid.solid),
        tuple(jnp.asarray(w, dtype) for w in solid.face_weight),
        tuple(jnp.asarray(s) for s in solid.solid_face),
        jnp.asarray(solid.cut),
    )

    def one(carry, dt):
        x, v, alive, t = carry
        x, v, alive, stats = _substep(x, v, alive, state.colour, params, t, dt, config, geometry)
        return (x, v, alive, t + dt), stats

    carry = (state.x, state.v, state.alive, state.t)
    if config.max_substeps == 1:
        carry, stats = one(carry, jnp.asarray(config.dt, dtype))
    else:
        n = substep_count(state, params, config)
        dt = jnp.asarray(config.dt, dtype) / n.astype(dtype)

        def maybe(carry_and_stats, k):
            carry, worst = carry_and_stats

            def run(c):
                c, s = one(c, dt)
                return c, _worst(worst, s)

            return lax.cond(k < n, run, lambda c: (c, worst), carry), None

        (carry, stats), _ = lax.scan(
            maybe, (carry, StepStats.zeros(dtype)), jnp.arange(config.max_substeps)
        )
        stats = dataclasses.replace(stats, substeps=n)
    x, v, alive, _ = carry
    return State(
        x=x,
        v=v,
        colour=state.colour,
        alive=alive,
        t=state.t + jnp.asarray(config.dt, state.t.dtype),
        step_index=state.step_index + 1,
        stats=stats,
    )


def _worst(a: StepStats, b: StepStats) -> StepStats:
    """Element-wise max of two substeps' stats (substep counts add)."""
    return StepStats(
        cg_iterations=jnp.maximum(a.cg_iterations, b.cg_iterations),
        cg_residual=jnp.maximum(a.cg_residual, b.cg_residual),
        divergence=jnp.maximum(a.divergence, b.divergence),
        max_cfl=jnp.maximum(a.max_cfl, b.max_cfl),
        substeps=a.substeps + b.substeps,
    )


def make_step(config: Config, *, solid: np.ndarray | None = None) -> StepFn:
    """Bind `config` (and optional static solid cells) into a jitted `step(state, params)`.

    Args:
      config: the static `Config`; its `colliders` become solid faces (open fractions) on
        the grid and push particles out after advection.
      solid: optional [*shape] bool array of extra solid cells; the domain walls are always
        solid.

    Returns: a `StepFn`: `step(state, params) -> state`, pure and jit-compiled. It advances
      `config.dt` seconds and records the step's diagnostics in `state.stats`.
    """
    if not isinstance(config, Config):
        raise ValueError(f"config must be a jaxflip.Config, got {type(config).__name__}")
    if solid is not None:
        solid = np.asarray(solid, bool)
        if solid.shape != config.shape:
            raise ValueError(f"solid must have shape {config.shape}, got {solid.shape}")
    return StepFn(config, boundary.make_geometry(config, solid))


class StepFn:
    """A jitted `step(state, params) -> state` bound to a `Config`.

    Attributes:
      config: the bound configuration.
      geometry: the static `boundary.SolidGeometry` (solid cells, open face fractions).
      solid: [*shape] bool static solid cells (`geometry.solid`).
      trace_count: how many times the step has been traced (compiled); stays 1 across a
        rollout of any length with fixed shapes and dtypes.
    """

    def __init__(self, config: Config, geometry: boundary.SolidGeometry):
        self.config = config
        self.geometry = geometry
        self.trace_count = 0
        self._jitted = jax.jit(self._traced_step)

    @property
    def solid(self) -> np.ndarray:
        return self.geometry.solid

    def _traced_step(self, state: State, params: Params) -> State:
        self.trace_count += 1  # runs only while tracing: counts compilations
        return step_pure(state, params, self.config, self.geometry)

    def __call__(self, state: State, params: Params) -> State:
        """Advance `state` by `config.dt`; params are validated first when concrete."""
        validate_params(params, self.config.dim)
        return self._jitted(state, params)

    def __repr__(self) -> str:
        return f"StepFn(dim={self.config.dim}, shape={self.config.shape}, dt={self.config.dt})"
