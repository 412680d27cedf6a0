"""The ghost-fluid surface on the two liquid SDFs: a standing wave by amplitude, and the cost.

    python experiments/ghost_surface.py          # waves 32^2, 64^2; cost 2D 128^2, 3D 64^3
    python experiments/ghost_surface.py --quick  # waves 32^2; cost 2D 64^2

`Config.surface_sdf`: "closest" (the thesis' closest particle minus `particle_radius`) and
"averaged" (Zhu & Bridson's distance to the kernel-weighted mean of the particles). For each
grid and amplitude a mode-1 standing wave (depth 0.5 m in a 1 m square, 3 periods, FLIP 0.95)
is fitted with A e^(-gamma t) cos(omega t + phi) + c (`analysis.fit_damped_cosine`): the
frequency error against linear theory and the damping ratio gamma / omega. A surface that
sticks over part of each cell shows as damping and a slow wave that grow as the amplitude
shrinks towards a cell. Then the dam break's ghost-fluid step with each SDF, alternating, 5
rounds of 5 steps: the median ms per step.

Writes experiments/results/ghost_surface.md.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time

from report import add_out_argument

HERE = os.path.dirname(os.path.abspath(__file__))
SDFS = ("closest", "averaged")


def wave(resolution: int, amplitude: float, surface_sdf: str, periods: float = 3.0):
    """(frequency error, damping ratio) of a mode-1 wave of `amplitude` [m]."""
    import numpy as np

    import jaxflip
    from jaxflip import analysis

    theory = jaxflip.scenes.wave_frequency(0.5, 1, 1.0)
    scene = jaxflip.scenes.standing_wave(
        dim=2,
        resolution=resolution,
        depth=0.5,
        amplitude=amplitude,
        free_surface="ghost",
        surface_sdf=surface_sdf,
    )
    step = jaxflip.make_step(scene.config)
    n = math.ceil(periods * 2 * math.pi / theory / scene.config.dt)
    _, frames = jaxflip.rollout(step, scene.state, scene.params, n_steps=n, every=1)
    series = analysis.mode_amplitudes(frames.x, frames.alive, length=1.0, depth=0.5)
    fit = analysis.fit_damped_cosine(
        np.asarray(frames.t), series, omega_range=(0.5 * theory, 1.5 * theory)
    )
    return fit.omega / theory - 1, fit.damping_ratio


def step_cost(dim: int, resolution: int, rounds: int = 5, steps: int = 5) -> dict:
    """Median ms per dam-break step with the ghost-fluid surface, per SDF, alternating."""
    import jax

    import jaxflip

    runs = {}
    for sdf in SDFS:
        scene = jaxflip.scenes.dam_break(
            dim=dim, resolution=resolution, free_surface="ghost", surface_sdf=sdf
        )
        step = jaxflip.make_step(scene.config)
        state = scene.state
        for _ in range(3):
            state = step(state, scene.params)
        jax.block_until_ready(state.x)
        runs[sdf] = (step, state, scene.params)
    times = {sdf: [] for sdf in SDFS}
    for _ in range(rounds):
        for sdf, (step, state, params) in runs.items():
            tick = time.perf_counter()
            for _ in range(steps):
                state = step(state, params)
            jax.block_until_ready(state.x)
            times[sdf].append((time.perf_counter() - tick) / steps * 1e3)
    return {sdf: statistics.median(t) for sdf, t in times.items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes only")
    parser.add_argument("--resolutions", type=int, nargs="+", help="wave grids (cells across)")
    parser.add_argument("--amplitudes", type=float, nargs="+", default=[0.005, 0.01, 0.02, 0.04])
    parser.add_argument("--costs", nargs="+", help="step-cost cases as DIM:RESOLUTION")
    add_out_argument(parser, "ghost_surface.md")
    args = parser.parse_args(argv)
    import jax

    resolutions = args.resolutions or ([32] if args.quick else [32, 64])
    amplitudes = args.amplitudes
    costs = args.costs or (["2:64"] if args.quick else ["2:128", "3:64"])
    costs = [tuple(int(v) for v in case.split(":")) for case in costs]
    lines = [
        "# The ghost-fluid surface: closest-particle against averaged SDF",
        "",
        f"`python experiments/ghost_surface.py {' '.join(argv or sys.argv[1:])}`  ",
        f"{os.cpu_count()} CPU cores (shared with other work), jax {jax.__version__}, float32.",
        "",
        "## Standing wave by amplitude",
        "",
        "Mode 1, depth 0.5 m in a 1 m square, FLIP 0.95, 3 periods; frequency error against "
        "linear theory and damping ratio gamma / omega of the fitted damped cosine.",
        "",
        "| grid | amplitude m | amplitude / dx | closest: error | closest: damping ratio "
        "| averaged: error | averaged: damping ratio |",
        "|---|---|---|---|---|---|---|",
    ]
    for resolution in resolutions:
        for amplitude in amplitudes:
            cells = [f"{resolution}^2", f"{amplitude:g}", f"{amplitude * resolution:.2f}"]
            for sdf in SDFS:
                error, damping = wave(resolution, amplitude, sdf)
                cells += [f"{error:+.1%}", f"{damping:.4f}"]
                print(
                    f"wave {resolution} A={amplitude} {sdf}: {error:+.1%} {damping:.4f}", flush=True
                )
            lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Cost of the ghost-fluid step",
        "",
        'Dam break, `free_surface="ghost"`, median ms per step over 5 rounds of 5 steps, the '
        "two SDFs alternating.",
        "",
        "| case | closest ms/step | averaged ms/step | averaged / closest |",
        "|---|---|---|---|",
    ]
    for dim, resolution in costs:
        ms = step_cost(dim, resolution)
        name = f"{dim}D {resolution}^{dim}"
        print(f"cost {name}: {ms}", flush=True)
        lines.append(
            f"| {name} | {ms['closest']:.2f} | {ms['averaged']:.2f} "
            f"| {ms['averaged'] / ms['closest']:.2f} |"
        )
    text = "\n".join(lines) + "\n"
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        f.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
