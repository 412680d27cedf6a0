"""XLA:CPU's two loop emitters on the jaxflip step: compile time, step time, same results?

    python experiments/compile_options.py                        # 2D 64^2 ... 3D 64^3
    python experiments/compile_options.py --sizes 2:64 3:32 --rounds 20

The test suite compiles with the older emitters (`--xla_cpu_use_fusion_emitters=false` in
`tests/conftest.py`), users with the default ones. Per size, the float32 dam-break step is
compiled both ways in this process (per-program compiler options, so that both see the same
process and machine), then called alternately, `--rounds` rounds of 5 steps from the
state after 5 steps; the results after 25 steps are compared bit for bit. Then the float64
gradient of a 4-step rollout (the suite's kind of program, like the centroid losses of
`tests/test_gradients.py`) is traced, lowered and compiled at 2D 16^2 and 3D 8^3 in fresh
processes, with the emitter chosen in XLA_FLAGS as the suite does.
Writes experiments/results/compile_options.md (`--out` to send it elsewhere).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

from report import host, write_report

HERE = os.path.dirname(os.path.abspath(__file__))
EMITTERS = {
    "default": {"xla_cpu_use_fusion_emitters": True},
    "older": {"xla_cpu_use_fusion_emitters": False},
}


def _compile(f, args, options):
    """(compiled, seconds) for jax.jit(f, compiler_options=options) at args."""
    import jax

    tick = time.perf_counter()
    compiled = jax.jit(f, compiler_options=options).lower(*args).compile()
    return compiled, time.perf_counter() - tick


def step_case(dim: int, resolution: int, rounds: int) -> dict:
    """Compile s and ms/step of the float32 step with each emitter, alternating calls."""
    import jax
    import numpy as np

    import jaxflip

    scene = jaxflip.scenes.dam_break(dim=dim, resolution=resolution)
    step = jaxflip.make_step(scene.config)
    args = (scene.state, scene.params)
    compiled, compile_s = {}, {}
    for name, options in EMITTERS.items():
        compiled[name], compile_s[name] = _compile(step._traced_step, args, options)
    start = scene.state
    for _ in range(5):
        start = jax.block_until_ready(compiled["default"](start, scene.params))
    finals = {}
    for name, f in compiled.items():
        state = start
        for _ in range(25):
            state = f(state, scene.params)
        finals[name] = (np.asarray(state.x), np.asarray(state.v), np.asarray(state.alive))
    same = all(
        np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
        for a, b in zip(finals["default"], finals["older"], strict=True)
    )
    times = {name: [] for name in compiled}
    for _ in range(rounds):
        for name, f in compiled.items():
            state = start
            for _ in range(5):
                tick = time.perf_counter()
                state = jax.block_until_ready(f(state, scene.params))
                times[name].append(time.perf_counter() - tick)
    return {
        "case": f"{dim}D {'x'.join(map(str, scene.config.shape))}",
        "particles": scene.n_particles,
        "compile_s": compile_s,
        "ms": {name: statistics.median(t) * 1e3 for name, t in times.items()},
        "same": same,
    }


def gradient_times(dim: int, resolution: int) -> dict:
    """Trace + lower s and XLA compile s of a float64 4-step rollout gradient, in this
    process with its XLA_FLAGS (see `gradient_case`)."""
    import jax
    import jax.numpy as jnp

    import jaxflip

    jax.config.update("jax_enable_x64", True)
    scene = jaxflip.scenes.dam_break(dim=dim, resolution=resolution, cg_tol=1e-13)
    step = jaxflip.make_step(scene.config)
    direction = jnp.arange(1.0, dim + 1.0)

    def loss(params):
        final, _ = jaxflip.rollout(step, scene.state, params, n_steps=4, every=4)
        return jnp.mean(final.x @ direction)

    tick = time.perf_counter()
    lowered = jax.jit(jax.grad(loss)).lower(scene.params)
    lower_s = time.perf_counter() - tick
    tick = time.perf_counter()
    lowered.compile()
    return {"lower_s": lower_s, "compile_s": time.perf_counter() - tick}


def gradient_case(dim: int, resolution: int, rounds: int = 2) -> dict:
    """`gradient_times` in fresh processes, as the suite sets the emitter: XLA_FLAGS with
    and without `--xla_cpu_use_fusion_emitters=false`, alternating. (In one process, the
    same choice as a per-program compiler option measured no faster for this program.)"""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    flags = {"default": "", "older": "--xla_cpu_use_fusion_emitters=false"}
    row = {"case": f"{dim}D {'x'.join([str(resolution)] * dim)}", "default": [], "older": []}
    for _ in range(rounds):
        for name, flag in flags.items():
            child = subprocess.run(
                [sys.executable, __file__, "--gradient-child", f"{dim}:{resolution}"],
                env={**env, "XLA_FLAGS": flag},
                capture_output=True,
                text=True,
                check=True,
            )
            row[name].append(json.loads(child.stdout.strip().splitlines()[-1]))
    return row


def markdown(steps: list[dict], gradients: list[dict], argv, rounds: int) -> str:
    import jax

    out = [
        "# XLA:CPU's two loop emitters: compile time and step time",
        "",
        f"`python experiments/compile_options.py {' '.join(argv)}`".replace(" `", "`"),
        f"{host()}, jax {jax.__version__} on cpu. "
        "'default': XLA:CPU's fusion emitters (what users get); 'older': "
        "`xla_cpu_use_fusion_emitters=false` (what the test suite compiles with, "
        "`tests/conftest.py`). Both compiled in one process, as per-program compiler options.",
        "",
        "## The float32 dam-break step",
        "",
        f"ms/step: median of {rounds} rounds x 5 steps, the two programs alternating. 'same': "
        "x, v and alive after 25 steps from the same state, bit for bit.",
        "",
        "| case | particles | compile s default / older | ms/step default / older | same |",
        "|---|---|---|---|---|",
    ]
    for r in steps:
        out.append(
            f"| {r['case']} | {r['particles']:,} | {r['compile_s']['default']:.2f} / "
            f"{r['compile_s']['older']:.2f} | {r['ms']['default']:.2f} / {r['ms']['older']:.2f} "
            f"| {'yes' if r['same'] else 'no'} |"
        )
    out += [
        "",
        "## A float64 rollout gradient (4 steps), as the tests compile it",
        "",
        "Each in a fresh process with the emitter chosen in XLA_FLAGS, as the suite does, the "
        "two alternating; one number per process.",
        "",
        "| case | trace + lower s default / older | XLA compile s default | XLA compile s older |",
        "|---|---|---|---|",
    ]

    def listed(runs, key):
        return ", ".join(f"{run[key]:.2f}" for run in runs)

    for r in gradients:
        out.append(
            f"| {r['case']} | {listed(r['default'], 'lower_s')} / {listed(r['older'], 'lower_s')} "
            f"| {listed(r['default'], 'compile_s')} | {listed(r['older'], 'compile_s')} |"
        )
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["2:64", "2:128", "3:32", "3:64"])
    parser.add_argument("--gradient-sizes", nargs="*", default=["2:16", "3:8"])
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--out", default=os.path.join(HERE, "results", "compile_options.md"))
    parser.add_argument("--gradient-child", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.gradient_child:
        print(json.dumps(gradient_times(*map(int, args.gradient_child.split(":")))))
        return 0
    steps = [step_case(*map(int, s.split(":")), args.rounds) for s in args.sizes]
    gradients = [gradient_case(*map(int, s.split(":"))) for s in args.gradient_sizes]
    write_report(markdown(steps, gradients, argv, args.rounds), args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
