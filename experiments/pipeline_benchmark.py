"""Cost of the artist's pipeline: file size, write overhead per frame, export and render time.

    python experiments/pipeline_benchmark.py                  # 2D 64^2 and 3D 32^3 dam breaks
    python experiments/pipeline_benchmark.py --sizes 3:48 --frames 20

For each dam break it simulates `--frames` frames at 30 fps with `jaxflip.runner` (frames
and a checkpoint every 10 frames go to a fresh .h5 file), then reports: particles, bytes per
frame on disk against the raw bytes of x, v, colour, alive; seconds per frame of the same
run with and without the file; the median seconds of one
`FrameWriter.append` and one `checkpoint` (timed separately on the same states, in a second
file) against the median stepping seconds per frame; the export seconds per frame of PLY
particles and of the OBJ surface; and the seconds to render a still with the surface.
Writes experiments/results/pipeline.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time

from report import add_out_argument

HERE = os.path.dirname(os.path.abspath(__file__))


def run_case(dim: int, resolution: int, frames: int, folder: str) -> dict:
    import numpy as np

    from jaxflip import export, io, render, runner

    plan = runner.RunPlan(
        "dam_break", {"dim": dim, "resolution": resolution}, seconds=frames / 30.0, fps=30.0
    )
    path = os.path.join(folder, f"d{dim}_{resolution}.h5")
    result = runner.start(plan, path, overwrite=True)
    info = io.describe(path)
    step_s = statistics.median(info.frames["wall_time"][2:])  # past compilation
    scene = result.scene

    # The same frames without a file (the step is compiled already: runner caches it).
    import jax

    import jaxflip

    steps, _ = runner.frame_layout(scene.config.dt, plan.seconds, plan.fps)
    step, state = runner._step_for(scene.config), scene.state
    tick = time.perf_counter()
    for _ in range(info.n_frames - 1):
        state, _ = jaxflip.rollout(step, state, scene.params, n_steps=steps, every=steps)
        jax.block_until_ready(state)
    bare = (time.perf_counter() - tick) / (info.n_frames - 1)
    again = runner.start(plan, path, overwrite=True)  # compiled now: the writing run's cost
    with_file = again.seconds / (info.n_frames - 1)

    # Write overhead, timed on the same kind of states in a second file.
    states = [io.read_checkpoint(path, scene.state, scene.params, index=i).state for i in (0, -1)]
    appends, checkpoints = [], []
    with io.FrameWriter(os.path.join(folder, "overhead.h5"), scene, overwrite=True) as writer:
        for k in range(20):
            state = states[k % 2]
            tick = time.perf_counter()
            writer.append(state, steps=1, wall_time=0.0)
            appends.append(time.perf_counter() - tick)
            tick = time.perf_counter()
            writer.checkpoint(state, scene.params)
            checkpoints.append(time.perf_counter() - tick)

    data = io.read_frames(path, frames=[0])
    raw = sum(data[k][0].nbytes for k in io.PARTICLE_FIELDS)
    out = os.path.join(folder, "export")
    last = [info.n_frames - 1]
    particles = export.export_file(path, out, frames=last * 3, surface=False).seconds / 3
    surface = export.export_file(path, out, frames=last * 3, particles=False).seconds / 3
    tick = time.perf_counter()
    render.render_file(path, os.path.join(folder, "still.png"), surface=True)
    still = time.perf_counter() - tick
    return {
        "case": f"{dim}D {resolution}",
        "particles": int(np.sum(data["alive"][0])),
        "frames": info.n_frames,
        "file_MB": info.size_bytes / 1e6,
        "kB_per_frame": info.size_bytes / info.n_frames / 1e3,
        "raw_kB_per_frame": raw / 1e3,
        "step_s_per_frame": step_s,
        "bare_run_s_per_frame": bare,
        "run_with_file_s_per_frame": with_file,
        "append_ms": 1e3 * statistics.median(appends),
        "checkpoint_ms": 1e3 * statistics.median(checkpoints),
        "export_particles_s": particles,
        "export_surface_s": surface,
        "render_surface_still_s": still,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["2:64", "3:32"], help="DIM:RESOLUTION")
    parser.add_argument("--frames", type=int, default=30, help="frames to simulate per case")
    add_out_argument(parser, "pipeline.md")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for size in args.sizes:
            dim, resolution = (int(v) for v in size.split(":"))
            rows.append(run_case(dim, resolution, args.frames, folder))
            print(rows[-1], flush=True)
    keys = list(rows[0])
    lines = [
        "# Pipeline costs (files, export, render)",
        "",
        f"`python experiments/pipeline_benchmark.py --sizes {' '.join(args.sizes)} "
        f"--frames {args.frames}` on {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, float32.",
        "",
        "| " + " | ".join(keys) + " |",
        "|" + "---|" * len(keys),
    ]
    for row in rows:
        cells = [f"{v:.3g}" if isinstance(v, float) else str(v) for v in row.values()]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "append_ms / checkpoint_ms: one `FrameWriter.append` / `checkpoint` (gzip level 4 with",
        "shuffle, flushed); step_s_per_frame: median seconds of stepping per frame after",
        "compilation; export: seconds per frame for the PLY particle files (water + foam) and",
        "for the OBJ water surface (refine 2, no smoothing).",
    ]
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
