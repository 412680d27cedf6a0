"""The multigrid V-cycle as XLA operations against the compiled kernel, in one process.

    python experiments/multigrid_kernel.py                       # 2D 64^2 ... 3D 64^3
    python experiments/multigrid_kernel.py --sizes 3:64 --rounds 30

`Config.multigrid_kernel` "xla" and "native" are timed alternately in one process, so both
see the same machine load, on the pressure system of a dam break warmed up for 5 steps:

- one V-cycle (the preconditioner applied to the projection's right-hand side);
- the whole pressure projection (MGPCG to `cg_tol`), with its CG iterations;
- the whole jitted step.

The transfers use the compiled kernels in both columns. Medians (and minima for the
operations) of `--rounds` calls. Writes experiments/results/multigrid_kernel.md.
"""

from __future__ import annotations

import statistics
import sys
import time

from report import host, kernel_comparison_args, write_report

KERNELS = ("xla", "native")


def _timed(fn, *args) -> float:
    import jax

    tick = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - tick


def pressure_problem(scene, warm: int = 5):
    """(state, u, fluid, solid_face) of the projection in the dam break after `warm` steps."""
    import jax
    import jax.numpy as jnp

    import jaxflip
    from jaxflip import boundary, extrapolate, forces, surface, transfer

    config, params = scene.config, scene.params
    step = jaxflip.make_step(config)
    state = scene.state
    for _ in range(warm):
        state = step(state, params)
    state = jax.block_until_ready(state)
    geometry = boundary.make_geometry(config, None)
    solid = jnp.asarray(geometry.solid)
    solid_face = tuple(jnp.asarray(s) for s in geometry.solid_face)
    fluid = surface.mark_fluid(state.x, state.alive, solid, config)
    v = forces.apply_forces(
        state.v, state.colour, state.alive, params, jnp.asarray(config.dt, state.x.dtype)
    )
    u, valid = transfer.p2g(state.x, v, state.alive, config)
    u, _ = extrapolate.extrapolate(u, valid, solid_face, config.extrapolation_layers)
    u = boundary.enforce_boundary(u, solid_face)
    return state, u, fluid, solid_face


def compare_case(dim: int, resolution: int, rounds: int) -> list:
    """Rows (label, what, times per kernel, extra) for one size."""
    import jax
    import jax.numpy as jnp

    import jaxflip
    from jaxflip import multigrid, projection

    scene = jaxflip.scenes.dam_break(dim=dim, resolution=resolution)
    label = f"{dim}D {'x'.join(map(str, scene.config.shape))}"
    state, u, fluid, solid_face = pressure_problem(scene)
    configs = {k: scene.config.replace(multigrid_kernel=k) for k in KERNELS}

    def cycle(kernel):
        def apply(u, fluid):
            system = projection.make_pressure_system(fluid, solid_face)
            b = projection.pressure_rhs(u, system, scene.config.dx)
            return multigrid.make_preconditioner(system, scene.config.mg_sweeps, kernel=kernel)(b)

        return jax.jit(apply)

    def solve(kernel):
        return jax.jit(lambda u, f: projection.project(u, f, solid_face, configs[kernel]))

    rows = []
    for what, make in (("one V-cycle", cycle), ("pressure projection", solve)):
        fns = {k: make(k) for k in KERNELS}
        outputs = {k: jax.block_until_ready(fns[k](u, fluid)) for k in KERNELS}  # compile
        times = {k: [] for k in KERNELS}
        for _ in range(rounds):
            for k in KERNELS:
                times[k].append(_timed(fns[k], u, fluid))
        extra = ""
        if what == "pressure projection":
            extra = "CG iterations " + " / ".join(
                str(int(outputs[k][2].iterations)) for k in KERNELS
            )
        else:
            a, b = (outputs[k] for k in KERNELS)
            extra = (
                f"max rel. difference {float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(a))):.1e}"
            )
        rows.append((label, what, times, extra))

    steps = {k: jaxflip.make_step(configs[k]) for k in KERNELS}
    states = {k: jax.block_until_ready(steps[k](state, scene.params)) for k in KERNELS}
    times = {k: [] for k in KERNELS}
    for _ in range(rounds):
        for k in KERNELS:
            tick = time.perf_counter()
            states[k] = jax.block_until_ready(steps[k](states[k], scene.params))
            times[k].append(time.perf_counter() - tick)
    particles = scene.n_particles
    n = statistics.median(times["native"])
    rows.append(
        (
            label,
            "whole step",
            times,
            f"{particles:,} particles, native {particles / n:.3g} particle-steps/s",
        )
    )
    return rows


def _ms(values, how) -> float:
    return (statistics.median(values) if how == "median" else min(values)) * 1e3


def markdown(rows, args) -> str:
    import jax

    lines = [
        "# The multigrid V-cycle: XLA operations against the compiled kernel",
        "",
        f"`python experiments/multigrid_kernel.py {' '.join(sys.argv[1:])}`  ",
        f"{host()}, jax {jax.__version__} on "
        f"{jax.devices()[0].platform}, float32, dam break with 2^d particles per cell, warmed "
        f"up for 5 steps. Both settings of `Config.multigrid_kernel` were timed alternately in "
        f"one process, {args.rounds} rounds; the transfers use the compiled kernels in both.",
        "",
        "| case | what | xla median ms | native median ms | xla min | native min "
        "| speed-up (medians) | notes |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label, what, t, extra in rows:
        x, n = _ms(t["xla"], "median"), _ms(t["native"], "median")
        lines.append(
            f"| {label} | {what} | {x:.2f} | {n:.2f} | {_ms(t['xla'], 'min'):.2f} "
            f"| {_ms(t['native'], 'min'):.2f} | {x / n:.2f}x | {extra} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    args = kernel_comparison_args(__doc__.splitlines()[0], "multigrid_kernel.md", argv)
    if args is None:
        return 1
    rows = []
    for size in args.sizes:
        dim, resolution = map(int, size.split(":"))
        rows += compare_case(dim, resolution, args.rounds)
        print(f"{size} done", flush=True)
    write_report(markdown(rows, args), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
