"""Pressure solver scaling, free-surface accuracy and volume keeping.

    python experiments/solver.py                          # everything (~15 min here)
    python experiments/solver.py --sections iterations    # just the CG table
    python experiments/solver.py --quick                  # small sizes, a minute or two

Sections (all written to experiments/results/solver.md):

- iterations: CG iterations to a 1e-6 relative residual on a dam-break pressure system, and
  wall time per solve (best of 3), Jacobi-PCG vs MGPCG, 2D 64^2..512^2 and 3D 32^3..96^3,
  float32 (the production dtype), with the pressure difference between the two solutions;
- waves: a small-amplitude standing wave (depth 0.5, amplitude 0.02, mode 1) in a 2D tank:
  measured frequency against omega^2 = g k tanh(k h), and the damping rate, for the binary
  and ghost-fluid free surfaces and FLIP (0.95), PIC and APIC;
- rest: a tank at rest, max spurious speed over 2 s relative to sqrt(g H), binary vs ghost,
  for several fill heights and seedings (the binary surface is exact when every surface cell
  happens to hold particles, and ragged by whole cells when they do not);
- volume: occupied-cell count and particle count over 5 s, dam break and sloshing tank,
  with and without volume correction + reseeding.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from report import add_out_argument, write_report

import jaxflip
from jaxflip import analysis, boundary, extrapolate, projection, surface, transfer

HERE = os.path.dirname(os.path.abspath(__file__))
G = 9.81


def pressure_system(dim, resolution, warm_steps=3):
    """A dam-break pressure problem after a few steps: (config, u, fluid, solid faces)."""
    scene = jaxflip.scenes.dam_break(dim=dim, resolution=resolution)
    config = scene.config
    step = jaxflip.make_step(config)
    state = scene.state
    for _ in range(warm_steps):
        state = step(state, scene.params)
    v = state.v + config.dt * scene.params.gravity
    u, valid = transfer.p2g(state.x, v, state.alive, config)
    faces = tuple(
        jnp.asarray(f) for f in boundary.solid_faces(np.zeros(config.shape, bool), config)
    )
    u, _ = extrapolate.extrapolate(u, valid, faces, config.extrapolation_layers)
    u = boundary.enforce_boundary(u, faces)
    fluid = surface.mark_fluid(state.x, state.alive, jnp.zeros(config.shape, bool), config)
    return config, u, fluid, faces, scene.n_particles


def iterations_section(sizes, repeats=3):
    rows = []
    for dim, resolution in sizes:
        config, u, fluid, faces, n_particles = pressure_system(dim, resolution)
        solved = {}
        for preconditioner in ("jacobi", "multigrid"):
            c = config.replace(preconditioner=preconditioner, cg_tol=1e-6, cg_max_iter=5000)
            solve = jax.jit(lambda u, fluid, c=c, f=faces: projection.project(u, fluid, f, c))
            tick = time.perf_counter()
            out = jax.block_until_ready(solve(u, fluid))
            compile_s = time.perf_counter() - tick
            best = np.inf
            for _ in range(repeats):
                tick = time.perf_counter()
                out = jax.block_until_ready(solve(u, fluid))
                best = min(best, time.perf_counter() - tick)
            solved[preconditioner] = (out, best, compile_s)
        (_, p_j, info_j), t_j, _ = solved["jacobi"]
        (_, p_m, info_m), t_m, c_m = solved["multigrid"]
        difference = float(jnp.max(jnp.abs(p_j - p_m)) / jnp.max(jnp.abs(p_j)))
        row = dict(
            grid="x".join(map(str, config.shape)),
            cells=int(np.prod(config.shape)),
            fluid=int(jnp.sum(fluid)),
            jacobi_it=int(info_j.iterations),
            jacobi_res=float(info_j.residual),
            jacobi_ms=1e3 * t_j,
            mg_it=int(info_m.iterations),
            mg_res=float(info_m.residual),
            mg_ms=1e3 * t_m,
            mg_compile=c_m,
            difference=difference,
        )
        rows.append(row)
        print(
            f"{row['grid']:>10}: Jacobi {row['jacobi_it']:5d} it {row['jacobi_ms']:9.1f} ms | "
            f"MG {row['mg_it']:3d} it {row['mg_ms']:8.1f} ms | dp {difference:.1e}",
            flush=True,
        )
    head = (
        "| grid | fluid cells | Jacobi-PCG iterations | Jacobi ms/solve | MGPCG iterations "
        "| MGPCG ms/solve | MG speed-up | max pressure difference / max p |\n"
        "|---|---|---|---|---|---|---|---|\n"
    )
    body = "".join(
        f"| {r['grid']} | {r['fluid']:,} | {r['jacobi_it']} | {r['jacobi_ms']:.1f} "
        f"| {r['mg_it']} | {r['mg_ms']:.1f} | {r['jacobi_ms'] / r['mg_ms']:.2f}x "
        f"| {r['difference']:.1e} |\n"
        for r in rows
    )
    return (
        "## CG iterations and time per solve (relative residual 1e-6, float32)\n\n"
        + head
        + body
        + "\nBest of 3 solves after compiling; one V-cycle (2 damped-Jacobi "
        "sweeps before and after, 24 on the coarsest level) per MGPCG iteration. MGPCG runs "
        "as the default `Config.multigrid_kernel` chooses (on the CPU the compiled kernel, "
        "`jaxflip.native.mgpcg`); Jacobi-PCG is XLA's loop.\n"
    )


def wave_run(resolution, seconds, **options):
    scene = jaxflip.scenes.standing_wave(
        dim=2, resolution=resolution, depth=0.5, amplitude=0.02, **options
    )
    step = jaxflip.make_step(scene.config)
    n = round(seconds / scene.config.dt)
    _, frames = jaxflip.rollout(step, scene.state, scene.params, n_steps=n, every=1)
    alive = np.asarray(frames.alive)
    x = np.where(alive, np.asarray(frames.x)[:, :, 0], 0).sum(1) / alive.sum(1)
    return analysis.fit_damped_oscillation(np.asarray(frames.t), x, omega_range=(2, 10))


def waves_section(resolutions, seconds):
    theory = jaxflip.scenes.wave_frequency(depth=0.5, mode=1, length=1.0)
    rows = []
    for resolution in resolutions:
        for free_surface in ("binary", "ghost"):
            for name, options in (
                ("FLIP 0.95", dict(flip_ratio=0.95)),
                ("PIC", dict(flip_ratio=0.0)),
                ("APIC", dict(transfer="apic")),
            ):
                omega, damping = wave_run(resolution, seconds, free_surface=free_surface, **options)
                rows.append((resolution, free_surface, name, omega, damping))
                print(
                    f"wave {resolution}^2 {free_surface:6} {name:9}: omega {omega:.3f} "
                    f"({100 * (omega / theory - 1):+.1f} %), damping {damping:.2f} 1/s",
                    flush=True,
                )
    body = "".join(
        f"| {r}^2 | {fs} | {name} | {om:.3f} | {100 * (om / theory - 1):+.1f} % "
        f"| {'pass' if abs(om / theory - 1) < 0.05 else 'fail'} | {gam:.2f} |\n"
        for r, fs, name, om, gam in rows
    )
    return (
        f"## Standing wave (depth 0.5 m, amplitude 0.02 m, mode 1, {seconds} s)\n\n"
        f"Linear theory: omega = sqrt(g k tanh(k h)) = {theory:.3f} rad/s. Threshold: "
        "within 5 %. Damping: the fitted exp(-gamma t) envelope of the liquid's "
        "centroid.\n\n| grid | free surface | transfer | omega [rad/s] | error "
        "| within 5 % | damping gamma [1/s] |\n|---|---|---|---|---|---|---|\n" + body
    )


def rest_section(cases, seconds=2.0):
    rows = []
    for dim, resolution, height, ppc in cases:
        speeds = {}
        for free_surface in ("binary", "ghost"):
            scene = jaxflip.scenes.tank(
                dim=dim,
                resolution=resolution,
                fill_height=height,
                particles_per_cell=ppc,
                free_surface=free_surface,
            )
            step = jaxflip.make_step(scene.config)
            n = round(seconds / scene.config.dt)
            _, frames = jaxflip.rollout(step, scene.state, scene.params, n_steps=n, every=4)
            speed = np.sqrt(np.sum(np.asarray(frames.v) ** 2, axis=-1))
            speeds[free_surface] = speed.max() / np.sqrt(G * height)
        rows.append((dim, resolution, height, ppc, speeds["binary"], speeds["ghost"]))
        print(
            f"rest {dim}D {resolution} h={height} ppc={ppc}: binary {speeds['binary']:.4f} "
            f"ghost {speeds['ghost']:.4f}",
            flush=True,
        )
    body = "".join(
        f"| {d}D {r} | {h} ({h * r % 1:.2f} of the top cell row) | {p} | {b:.4f} | {g:.4f} "
        f"| {'ghost' if g < b else 'binary'} |\n"
        for d, r, h, p, b, g in rows
    )
    return (
        "## Tank at rest: max spurious speed over 2 s / sqrt(g H)\n\n"
        "| grid | fill height (top row fill) | particles/cell | binary | ghost | lower |\n"
        "|---|---|---|---|---|---|\n" + body
    )


def volume_section(resolution, seconds):
    rows = []
    for scene_name, build in (
        ("dam break", lambda **o: jaxflip.scenes.dam_break(dim=2, resolution=resolution, **o)),
        (
            "slosh",
            lambda **o: jaxflip.scenes.standing_wave(
                dim=2, resolution=resolution, depth=0.4, amplitude=0.15, **o
            ),
        ),
    ):
        for label, options in (
            ("plain FLIP", {}),
            ("volume correction 0.2 + reseeding", dict(volume_correction=0.2, reseed_every=1)),
        ):
            scene = build(**options)
            step = jaxflip.make_step(scene.config)
            n = round(seconds / scene.config.dt)
            _, frames = jaxflip.rollout(
                step, scene.state, scene.params, n_steps=n, every=max(1, n // 50)
            )
            cells0 = analysis.occupied_cells(scene.state.x, scene.state.alive, scene.config)
            cells = np.asarray(
                [
                    analysis.occupied_cells(frames.x[k], frames.alive[k], scene.config) / cells0
                    for k in range(frames.t.shape[0])
                ]
            )
            count = np.asarray(frames.alive).sum(1) / scene.n_particles
            rows.append(
                (
                    scene_name,
                    label,
                    cells[-1] - 1,
                    np.abs(cells - 1).max(),
                    count[-1] - 1,
                    np.abs(count - 1).max(),
                )
            )
            print(
                f"volume {scene_name} {label}: cells end {100 * (cells[-1] - 1):+.1f} % "
                f"max {100 * np.abs(cells - 1).max():.1f} %, particles "
                f"{100 * (count[-1] - 1):+.1f} %",
                flush=True,
            )

    def verdict(scene_name, cells_end, cells_max, particles_max):
        worst = max(abs(cells_end), cells_max if scene_name == "slosh" else 0, particles_max)
        return "pass" if worst < 0.02 else "fail"

    body = "".join(
        f"| {s} | {lab} | {100 * ce:+.1f} % | {100 * cm:.1f} % | {100 * pe:+.1f} % "
        f"| {100 * pm:.1f} % | {verdict(s, ce, cm, pm)} |\n"
        for s, lab, ce, cm, pe, pm in rows
    )
    return (
        f"## Volume over {seconds} s ({resolution}^2)\n\n"
        "Occupied cells (cells holding a particle) and particle count x nominal particle "
        "volume, relative to the start. Threshold: drift < 2 % (for the dam break the "
        "occupied-cell count also swells transiently while spray covers more cells; the "
        "threshold is applied to its end value).\n\n"
        "| scene | method | cells at end | cells max deviation | particles at end "
        "| particles max deviation | < 2 % |\n|---|---|---|---|---|---|---|\n" + body
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sections", nargs="+", default=["iterations", "waves", "rest", "volume"])
    parser.add_argument("--quick", action="store_true", help="small sizes only")
    add_out_argument(parser, "solver.md")
    args = parser.parse_args(argv)
    if args.quick:
        sizes = [(2, 64), (2, 128), (3, 32)]
        wave_resolutions, wave_seconds = [32], 2.0
        rest_cases = [(2, 32, 0.47, 4)]
        volume_resolution, volume_seconds = 32, 2.0
    else:
        sizes = [(2, 64), (2, 128), (2, 256), (2, 512), (3, 32), (3, 64), (3, 96)]
        wave_resolutions, wave_seconds = [32, 64], 3.0
        rest_cases = [
            (2, 32, 0.47, 4),
            (2, 32, 0.47, 5),
            (2, 64, 0.43, 4),
            (2, 64, 0.5, 4),
            (3, 16, 0.47, 8),
            (3, 16, 0.41, 8),
        ]
        volume_resolution, volume_seconds = 64, 5.0
    parts = [
        "# Pressure solver, free surface and volume\n\n"
        f"`python experiments/solver.py {' '.join(sys.argv[1:])}`  \n"
        f"{os.cpu_count()} CPU cores (shared with other work while measured), jax "
        f"{jax.__version__}, float32.\n"
    ]
    if "iterations" in args.sections:
        parts.append(iterations_section(sizes))
    if "waves" in args.sections:
        parts.append(waves_section(wave_resolutions, wave_seconds))
    if "rest" in args.sections:
        parts.append(rest_section(rest_cases))
    if "volume" in args.sections:
        parts.append(volume_section(volume_resolution, volume_seconds))
    text = "\n".join(parts)
    write_report(text, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
