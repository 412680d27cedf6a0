"""Render the thesis' collision scenes and time them.

    python experiments/scenes.py                        # 3D, 64 cells along x, 2 s each
    python experiments/scenes.py --resolution 48 --seconds 1 --scenes lighthouse bridge
    python experiments/scenes.py --dim 2 --resolution 128

For each scene (lighthouse, bridge, farm house, beach, dam break on a plane): build it, run
it frame by frame (one compiled `rollout` call per frame), write a GIF with the colliders in
grey to `--out`, and record particles, steps, substeps, CG iterations, compile seconds and
wall seconds per simulated second (steady state: the first frame, which compiles, is left
out) in `scenes.md` and `scenes.json` there, with the closest any particle came to a solid
over the run (signed distance in cells, negative inside; the tests require > -0.5).
`--resolution` counts cells along the 2 m channel; the 1 m plane scene gets half as many.
"""

from __future__ import annotations

import argparse
import json
import os
import time

from report import host

HERE = os.path.dirname(os.path.abspath(__file__))
SCENES = ("lighthouse", "bridge", "farm_house", "beach", "dam_break_plane")
# Camera per scene (elevation, azimuth): the thesis films the bridge from behind the flow and
# the farm house from another side.
VIEWS = {
    "lighthouse": (35.0, -55.0),
    "bridge": (25.0, -125.0),
    "farm_house": (30.0, -30.0),
    "beach": (20.0, -75.0),
    "dam_break_plane": (20.0, -60.0),
}


def run_scene(name: str, dim: int, resolution: int, seconds: float, fps: int, out: str) -> dict:
    import jax
    import numpy as np

    import jaxflip
    from jaxflip import colliders, render

    tick = time.perf_counter()
    # `resolution` is cells along the 2 m channel; the plane scene's box is 1 m long, so it
    # gets half as many cells along x: the same cell size.
    if name == "dam_break_plane":
        resolution = max(4, resolution // 2)
    scene = jaxflip.scenes.SCENES[name](dim=dim, resolution=resolution)
    step = jaxflip.make_step(scene.config)
    setup_s = time.perf_counter() - tick
    config = scene.config
    steps_per_frame = max(1, round(1.0 / (fps * config.dt)))
    n_frames = max(2, round(seconds / (steps_per_frame * config.dt)))
    state = scene.state
    frames = [jax.tree_util.tree_map(np.asarray, state)]
    wall, substeps, iterations = [], [], []
    for _ in range(n_frames):
        tick = time.perf_counter()
        state, per_step = jaxflip.rollout(
            step, state, scene.params, n_steps=steps_per_frame, every=1
        )
        jax.block_until_ready(state)
        wall.append(time.perf_counter() - tick)
        substeps.append(np.asarray(per_step.stats.substeps))
        iterations.append(np.asarray(per_step.stats.cg_iterations))
        frames.append(jax.tree_util.tree_map(np.asarray, state))
    xs = np.stack([f.x for f in frames])
    alive = np.stack([f.alive for f in frames])
    phi = colliders.evaluate(config.colliders, xs)
    closest = float(np.min(np.where(alive, phi, np.inf))) / config.dx
    steady = float(np.mean(wall[1:]))
    frame_seconds = steps_per_frame * config.dt
    path = os.path.join(out, f"{name}_{dim}d.gif")
    elev, azim = VIEWS[name]
    render.save_animation(
        path, xs, np.stack([f.colour for f in frames]), alive,
        np.asarray([f.t for f in frames]), config.domain_size, fps=fps,
        colliders=config.colliders, elev=elev, azim=azim, size=(6.0, 4.5) if dim == 3 else
        (6.0, 3.4), point_size=1.5 if dim == 3 else 3.0,
    )  # fmt: skip
    return {
        "scene": name,
        "dim": dim,
        "grid": "x".join(map(str, config.shape)),
        "collider": type(config.colliders[0]).__name__,
        "particles": scene.n_particles,
        "alive_at_end": int(alive[-1].sum()),
        "dt": config.dt,
        "steps": steps_per_frame * n_frames,
        "simulated_s": frame_seconds * n_frames,
        "mean_substeps": float(np.mean(np.concatenate(substeps))),
        "mean_cg_iterations": float(np.mean(np.concatenate(iterations))),
        "setup_s": setup_s,
        "compile_s": wall[0] - steady,
        "wall_s": float(np.sum(wall)),
        "s_per_simulated_s": steady / frame_seconds,
        "closest_to_collider_cells": closest,
        "gif": os.path.basename(path),
        "gif_kb": os.path.getsize(path) / 1024,
    }


def write_table(rows: list[dict], path: str, command: str) -> None:
    import jax

    lines = [
        "# Collision scenes",
        "",
        f"`{command}`  ",
        f"{host()} (shared), jax {jax.__version__} on "
        f"{jax.default_backend()}, float32. Wall time per simulated second is the steady "
        "state (first frame, which compiles, left out); timings were taken on a loaded "
        "machine and are noisy.",
        "",
        "| scene | dim | grid | collider | particles | alive at end | steps | substeps/step "
        "| CG it./projection | compile s | s per simulated s | closest particle to a solid "
        "(cells, < 0: inside) | GIF |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['scene']} | {r['dim']}D | {r['grid']} | {r['collider']} | "
            f"{r['particles']:,} | {r['alive_at_end']:,} | {r['steps']} | "
            f"{r['mean_substeps']:.2f} | {r['mean_cg_iterations']:.0f} | {r['compile_s']:.1f} | "
            f"{r['s_per_simulated_s']:.1f} | {r['closest_to_collider_cells']:+.4f} | "
            f"[{r['gif']}]({r['gif']}) ({r['gif_kb']:.0f} kB) |"
        )
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=os.path.join(HERE, "results"))
    parser.add_argument("--dim", type=int, default=3, choices=(2, 3))
    parser.add_argument("--resolution", type=int, default=64, help="cells along x")
    parser.add_argument("--seconds", type=float, default=2.0, help="simulated time per scene")
    parser.add_argument("--fps", type=int, default=12, help="GIF frames per simulated second")
    parser.add_argument("--scenes", nargs="+", default=list(SCENES), choices=SCENES)
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    command = "python experiments/scenes.py " + " ".join(
        [f"--dim {args.dim}", f"--resolution {args.resolution}", f"--seconds {args.seconds}"]
    )
    suffix = "" if args.dim == 3 else f"_{args.dim}d"
    rows = []
    for name in args.scenes:
        row = run_scene(name, args.dim, args.resolution, args.seconds, args.fps, args.out)
        rows.append(row)
        print(
            f"{name}: {row['grid']} {row['particles']:,} particles, "
            f"{row['s_per_simulated_s']:.1f} s per simulated s, closest to a solid "
            f"{row['closest_to_collider_cells']:+.4f} cells, {row['gif']} {row['gif_kb']:.0f} kB",
            flush=True,
        )
        # The table so far after every scene: an interrupted run keeps the scenes it ran.
        write_table(rows, os.path.join(args.out, f"scenes{suffix}.md"), command)
        with open(os.path.join(args.out, f"scenes{suffix}.json"), "w") as f:
            json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
