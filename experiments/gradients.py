"""Gradient cost of rollouts: peak memory and gradient / forward time per checkpoint scheme.

    python experiments/gradients.py                       # 2D 64^2, 100/200/400 steps
    python experiments/gradients.py --steps 100 --resolution 32

For each substep schedule (fixed: one substep per step; adaptive: the default, up to 8),
checkpoint scheme ("none", "step", "sqrt") and horizon, one subprocess compiles
`jax.grad` of a scalar of the final state with respect to all `Params` and reports:

- XLA's peak buffer size of the compiled gradient (temporaries + arguments + outputs, from
  `compiled.memory_analysis()`): what the gradient itself needs;
- the process's peak resident memory (includes Python, JAX and the compiler);
- the best of 3 forward and gradient wall times, and their ratio.

Writes experiments/results/gradients.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

from report import add_out_argument, write_report

HERE = os.path.dirname(os.path.abspath(__file__))


def run_case(resolution: int, n_steps: int, scheme: str, max_substeps: int) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxflip

    scene = jaxflip.scenes.dam_break(dim=2, resolution=resolution, max_substeps=max_substeps)
    step = jaxflip.make_step(scene.config)
    weights = jnp.asarray(
        np.random.default_rng(0).normal(size=scene.state.x.shape), scene.state.x.dtype
    )

    def loss(params):
        final, _ = jaxflip.rollout(
            step, scene.state, params, n_steps=n_steps, every=n_steps, checkpoint=scheme
        )
        return jnp.mean(weights * final.x)

    forward = jax.jit(loss).lower(scene.params).compile()
    gradient = jax.jit(jax.grad(loss)).lower(scene.params).compile()
    memory = gradient.memory_analysis()
    peak = memory.temp_size_in_bytes + memory.argument_size_in_bytes + memory.output_size_in_bytes

    def best_of(fn, repeats=3):
        jax.block_until_ready(fn(scene.params))
        times = []
        for _ in range(repeats):
            tick = time.perf_counter()
            jax.block_until_ready(fn(scene.params))
            times.append(time.perf_counter() - tick)
        return min(times)

    t_forward = best_of(forward)
    t_gradient = best_of(gradient)
    return {
        "schedule": "fixed" if max_substeps == 1 else f"adaptive (<= {max_substeps})",
        "scheme": scheme,
        "steps": n_steps,
        "xla_peak_mib": peak / 2**20,
        "rss_peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "forward_s": t_forward,
        "gradient_s": t_gradient,
        "ratio": t_gradient / t_forward,
        "particles": scene.n_particles,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution", type=int, default=64)
    parser.add_argument("--steps", type=int, nargs="+", default=[100, 200, 400])
    parser.add_argument("--schemes", nargs="+", default=["none", "step", "sqrt"])
    parser.add_argument("--max-substeps", type=int, nargs="+", default=[1, 8], dest="max_substeps")
    add_out_argument(parser, "gradients.md")
    parser.add_argument("--case", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.case:
        n, scheme, max_substeps = args.case.split(":")
        print(json.dumps(run_case(args.resolution, int(n), scheme, int(max_substeps))))
        return 0
    rows = []
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    for max_substeps in args.max_substeps:
        for n in args.steps:
            for scheme in args.schemes:
                out = subprocess.run(
                    [
                        sys.executable,
                        __file__,
                        "--case",
                        f"{n}:{scheme}:{max_substeps}",
                        "--resolution",
                        str(args.resolution),
                    ],
                    capture_output=True,
                    text=True,
                    check=True,
                    env=env,
                )
                row = json.loads(out.stdout.strip().splitlines()[-1])
                rows.append(row)
                print(
                    f"{row['schedule']:>16} {scheme:>5} {n:4d} steps: XLA peak "
                    f"{row['xla_peak_mib']:8.1f} MiB, RSS {row['rss_peak_mib']:7.0f} MiB, "
                    f"forward {row['forward_s']:.2f} s, gradient {row['gradient_s']:.2f} s, "
                    f"ratio {row['ratio']:.2f}",
                    flush=True,
                )
    import jax

    text = (
        "# Gradient memory and time\n\n"
        f"`python experiments/gradients.py {' '.join(sys.argv[1:])}`  \n"
        f"2D dam break {args.resolution}^2 ({rows[0]['particles']} particles), float32, "
        f"{os.cpu_count()} cores {platform.machine()}, jax {jax.__version__} on CPU. "
        "Loss: a scalar of the final positions; gradient with respect to every Params leaf.\n\n"
        "| substeps | checkpoint | steps | XLA peak MiB | process RSS MiB | forward s "
        "| gradient s | gradient / forward |\n|---|---|---|---|---|---|---|---|\n"
        + "".join(
            f"| {r['schedule']} | {r['scheme']} | {r['steps']} | {r['xla_peak_mib']:.1f} "
            f"| {r['rss_peak_mib']:.0f} | {r['forward_s']:.2f} | {r['gradient_s']:.2f} "
            f"| {r['ratio']:.2f} |\n"
            for r in rows
        )
        + "\nXLA peak: temporaries + arguments + outputs of the compiled gradient "
        '(`memory_analysis()`). "step" keeps the pressure of each step as a residual so the '
        'backward recomputation skips the forward CG solve; "sqrt" nests segments of '
        "~sqrt(n) steps.\n"
    )
    write_report(text, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
