"""The `jaxflip` command line.

jaxflip run                      # 2D dam break, 3 s, writes dam_break.h5 + dam_break.gif
jaxflip run tank --dim 3 --resolution 24 --seconds 1
jaxflip scenes                   # list the scenes
"""

from __future__ import annotations

import argparse
import inspect
import os
import sys
import time

EXIT_USAGE = 2


def _progress(frame, n_frames, t, particles, ms_per_step, eta, stream=sys.stderr):
    stream.write(
        f"\rframe {frame}/{n_frames}  t={t:.3f} s  particles={particles}  "
        f"{ms_per_step:.1f} ms/step  ETA {eta:.0f} s   "
    )
    stream.flush()


def _scene_kwargs(args) -> dict:
    kwargs = {"dim": args.dim}
    if args.resolution is not None:
        kwargs["resolution"] = args.resolution
    if args.dt is not None:
        kwargs["dt"] = args.dt
    if args.seed is not None:
        kwargs["seed"] = args.seed
    if args.flip_ratio is not None:
        kwargs["flip_ratio"] = args.flip_ratio
    return kwargs


def run(args) -> int:
    import jax

    import jaxflip
    from jaxflip import io, render

    builder = jaxflip.scenes.SCENES[args.scene]
    out = args.out or f"{args.scene}.h5"
    preview = os.path.splitext(out)[0] + ".gif"
    if os.path.exists(out) and not args.force:
        print(f"error: {out} exists; pass --force to overwrite it", file=sys.stderr)
        return EXIT_USAGE
    try:
        scene = builder(**_scene_kwargs(args))
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return EXIT_USAGE
    config = scene.config
    steps_per_frame = max(1, round(1.0 / (args.fps * config.dt)))
    n_frames = max(1, round(args.seconds / (steps_per_frame * config.dt)))
    step = jaxflip.make_step(config)
    print(
        f"{scene.name}: dim={config.dim} grid={config.shape} particles={scene.n_particles} "
        f"dt={config.dt:.5f} s, {n_frames} frames x {steps_per_frame} steps -> {out}",
        file=sys.stderr,
    )
    state = scene.state
    started = time.perf_counter()
    with io.FrameWriter(out, scene, overwrite=args.force) as writer:
        writer.append(state)
        for k in range(1, n_frames + 1):
            tick = time.perf_counter()
            state, _ = jaxflip.rollout(
                step, state, scene.params, n_steps=steps_per_frame, every=steps_per_frame
            )
            jax.block_until_ready(state)
            writer.append(state)
            elapsed = time.perf_counter() - started
            ms = (time.perf_counter() - tick) * 1e3 / steps_per_frame
            _progress(
                k, n_frames, float(state.t), int(state.n_alive), ms, elapsed / k * (n_frames - k)
            )
    sys.stderr.write("\n")
    render.preview_file(out, preview)
    print(
        f"wrote {out} ({n_frames + 1} frames) and {preview} in "
        f"{time.perf_counter() - started:.1f} s",
        file=sys.stderr,
    )
    return 0


def list_scenes(args) -> int:
    from jaxflip import scenes

    for name, builder in scenes.SCENES.items():
        summary = (inspect.getdoc(builder) or "").splitlines()[0]
        signature = inspect.signature(builder)
        print(f"{name}: {summary}")
        for parameter in signature.parameters.values():
            if parameter.kind is parameter.VAR_KEYWORD:
                print("    **options: any Config field or Params value")
            else:
                print(f"    {parameter.name} = {parameter.default!r}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from jaxflip.scenes import SCENES

    parser = argparse.ArgumentParser(prog="jaxflip", description="Differentiable FLIP liquids")
    sub = parser.add_subparsers(dest="command")
    p_run = sub.add_parser("run", help="simulate a scene, write an .h5 file and a GIF preview")
    p_run.add_argument("scene", nargs="?", default="dam_break", choices=sorted(SCENES))
    p_run.add_argument("--dim", type=int, default=2, choices=(2, 3))
    p_run.add_argument("--resolution", type=int, default=None, help="cells along x")
    p_run.add_argument("--seconds", type=float, default=3.0, help="simulated time [s]")
    p_run.add_argument("--fps", type=int, default=30, help="frames per simulated second")
    p_run.add_argument("--dt", type=float, default=None, help="time step [s]")
    p_run.add_argument("--seed", type=int, default=None)
    p_run.add_argument("--flip-ratio", type=float, default=None, dest="flip_ratio")
    p_run.add_argument("--out", default=None, help="output .h5 path (default SCENE.h5)")
    p_run.add_argument("--force", action="store_true", help="overwrite an existing file")
    p_run.set_defaults(func=run)
    p_scenes = sub.add_parser("scenes", help="list the scenes and their parameters")
    p_scenes.set_defaults(func=list_scenes)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        args = parser.parse_args(["run", *([] if argv is None else argv)])
    if getattr(args, "seconds", 1.0) <= 0 or getattr(args, "fps", 1) <= 0:
        parser.error("--seconds and --fps must be positive")
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
