"""XLA's scatter and gather against the compiled transfer kernels, in one process.

    python experiments/transfer_kernels.py                       # 2D 64^2 ... 3D 64^3
    python experiments/transfer_kernels.py --sizes 3:64 --rounds 30

Two tables, both with `Config.transfer_kernels` "xla" and "native" timed alternately in one
process, so both see the same machine load:

- the operations alone on a warmed-up dam-break state, as the step calls them: the P2G
  splat onto all d face lattices (2 channels each: momentum and weight), and the
  interpolation of d face fields of 1 and of 2 channels (the RK2 sample and G2P), median
  and minimum of `--rounds` calls (with "xla", one scatter or gather per axis);
- the whole jitted step, median of `--rounds` steps each.

Writes experiments/results/transfer_kernels.md.
"""

from __future__ import annotations

import math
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


def operations(scene, kernels: str) -> dict:
    """Jitted splat / interpolation calls (all axes) with `kernels`; name -> (fn, args)."""
    import jax
    import jax.numpy as jnp

    from jaxflip import native

    config = scene.config.replace(transfer_kernels=kernels)
    x, v, alive = scene.state.x, scene.state.v, scene.state.alive
    lattices = native.face_lattices(config)
    mass = alive.astype(x.dtype)

    def splat(x, v):
        values = jnp.stack([mass[:, None] * v, jnp.broadcast_to(mass[:, None], v.shape)], 2)
        return native.splat_faces(x, values, config)

    def interpolate(x, fields):
        return native.interpolate_faces(x, fields, config)

    one = [jnp.linspace(0.0, 1.0, math.prod(shape)) for shape, _ in lattices]
    two = [jnp.stack([f, 1.0 - f], axis=1) for f in one]
    return {
        "P2G splat (2 ch.)": (jax.jit(splat), (x, v)),
        "interpolation (1 ch.)": (jax.jit(interpolate), (x, one)),
        "interpolation (2 ch.)": (jax.jit(interpolate), (x, two)),
    }


def compare_case(dim: int, resolution: int, rounds: int) -> tuple[list, list]:
    """Rows for the operations table and the step table of one size."""
    import jax

    import jaxflip

    scene = jaxflip.scenes.dam_break(dim=dim, resolution=resolution)
    label = f"{dim}D {'x'.join(map(str, scene.config.shape))}"
    ops = {k: operations(scene, k) for k in KERNELS}
    op_rows = []
    for name in ops["xla"]:
        times = {k: [] for k in KERNELS}
        for k in KERNELS:
            _timed(*_unpack(ops[k][name]))  # compile
        for _ in range(rounds):
            for k in KERNELS:
                times[k].append(_timed(*_unpack(ops[k][name])))
        op_rows.append((label, name, times))
    steps, states = {}, {}
    for k in KERNELS:
        steps[k] = jaxflip.make_step(scene.config.replace(transfer_kernels=k))
        state = scene.state
        for _ in range(5):
            state = steps[k](state, scene.params)
        states[k] = jax.block_until_ready(state)
    times = {k: [] for k in KERNELS}
    for _ in range(rounds):
        for k in KERNELS:
            tick = time.perf_counter()
            states[k] = jax.block_until_ready(steps[k](states[k], scene.params))
            times[k].append(time.perf_counter() - tick)
    return op_rows, [(label, scene.n_particles, times)]


def _unpack(entry):
    fn, args = entry
    return (fn, *args)


def _ms(values, how) -> float:
    return (statistics.median(values) if how == "median" else min(values)) * 1e3


def markdown(op_rows, step_rows, args) -> str:
    import jax

    lines = [
        "# XLA's scatter and gather against the compiled transfer kernels",
        "",
        f"`python experiments/transfer_kernels.py {' '.join(sys.argv[1:])}`  ",
        f"{host()}, jax {jax.__version__} on "
        f"{jax.devices()[0].platform}, float32, dam break with 2^d particles per cell. "
        f"Both settings of `Config.transfer_kernels` were timed alternately in one process, "
        f"{args.rounds} rounds.",
        "",
        "## The operations alone (all axes of one call), ms",
        "",
        "| case | operation | xla median | native median | xla min | native min "
        "| speed-up (medians) |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, name, t in op_rows:
        x, n = _ms(t["xla"], "median"), _ms(t["native"], "median")
        lines.append(
            f"| {label} | {name} | {x:.2f} | {n:.2f} | {_ms(t['xla'], 'min'):.2f} "
            f"| {_ms(t['native'], 'min'):.2f} | {x / n:.2f}x |"
        )
    lines += [
        "",
        "## The whole step, ms (median)",
        "",
        "| case | particles | xla | native | speed-up | native particle-steps/s |",
        "|---|---|---|---|---|---|",
    ]
    for label, particles, t in step_rows:
        x, n = _ms(t["xla"], "median"), _ms(t["native"], "median")
        lines.append(
            f"| {label} | {particles:,} | {x:.2f} | {n:.2f} | {x / n:.2f}x "
            f"| {particles / (n * 1e-3):.3g} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    args = kernel_comparison_args(__doc__.splitlines()[0], "transfer_kernels.md", argv)
    if args is None:
        return 1
    op_rows, step_rows = [], []
    for size in args.sizes:
        dim, resolution = map(int, size.split(":"))
        ops, step = compare_case(dim, resolution, args.rounds)
        op_rows += ops
        step_rows += step
        print(f"{size} done", flush=True)
    write_report(markdown(op_rows, step_rows, args), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
