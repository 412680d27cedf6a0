"""The end of a substep in one compiled pass against the composition, side by side.

    python experiments/fused_advance.py                          # 2D 64^2 ... 3D 64^3
    python experiments/fused_advance.py --sizes 3:32 --rounds 60

`advance.advance` (G2P, the advection velocity, the move and walls, the dismissal) runs as
one kernel (`native.advance_particles`) from `native.ADVANCE_KERNEL_MIN_POINTS` particles,
else as the composition of three kernels and XLA's passes. Here both are traced at every
size, the fused pass with that threshold set to 0 and the composition with it set past the
particle count, and timed in one process, alternating (on a noisy 2-core VM two processes
differ by more than this change):

- the end of a substep alone, on the dam break's particles after 20 steps and the fields
  P2G gives there (u_old a scaled copy of u_new);
- the whole jitted step, 5 steps of each in turn per round;
- whether they agree: a hash of x and v after 40 steps of each from the same start.

Writes experiments/results/fused_advance.md.
"""

from __future__ import annotations

import hashlib
import statistics
import sys
import time

from report import host, kernel_comparison_args, write_report

SIZES = ("2:64", "2:128", "3:32", "3:64")
VERSIONS = ("composed", "fused")


def traced_with(version: str, build):
    """build() traced and compiled with the fused pass off ("composed") or at every size."""
    from jaxflip import native

    saved = native.ADVANCE_KERNEL_MIN_POINTS
    native.ADVANCE_KERNEL_MIN_POINTS = 0 if version == "fused" else sys.maxsize
    try:
        return build()
    finally:
        native.ADVANCE_KERNEL_MIN_POINTS = saved


def compare(dim: int, resolution: int, rounds: int) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxflip
    from jaxflip import advance, transfer

    scene = jaxflip.scenes.dam_break(dim=dim, resolution=resolution, max_substeps=1)
    config, params = scene.config, scene.params
    state = scene.state
    warm = jaxflip.make_step(config)
    for _ in range(20):
        state = warm(state, params)
    u_new, _ = jax.jit(lambda x, v, a: transfer.p2g(x, v, a, config))(state.x, state.v, state.alive)
    u_old = tuple(0.9 * c for c in u_new)
    dt = jnp.asarray(config.dt, state.x.dtype)
    args = (state.x, state.v, state.affine, state.alive, u_old, u_new, params, dt)

    ends, steps = {}, {}
    for version in VERSIONS:

        def build():
            end = jax.jit(lambda *a: advance.advance(*a, config))
            jax.block_until_ready(end(*args))
            step = jaxflip.make_step(config)
            jax.block_until_ready(step(state, params))
            return end, step

        ends[version], steps[version] = traced_with(version, build)
    end_times = {v: [] for v in VERSIONS}
    step_times = {v: [] for v in VERSIONS}
    states = dict.fromkeys(VERSIONS, state)
    for r in range(rounds):
        for version in VERSIONS if r % 2 == 0 else VERSIONS[::-1]:
            tick = time.perf_counter()
            for _ in range(10):
                jax.block_until_ready(ends[version](*args))
            end_times[version].append((time.perf_counter() - tick) / 10)
            for _ in range(5):
                tick = time.perf_counter()
                states[version] = jax.block_until_ready(steps[version](states[version], params))
                step_times[version].append(time.perf_counter() - tick)
    hashes = {}
    for version in VERSIONS:
        s = scene.state
        for _ in range(40):
            s = steps[version](s, params)
        hashes[version] = hashlib.sha1(
            np.asarray(s.x).tobytes() + np.asarray(s.v).tobytes()
        ).hexdigest()[:10]
    return {
        "size": f"{dim}D {resolution}^{dim}",
        "particles": scene.n_particles,
        **{f"end_{v}_us": statistics.median(end_times[v]) * 1e6 for v in VERSIONS},
        **{f"step_{v}_ms": statistics.median(step_times[v]) * 1e3 for v in VERSIONS},
        **{f"hash_{v}": hashes[v] for v in VERSIONS},
    }


def markdown(rows: list[dict], args, argv) -> str:
    import jax

    from jaxflip import native

    lines = [
        "# The end of a substep: one compiled pass against the composition",
        "",
        f"`python experiments/fused_advance.py {' '.join(argv)}`  ",
        f"{host()}, jax {jax.__version__}, float32, the default dam break, one substep per "
        f"step. Medians of {args.rounds} alternating rounds (the end of a substep: 10 calls "
        "per round; the step: 5 steps per round). The step uses the fused pass from "
        f"{native.ADVANCE_KERNEL_MIN_POINTS:,} particles; both columns here are traced at "
        "every size.",
        "",
        "| size | particles | end of substep composed / fused us | ratio | step composed / "
        "fused ms | ratio | 40-step hash composed / fused |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['size']} | {row['particles']:,} | {row['end_composed_us']:.1f} / "
            f"{row['end_fused_us']:.1f} | {row['end_fused_us'] / row['end_composed_us']:.3f} | "
            f"{row['step_composed_ms']:.3f} / {row['step_fused_ms']:.3f} | "
            f"{row['step_fused_ms'] / row['step_composed_ms']:.3f} | "
            f"{row['hash_composed']} / {row['hash_fused']} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = kernel_comparison_args(
        __doc__.splitlines()[0], "fused_advance.md", argv, sizes=SIZES, rounds=40
    )
    if args is None:
        return 1

    import jax

    rows = []
    for size in args.sizes:
        dim, resolution = map(int, size.split(":"))
        rows.append(compare(dim, resolution, args.rounds))
        print(rows[-1], flush=True)
        jax.clear_caches()
    write_report(markdown(rows, args, argv), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
