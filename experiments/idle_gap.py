"""The step after a pause: jaxflip's step time when other work, or nothing, comes between steps.

    python experiments/idle_gap.py                        # 2D 64^2, 2D 128^2, 3D 32^3
    python experiments/idle_gap.py --sizes 2:64 --rounds 5

`compare_phiflow.py` alternates one jaxflip step and one PhiFlow step, and at the small
sizes jaxflip measured slower there than in `benchmark.py`, which runs its steps back to
back. Here the same compiled step is timed with, before each step:

- nothing (back to back, as `benchmark.py`);
- a spin: Python busy-waits one PhiFlow step's time on one core;
- a sleep of that time (the process idle);
- a read of a 128 MB array (the caches evicted);
- one PhiFlow step (as in `compare_phiflow.py`, but always from the same state; where the
  `bench` extra is installed and `--no-phiflow` not given).

Each mode runs 20 steps from the same state, `--rounds` times, the modes interleaved; the
table gives each round's median. Writes experiments/results/idle_gap.md (`--out`).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

from report import add_out_argument, host, write_report

HERE = os.path.dirname(os.path.abspath(__file__))
MODES = ("back to back", "spin", "sleep", "evict caches", "PhiFlow step")


def _phiflow_step(config, state, params):
    """A compiled PhiFlow step and its arguments, or None without the `bench` extra. Loading
    PhiFlow switches JAX to float32 for the rest of the process (`phiflow_flip.load`)."""
    try:
        import phiflow_flip

        phiflow_flip.load()
    except ImportError:
        return None
    import jax

    step = phiflow_flip.make_step(config, flip_ratio=float(params.flip_ratio))
    args = (state.x, state.v, params.gravity)
    return jax.jit(step).lower(*args).compile(), args


def gap_case(dim: int, resolution: int, rounds: int, with_phiflow: bool = True) -> dict:
    """jaxflip's ms per step, one median per round, after each mode (module docstring)."""
    import jax
    import numpy as np

    import jaxflip

    # The scene of compare_phiflow.py: one substep per step.
    scene = jaxflip.scenes.dam_break(dim=dim, resolution=resolution, max_substeps=1)
    config, params = scene.config, scene.params
    step = jaxflip.make_step(config)._jitted.lower(scene.state, params).compile()
    start = scene.state
    for _ in range(5):
        start = jax.block_until_ready(step(start, params))
    phiflow = _phiflow_step(config, start, params) if with_phiflow else None
    if phiflow is not None:
        # PhiFlow steps from the same state each time: only their cost matters here.
        pf, pf_args = phiflow
        for _ in range(3):
            jax.block_until_ready(pf(*pf_args))
        tick = time.perf_counter()
        jax.block_until_ready(pf(*pf_args))
        gap_s = time.perf_counter() - tick
    else:
        gap_s = 0.02
    big = np.ones(128 * 2**20 // 8)

    def between(mode):
        if mode == "spin":
            tick = time.perf_counter()
            while time.perf_counter() - tick < gap_s:
                pass
        elif mode == "sleep":
            time.sleep(gap_s)
        elif mode == "evict caches":
            big.sum()
        elif mode == "PhiFlow step":
            jax.block_until_ready(pf(*pf_args))

    modes = [m for m in MODES if m != "PhiFlow step" or phiflow is not None]
    medians = {mode: [] for mode in modes}
    for _ in range(rounds):
        for mode in modes:
            state, times = start, []
            for _ in range(20):
                between(mode)
                tick = time.perf_counter()
                state = jax.block_until_ready(step(state, params))
                times.append(time.perf_counter() - tick)
            medians[mode].append(statistics.median(times) * 1e3)
    return {
        "case": f"{dim}D {'x'.join(map(str, config.shape))}",
        "particles": scene.n_particles,
        "gap_ms": gap_s * 1e3,
        "medians": medians,
    }


def markdown(results: list[dict], argv) -> str:
    import jax

    out = [
        "# The step after a pause",
        "",
        f"`python experiments/idle_gap.py {' '.join(argv)}`".replace(" `", "`"),
        f"{host()}, jax {jax.__version__} on cpu, float32, "
        "the dam break of `compare_phiflow.py`. ms per jaxflip step, one median per round "
        "(20 steps each), by what ran before each step; the gap is one PhiFlow step's time "
        "(20 ms without PhiFlow).",
        "",
    ]
    modes = [m for m in MODES if any(m in r["medians"] for r in results)]
    out.append("| case | particles | gap ms | " + " | ".join(modes) + " |")
    out.append("|---|---|---|" + "---|" * len(modes))
    for r in results:
        cells = [
            " ".join(f"{t:.2f}" for t in r["medians"][m]) if m in r["medians"] else "n/a"
            for m in modes
        ]
        out.append(
            f"| {r['case']} | {r['particles']:,} | {r['gap_ms']:.1f} | " + " | ".join(cells) + " |"
        )
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["2:64", "2:128", "3:32"])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--no-phiflow", action="store_true", help="leave out the PhiFlow mode")
    add_out_argument(parser, "idle_gap.md")
    args = parser.parse_args(argv)
    results = [
        gap_case(*map(int, s.split(":")), args.rounds, with_phiflow=not args.no_phiflow)
        for s in args.sizes
    ]
    write_report(markdown(results, argv), args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
