"""Where a step's time goes: each operator of a dam-break substep timed on its own.

    python experiments/profile_step.py                        # 2D 128^2 and 3D 64^3
    python experiments/profile_step.py --sizes 2:64 --preconditioner jacobi multigrid

The dam break is run `--warm` steps, then every operator of `step._substep` is jitted by
itself on that state's inputs and timed (median of `--repeats` calls, after one warm call).
The whole jitted step is timed the same way; the operators' sum minus the step is what XLA
gains by fusing across operator boundaries (negative: the separate calls cost more). Writes
experiments/results/profile.md (append `--out` to send it elsewhere).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time

from report import add_out_argument, host, write_report

HERE = os.path.dirname(os.path.abspath(__file__))


def _time(fn, *args, repeats: int) -> float:
    """Median wall time [ms] of `fn(*args)` after one warm (compiling) call."""
    import jax

    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        tick = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - tick)
    return statistics.median(times) * 1e3


def profile_case(dim: int, resolution: int, preconditioner: str, warm: int, repeats: int):
    """Rows (operator, ms) for one size and pressure preconditioner, plus the whole step."""
    import jax
    import jax.numpy as jnp

    import jaxflip
    from jaxflip import (
        advect,
        boundary,
        collide,
        dismiss,
        extrapolate,
        forces,
        projection,
        surface,
        transfer,
    )
    from jaxflip import step as step_module

    scene = jaxflip.scenes.dam_break(dim=dim, resolution=resolution)
    config = dataclasses.replace(scene.config, preconditioner=preconditioner)
    params = scene.params
    step = jaxflip.make_step(config)
    state = scene.state
    for _ in range(warm):
        state = step(state, params)
    state = jax.block_until_ready(state)
    whole = _time(step, state, params, repeats=repeats)

    geometry = boundary.make_geometry(config, None)
    solid = jnp.asarray(geometry.solid)
    solid_face = tuple(jnp.asarray(s) for s in geometry.solid_face)
    layers = config.extrapolation_layers
    x, v, alive, colour = state.x, state.v, state.alive, state.colour
    dt = jnp.asarray(config.dt, x.dtype)
    t = state.t

    # The substep's intermediate values, computed once, feed the operator timings.
    fluid = surface.mark_fluid(x, alive, solid, config)
    v1 = forces.apply_forces(v, colour, alive, params, dt)
    u, valid = transfer.p2g(x, v1, alive, config)
    u, _ = extrapolate.extrapolate(u, valid, solid_face, layers)
    u_old = u
    u = boundary.enforce_boundary(u, solid_face)
    u_new, _, _ = projection.project(u, fluid, solid_face, config)
    near = step_module._faces_near(fluid, config)
    u_ext, _ = extrapolate.extrapolate(u_new, near, solid_face, layers)
    v_new, u_at_x = transfer.g2p(x, v1, alive, u_old, u_ext, params.flip_ratio, config)
    u_advect = advect.velocity(x, u_ext, u_at_x, v_new, dt, config)

    def jit(f):
        return jax.jit(f)

    operators = [
        ("mark_fluid", jit(lambda x, a: surface.mark_fluid(x, a, solid, config)), (x, alive)),
        (
            "forces (groups + liveliness)",
            jit(
                lambda v, x, a, t: forces.apply_surface_liveliness(
                    forces.apply_forces(v, colour, a, params, dt),
                    x,
                    a,
                    fluid,
                    solid,
                    t,
                    params,
                    dt,
                    config,
                )
            ),
            (v, x, alive, t),
        ),
        ("p2g", jit(lambda x, v, a: transfer.p2g(x, v, a, config)), (x, v1, alive)),
        (
            "extrapolate (before)",
            jit(lambda u, m: extrapolate.extrapolate(u, m, solid_face, layers)),
            (u, valid),
        ),
        ("enforce", jit(lambda u: boundary.enforce_boundary(u, solid_face)), (u_old,)),
        (
            f"project ({preconditioner} PCG)",
            jit(lambda u, f: projection.project(u, f, solid_face, config)[0]),
            (u, fluid),
        ),
        (
            "divergence check",
            jit(lambda u, f: projection.max_divergence(u, f, dx=config.dx)),
            (u_new, fluid),
        ),
        (
            "extrapolate (after)",
            jit(
                lambda u, f: extrapolate.extrapolate(
                    u, step_module._faces_near(f, config), solid_face, layers
                )
            ),
            (u_new, fluid),
        ),
        (
            "g2p (FLIP blend)",
            jit(lambda x, v, a, uo, un: transfer.g2p(x, v, a, uo, un, params.flip_ratio, config)),
            (x, v1, alive, u_old, u_ext),
        ),
        (
            f"advection velocity ({config.advection})",
            jit(lambda x, u, ux, vn: advect.velocity(x, u, ux, vn, dt, config)),
            (x, u_ext, u_at_x, v_new),
        ),
        (
            "move + walls + dismiss",
            jit(
                lambda x, u, v, a: dismiss.dismiss(
                    *collide.advance_and_collide_walls(
                        x, u, v, a, dt, params.collision_damping, params.friction, config
                    ),
                    a,
                    config,
                )
            ),
            (x, u_advect, v_new, alive),
        ),
    ]
    rows = []
    for name, fn, args in operators:
        rows.append((name, _time(fn, *args, repeats=repeats)))
    _, _, info = jax.jit(lambda u, f: projection.project(u, f, solid_face, config))(u, fluid)
    return {
        "case": f"{dim}D {'x'.join(map(str, config.shape))}",
        "particles": int(state.n_alive),
        "preconditioner": preconditioner,
        "cg_iterations": int(info.iterations),
        "rows": rows,
        "step_ms": whole,
        "substeps": int(state.stats.substeps),
    }


def markdown(results, argv) -> str:
    import jax

    out = [
        "# Where the time goes: one dam-break step, operator by operator\n",
        f"`python experiments/profile_step.py {' '.join(argv)}`  ",
        f"{host()}, "
        f"jax {jax.__version__} on {jax.devices()[0].platform}, float32. Each operator is "
        "jitted alone on the inputs of a warmed-up dam-break state (median of repeated "
        "calls); 'whole step' is the jitted `step` itself, so the operators' sum minus it is "
        "the cost of calling them separately (dispatch, lost fusion).\n",
    ]
    for r in results:
        total = sum(ms for _, ms in r["rows"])
        out.append(
            f"\n## {r['case']}, {r['particles']:,} particles, {r['preconditioner']} PCG "
            f"({r['cg_iterations']} iterations), {r['substeps']} substep(s)\n"
        )
        out.append("| operator | ms | share of the sum |\n|---|---|---|")
        for name, ms in sorted(r["rows"], key=lambda row: -row[1]):
            out.append(f"| {name} | {ms:.2f} | {100 * ms / total:.0f}% |")
        out.append(f"| **sum of operators** | **{total:.2f}** | |")
        out.append(
            f"| **whole step (jitted)** | **{r['step_ms']:.2f}** | "
            f"{r['particles'] / (r['step_ms'] * 1e-3):.3g} particle-steps/s |"
        )
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["2:128", "3:64"])
    parser.add_argument("--preconditioner", nargs="+", default=["jacobi", "multigrid"])
    parser.add_argument("--warm", type=int, default=20, help="dam-break steps before timing")
    parser.add_argument("--repeats", type=int, default=7)
    add_out_argument(parser, "profile.md")
    args = parser.parse_args(argv)
    results = []
    for size in args.sizes:
        dim, resolution = map(int, size.split(":"))
        for preconditioner in args.preconditioner:
            r = profile_case(dim, resolution, preconditioner, args.warm, args.repeats)
            results.append(r)
            print(
                f"{r['case']} {preconditioner}: step {r['step_ms']:.2f} ms; "
                + ", ".join(f"{n} {ms:.2f}" for n, ms in r["rows"]),
                flush=True,
            )
    text = markdown(results, argv)
    write_report(text, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
