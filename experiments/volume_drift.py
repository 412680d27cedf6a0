"""What drives the plain solver's volume drift: particles per cell, transfer, advection, dt.

    python experiments/volume_drift.py          # 2D 64^2 and 3D 32^3, 5 s each
    python experiments/volume_drift.py --quick  # 2D 32^2 and 3D 16^3, 1 s

The sloshing dam break of `validate.py`'s volume check (the default column in a 1 m box),
without the volume correction unless a row says so, run for `--seconds`. For each run the
bulk volume (`analysis.bulk_volume`: the particles at the density of the liquid's interior
cells) and the occupied-cell volume (`analysis.occupied_cells`) at the end, relative to t = 0:
negative means the liquid was compressed, positive that it thinned out. The validation
report found the plain 2D slosh compressed (-21 % in 10 s at 4 particles per cell) and the
3D one thinned (+10 % at 8); the runs here vary one thing at a time from the defaults
(FLIP 0.95, midpoint (RK2) advection through the grid velocity, CFL 1, reflecting walls):

- particles per cell, with FLIP, PIC and APIC, and FLIP with the volume correction;
- at one density (2D 16, 3D 8 per cell): forward-Euler and particle-velocity advection, a
  quarter of the time step (RK2 and Euler), the thesis' wall response, and the XLA
  transfers instead of the compiled kernels (the same drift means the kernels are not its
  cause).

Writes experiments/results/volume_drift.md.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

from report import add_out_argument, host, write_report

TRANSFERS = {
    "FLIP": {},
    "PIC": {"flip_ratio": 0.0},
    "APIC": {"transfer": "apic"},
    "FLIP, volume_correction=0.2": {"volume_correction": 0.2},
}
# At one density: the advection scheme, the time step, the walls (each against the default).
SCHEMES = {
    "FLIP, RK2 (default)": {},
    "FLIP, forward Euler": {"advection": "euler"},
    "FLIP, particle velocity (thesis)": {"advection": "particle"},
    "FLIP, RK2, CFL 0.25": {"cfl": 0.25},
    "FLIP, forward Euler, CFL 0.25": {"advection": "euler", "cfl": 0.25},
    "FLIP, thesis walls": {"wall_response": "thesis"},
    "FLIP, RK2, XLA transfers": {"transfer_kernels": "xla"},
    "PIC, forward Euler": {"flip_ratio": 0.0, "advection": "euler"},
}


def drift(dim: int, resolution: int, particles_per_cell: int, seconds: float, options: dict):
    """(bulk volume change, occupied-cell change, particles, steps, wall s) of one slosh."""
    import jax

    import jaxflip
    from jaxflip import analysis

    scene = jaxflip.scenes.dam_break(
        dim=dim, resolution=resolution, particles_per_cell=particles_per_cell, **options
    )
    config = scene.config
    step = jaxflip.make_step(config)
    n_steps = math.ceil(seconds / config.dt)
    state = scene.state
    bulk0 = float(analysis.bulk_volume(state.x, state.alive, config))
    cells0 = float(analysis.occupied_cells(state.x, state.alive, config))
    tick = time.perf_counter()
    state, _ = jaxflip.rollout(step, state, scene.params, n_steps=n_steps, every=n_steps)
    jax.block_until_ready(state)
    wall = time.perf_counter() - tick
    bulk = float(analysis.bulk_volume(state.x, state.alive, config)) / bulk0 - 1.0
    cells = float(analysis.occupied_cells(state.x, state.alive, config)) / cells0 - 1.0
    return bulk, cells, scene.n_particles, n_steps, wall


def _row(label: str, result) -> str:
    bulk, cells, particles, steps, wall = result
    return f"| {label} | {particles:,} | {steps} | {bulk:+.1%} | {cells:+.1%} | {wall:.0f} |"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small grids, 1 s")
    parser.add_argument("--dims", type=int, nargs="+", choices=(2, 3), default=[2, 3])
    parser.add_argument("--resolution-2d", type=int)
    parser.add_argument("--resolution-3d", type=int)
    parser.add_argument("--seconds", type=float)
    parser.add_argument("--densities-2d", type=int, nargs="+", default=[4, 9, 16])
    parser.add_argument("--densities-3d", type=int, nargs="+", default=[4, 8, 27])
    add_out_argument(parser, "volume_drift.md")
    args = parser.parse_args(argv)
    import jax

    resolutions = {
        2: args.resolution_2d or (32 if args.quick else 64),
        3: args.resolution_3d or (16 if args.quick else 32),
    }
    seconds = args.seconds or (1.0 if args.quick else 5.0)
    densities = {2: args.densities_2d, 3: args.densities_3d}
    scheme_density = {2: 16, 3: 8}
    command = " ".join(argv if argv is not None else sys.argv[1:])
    lines = [
        "# The plain solver's volume drift",
        "",
        f"`{' '.join(['python experiments/volume_drift.py', command]).strip()}`  ",
        f"{host()}, jax {jax.__version__} on {jax.default_backend()}, float32. The sloshing "
        f"dam break (no volume correction unless stated), {seconds:g} s; bulk volume and occupied "
        "cells at the end relative to t = 0 (negative: compressed, positive: thinned out).",
        "",
    ]
    header = [
        "| run | particles | steps | bulk volume | occupied cells | run s |",
        "|---|---|---|---|---|---|",
    ]
    for dim in args.dims:
        grid = "x".join([str(resolutions[dim])] * dim)
        lines += [f"## {dim}D {grid}", "", "### Particles per cell", "", *header]
        for ppc in densities[dim]:
            for name, options in TRANSFERS.items():
                result = drift(dim, resolutions[dim], ppc, seconds, options)
                print(f"{dim}D {ppc} per cell {name}: {result}", flush=True)
                lines.append(_row(f"{ppc} per cell, {name}", result))
        density = scheme_density[dim]
        lines += ["", f"### Advection, time step, walls ({density} per cell)", "", *header]
        for name, options in SCHEMES.items():
            result = drift(dim, resolutions[dim], density, seconds, options)
            print(f"{dim}D {name}: {result}", flush=True)
            lines.append(_row(name, result))
        lines.append("")
    write_report("\n".join(lines) + "\n", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
