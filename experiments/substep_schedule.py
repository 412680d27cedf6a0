"""What the adaptive substep schedule costs over a fixed one, in one process.

    python experiments/substep_schedule.py                   # 2D 128^2 and 3D 64^3
    python experiments/substep_schedule.py --sizes 3:64 --rounds 12

The dam break's default `Config` (adaptive: between `substeps` = 1 and `max_substeps` = 8
substeps, chosen from the CFL number each step) and the same config with `max_substeps = 1`
(fixed) are stepped alternately in blocks of 5 steps, so both see the same machine load.
While the dam break takes one substep per step the two compute the same thing; the
difference is the schedule's own cost (the CFL reduction and the loop around the substeps).
Medians and minima of `--rounds` blocks. Writes experiments/results/substep_schedule.md.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

from report import add_out_argument, host, write_report

BLOCK = 5  # steps timed one by one per round and schedule


def compare(dim: int, resolution: int, rounds: int) -> dict:
    """Per-step times [s] of the adaptive and the fixed schedule, alternating."""
    import jax

    import jaxflip

    scene = jaxflip.scenes.dam_break(dim=dim, resolution=resolution)
    configs = {"adaptive": scene.config, "fixed": scene.config.replace(max_substeps=1)}
    steps = {name: jaxflip.make_step(config) for name, config in configs.items()}
    states, times, substeps = {}, {name: [] for name in steps}, {name: [] for name in steps}
    for name, step in steps.items():
        state = scene.state
        for _ in range(6):  # compile, then warm up
            state = step(state, scene.params)
        states[name] = jax.block_until_ready(state)
    for _ in range(rounds):
        for name, step in steps.items():
            for _ in range(BLOCK):
                tick = time.perf_counter()
                states[name] = jax.block_until_ready(step(states[name], scene.params))
                times[name].append(time.perf_counter() - tick)
                substeps[name].append(int(states[name].stats.substeps))
    return {"particles": scene.n_particles, "times": times, "substeps": substeps}


def markdown(results: dict, args) -> str:
    import jax

    lines = [
        "# Adaptive against fixed substep schedule: dam break",
        "",
        f"`python experiments/substep_schedule.py --sizes {' '.join(args.sizes)} "
        f"--rounds {args.rounds}`  ",
        f"{host()}, jax {jax.__version__} on "
        f"{jax.default_backend()}, float32, default dt and solver settings, 2^d particles "
        f"per cell; {args.rounds} rounds of {BLOCK} steps per schedule, alternating.",
        "",
        "| case | particles | schedule | substeps/step | ms/step median | ms/step min |",
        "|---|---|---|---|---|---|",
    ]
    for case, r in results.items():
        for name, times in r["times"].items():
            mean_substeps = sum(r["substeps"][name]) / len(r["substeps"][name])
            lines.append(
                f"| {case} | {r['particles']:,} | {name} | {mean_substeps:.2f} | "
                f"{statistics.median(times) * 1e3:.2f} | {min(times) * 1e3:.2f} |"
            )
    lines += [
        "",
        "The adaptive schedule's extra cost is the adaptive median minus the fixed median of "
        "the same case (meaningful while both take one substep per step).",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["2:128", "3:64"])
    parser.add_argument("--rounds", type=int, default=12)
    add_out_argument(parser, "substep_schedule.md")
    args = parser.parse_args(argv)
    results = {}
    for spec in args.sizes:
        dim, resolution = (int(s) for s in spec.split(":"))
        shape = "x".join([str(resolution)] * dim)
        results[f"{dim}D {shape}"] = compare(dim, resolution, args.rounds)
    write_report(markdown(results, args), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
