"""PhiFlow's FLIP, set up to run the same dam break as jaxflip (for `benchmark.py --compare`).

PhiFlow 3.x has no FLIP module; its documented FLIP loop (the `flip_liquid` demo and the
FLIP section of its docs) is a handful of `phi.field` / `phi.physics` calls, and this file
writes that loop for a closed box with jaxflip's settings:

1. scatter the particle velocities onto a `StaggeredGrid` (`resample(..., scatter=True)`),
   fill the empty faces near the liquid with `field.finite_fill` (`extrapolation_layers`
   layers, jaxflip's default is 2);
2. mark the occupied cells by scattering `field.mask(particles)` onto a `CenteredGrid`;
3. add gravity * dt and project with `fluid.make_incompressible(..., active=occupied)`
   (plain CG, relative tolerance `cg_tol` on ||r||_2 / ||b||_2 from x0 = 0: the stopping
   rule of jaxflip's PCG);
4. FLIP/PIC blend on the particles, v <- beta (v + du(x)) + (1 - beta) u_new(x);
5. advect the particles through u_new with the midpoint rule (jaxflip's "rk2"), falling back
   to the start velocity where the grid is not finite;
6. `fluid.boundary_push` keeps them `wall_margin` cells inside the box.

The step is a function of raw arrays `(x [N, d], v [N, d], gravity [d])` so it can be
wrapped in `jax.jit`, `jax.grad` and `lax.scan` directly. PhiFlow's own `@jit_compile`
leaked a tracer here when a `PointCloud` was carried from one call to the next; plain
`jax.jit` also skips phiml's per-call Python work, which if anything favours PhiFlow.

Gradients: `make_incompressible` builds the masked Laplacian `where(active, lap p, p)`,
which is not symmetric (an active cell's row couples to inactive neighbours, whose rows are
the identity). PhiFlow's implicit gradient solves the transposed system with the forward
method by default, and CG on that non-symmetric matrix returns a wrong gradient (for one
step at 32^2, d mean(x)/d g_y came out -0.80 against +0.0051 by central differences). The
adjoint solve here is therefore biCG-stab(2) (`Solve(gradient_solve=...)`), which matches
finite differences; see `compare_phiflow.md`.

Importing this module imports `phi.jax.flow`, which turns on `jax_enable_x64`; `load()`
turns it back off so both simulators run in float32 (phiml's default precision is 32 bits
either way).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

AXES = "xyz"


def load():
    """Import PhiFlow with the JAX backend and restore float32 defaults; returns the
    `phi.jax.flow` namespace. Raises ImportError with the install hint when missing."""
    try:
        from phi.jax import flow
    except ImportError as error:  # pragma: no cover - depends on the optional extra
        raise ImportError(
            'PhiFlow is not installed: pip install -e ".[bench]" (phiflow, phiml)'
        ) from error
    jax.config.update("jax_enable_x64", False)
    return flow


def version() -> str:
    import phi
    import phiml

    return f"phiflow {phi.__version__}, phiml {phiml.__version__}"


def make_step(
    config,
    *,
    flip_ratio: float = 0.95,
    cg_tol: float = 1e-6,
    cg_max_iter: int = 2000,
    extrapolation_layers: int = 2,
    wall_margin: float = 1e-3,
    with_iterations: bool = False,
):
    """PhiFlow FLIP step on jaxflip's grid: `step(x, v, gravity) -> (x, v)`.

    Args:
      config: a jaxflip `Config` (dim, shape, dx, dt and origin are used).
      flip_ratio: beta of the FLIP/PIC blend (jaxflip's default 0.95).
      cg_tol, cg_max_iter: pressure solve tolerance (relative, L2) and iteration cap.
      extrapolation_layers: `finite_fill` distance (jaxflip's default 2).
      wall_margin: particles are pushed this many cells inside the walls.
      with_iterations: also return the CG iteration count, read from a `SolveTape`; the
        function must then run eagerly (outside `jax.jit`: the count cannot leave phiml's
        custom-gradient solve under a trace). For diagnostics, never for timing.

    Returns: an un-jitted function of jax arrays x [N, d] m, v [N, d] m/s, gravity [d] m/s^2.
    """
    flow = load()
    math, field, fluid = flow.math, flow.field, flow.fluid
    dim = config.dim
    names = AXES[:dim]
    vector = flow.channel(vector=",".join(names))
    lower = config.origin
    upper = tuple(o + s for o, s in zip(config.origin, config.domain_size, strict=True))
    domain = flow.Box(**{a: (lo, hi) for a, lo, hi in zip(names, lower, upper, strict=True)})
    resolution = dict(zip(names, config.shape, strict=True))
    dt = config.dt
    gradient_solve = flow.Solve("biCG-stab(2)", cg_tol, 0.0, max_iterations=cg_max_iter)
    solve = flow.Solve("CG", cg_tol, 0.0, max_iterations=cg_max_iter, gradient_solve=gradient_solve)

    def midpoint(data, velocity, dt, v0=None):
        """Explicit midpoint rule through `velocity`, Euler where it is not finite."""
        sample = field.sample
        if v0 is None:
            v0 = sample(velocity, data.geometry, at=data.sampled_at, boundary=data.boundary)
        half = data.points + 0.5 * dt * v0
        v_mid = sample(velocity, half, at=data.sampled_at, boundary=data.boundary)
        v_mid = math.where(math.is_finite(v_mid), v_mid, v0)
        return data.points + dt * v_mid

    def step(x, v, gravity):
        points = math.wrap(x, flow.instance("particles"), vector)
        particles = flow.PointCloud(points, values=math.wrap(v, flow.instance("particles"), vector))
        template = flow.StaggeredGrid(0, 0, domain, **resolution)
        scattered = flow.resample(particles, template, scatter=True, outside_handling="clamp")
        grid_v = prev_v = field.finite_fill(scattered, distance=extrapolation_layers)
        occupied = flow.resample(
            field.mask(particles),
            flow.CenteredGrid(
                0, grid_v.extrapolation.spatial_gradient(), grid_v.bounds, grid_v.resolution
            ),
            scatter=True,
            outside_handling="clamp",
        )
        g = math.wrap(gravity, vector)
        if with_iterations:
            with math.SolveTape() as solves:
                grid_v, _ = fluid.make_incompressible(grid_v + g * dt, (), solve, active=occupied)
            iterations = int(solves[0].iterations.max)
        else:
            grid_v, _ = fluid.make_incompressible(grid_v + g * dt, (), solve, active=occupied)
        u_pic = flow.resample(grid_v, to=particles).values
        change = flow.resample(grid_v - prev_v, to=particles).values
        blended = flip_ratio * (particles.values + change) + (1.0 - flip_ratio) * u_pic
        particles = particles.with_values(blended)
        particles = flow.advect.points(particles, grid_v, dt, midpoint)
        particles = fluid.boundary_push(particles, [~domain], separation=wall_margin * config.dx)
        x_new = particles.points.native(["particles", "vector"])
        v_new = particles.values.native(["particles", "vector"])
        if with_iterations:
            return x_new, v_new, iterations
        return x_new, v_new

    return step


def occupied_cells(config, x) -> int:
    """Number of cells PhiFlow's FLIP treats as liquid (`active`) for particles at `x`."""
    flow = load()
    names = AXES[: config.dim]
    vector = flow.channel(vector=",".join(names))
    upper = tuple(o + s for o, s in zip(config.origin, config.domain_size, strict=True))
    domain = flow.Box(
        **{a: (lo, hi) for a, lo, hi in zip(names, config.origin, upper, strict=True)}
    )
    particles = flow.PointCloud(flow.math.wrap(jnp.asarray(x), flow.instance("particles"), vector))
    grid = flow.CenteredGrid(0, 0, domain, **dict(zip(names, config.shape, strict=True)))
    mask = flow.resample(
        flow.field.mask(particles), grid, scatter=True, outside_handling="clamp"
    ).values
    return int(jnp.sum(mask.native(names) > 0))
