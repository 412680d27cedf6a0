"""What colliders cost per step: the 3D lighthouse with no collider, the mesh SDF, the analytic SDF.

    python experiments/collider_cost.py                 # 48 cells along x, writes collider_cost.md
    python experiments/collider_cost.py --resolution 64 --repeats 5

The three steps share one scene (same particles, same grid); only `Config.colliders` differs.
Each is timed from the same two states, interleaved `--repeats` times over `--steps` steps:
"calm" (t = 0, the water has not reached the tower: the push-out sits behind a `lax.cond`)
and "impact" (t = 0.5 s, the wave hits the tower). The "no collider" step is a reference for
the per-step cost only: its liquid would flow through the tower.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

from report import add_out_argument

HERE = os.path.dirname(os.path.abspath(__file__))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution", type=int, default=48, help="cells along x")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    add_out_argument(parser, "collider_cost.md")
    args = parser.parse_args(argv)

    import jax

    import jaxflip

    mesh_scene = jaxflip.scenes.lighthouse(dim=3, resolution=args.resolution)
    exact = jaxflip.scenes.lighthouse(dim=3, resolution=args.resolution, geometry="analytic")
    configs = {
        "no collider": mesh_scene.config.replace(colliders=()),
        "mesh (GridSDF)": mesh_scene.config,
        "analytic (Revolved)": exact.config,
    }
    steps = {name: jaxflip.make_step(config) for name, config in configs.items()}
    params = mesh_scene.params
    impact = mesh_scene.state
    for _ in range(round(0.5 / mesh_scene.config.dt)):
        impact = steps["mesh (GridSDF)"](impact, params)
    starts = {"calm (t = 0)": mesh_scene.state, "impact (t = 0.5 s)": impact}
    rows = []
    for phase, start in starts.items():
        times = {name: [] for name in steps}
        for step in steps.values():
            jax.block_until_ready(step(start, params))  # compile
        for _ in range(args.repeats):
            for name, step in steps.items():
                state = start
                tick = time.perf_counter()
                for _ in range(args.steps):
                    state = step(state, params)
                jax.block_until_ready(state)
                times[name].append((time.perf_counter() - tick) / args.steps * 1e3)
        base = statistics.median(times["no collider"])
        for name, values in times.items():
            ms = statistics.median(values)
            rows.append((phase, name, ms, ms / base))
            print(f"{phase:20s} {name:20s} {ms:7.1f} ms/step  x{ms / base:.2f}", flush=True)
    config = mesh_scene.config
    lines = [
        "# Collider cost per step",
        "",
        f"`python experiments/collider_cost.py --resolution {args.resolution} "
        f"--steps {args.steps} --repeats {args.repeats}`  ",
        f"3D lighthouse, grid {'x'.join(map(str, config.shape))}, "
        f"{mesh_scene.n_particles:,} particles; {platform.machine()}, {os.cpu_count()} cores "
        f"(shared with other jobs: noisy), jax {jax.__version__} on {jax.default_backend()}, "
        "float32; median over repeats.",
        "",
        "| phase | collider | ms/step | vs no collider |",
        "|---|---|---|---|",
    ]
    lines += [f"| {p} | {n} | {ms:.1f} | x{r:.2f} |" for p, n, ms, r in rows]
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
