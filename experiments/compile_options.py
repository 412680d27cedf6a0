"""XLA:CPU's compiler options on the jaxflip step: compile time, step time, same results?

    python experiments/compile_options.py                        # 2D 64^2 ... 3D 64^3
    python experiments/compile_options.py --sizes 2:64 3:32 --rounds 20

Three sets of options: 'default', XLA's (the fusion emitters, LLVM backend level 3), what
users get; 'older', the older loop emitters; 'suite', the older emitters at backend level
0, what the test suite compiles with (`tests/conftest.py`). Per size, the float32 dam-break
step is compiled each way in this process (per-program compiler options, so that all see
the same process and machine), then called alternately, `--rounds` rounds of 5 steps from
the state after 5 steps; the results after 25 steps are compared with the default's, bit
for bit or by the largest difference in x. Then the float64 gradient of a 4-step rollout
(the suite's kind of program, like the centroid losses of `tests/test_gradients.py`) is
traced, lowered and compiled at 2D 16^2 and 3D 8^3 in fresh processes, with the options
set in XLA_FLAGS as the suite sets them.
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

from report import add_out_argument, host, write_report

HERE = os.path.dirname(os.path.abspath(__file__))
OPTIONS = {
    "default": {"xla_cpu_use_fusion_emitters": True, "xla_backend_optimization_level": 3},
    "older": {"xla_cpu_use_fusion_emitters": False, "xla_backend_optimization_level": 3},
    "suite": {"xla_cpu_use_fusion_emitters": False, "xla_backend_optimization_level": 0},
}
# The same, as XLA_FLAGS for a fresh process (the gradient's compile times).
FLAGS = {
    name: " ".join(f"--{key}={str(value).lower()}" for key, value in options.items())
    for name, options in OPTIONS.items()
}


def _compile(f, args, options):
    """(compiled, seconds) for jax.jit(f, compiler_options=options) at args."""
    import jax

    tick = time.perf_counter()
    compiled = jax.jit(f, compiler_options=options).lower(*args).compile()
    return compiled, time.perf_counter() - tick


def step_case(dim: int, resolution: int, rounds: int) -> dict:
    """Compile s and ms/step of the float32 step with each set of options, alternating
    calls, and how far each one's state after 25 steps is from the default's."""
    import jax
    import numpy as np

    import jaxflip

    scene = jaxflip.scenes.dam_break(dim=dim, resolution=resolution)
    step = jaxflip.make_step(scene.config)
    args = (scene.state, scene.params)
    compiled, compile_s = {}, {}
    for name, options in OPTIONS.items():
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
    same = {
        name: all(
            np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
            for a, b in zip(finals["default"], finals[name], strict=True)
        )
        for name in finals
    }
    alive = finals["default"][2]
    x_difference = {
        name: float(np.max(np.abs(final[0] - finals["default"][0])[alive]))
        for name, final in finals.items()
    }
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
        "x_difference": x_difference,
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
    """`gradient_times` in fresh processes, with the options in XLA_FLAGS as the suite sets
    them (`FLAGS`), alternating. (In one process, the emitters' choice as a per-program
    compiler option measured no faster for this program.)"""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    row = {"case": f"{dim}D {'x'.join([str(resolution)] * dim)}"}
    row.update({name: [] for name in FLAGS})
    for _ in range(rounds):
        for name, flag in FLAGS.items():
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

    names = " / ".join(OPTIONS)
    out = [
        "# XLA:CPU's compiler options: compile time and step time",
        "",
        f"`python experiments/compile_options.py {' '.join(argv)}`".replace(" `", "`"),
        f"{host()}, jax {jax.__version__} on cpu. 'default': XLA's options (the fusion "
        "emitters, LLVM backend level 3), what users get; 'older': "
        "`xla_cpu_use_fusion_emitters=false`; 'suite': the older emitters and "
        "`xla_backend_optimization_level=0`, what the test suite compiles with "
        "(`tests/conftest.py`). All compiled in one process, as per-program compiler options.",
        "",
        "## The float32 dam-break step",
        "",
        f"ms/step: median of {rounds} rounds x 5 steps, the programs alternating. 'against "
        "default': x, v and alive after 25 steps from the same state, 'same' bit for bit, "
        "else the largest difference in x of the live particles [m].",
        "",
        f"| case | particles | compile s {names} | ms/step {names} | against default: "
        f"{' / '.join(list(OPTIONS)[1:])} |",
        "|---|---|---|---|---|",
    ]

    def against(r, name):
        return "same" if r["same"][name] else f"{r['x_difference'][name]:.1e}"

    for r in steps:
        compile_s = " / ".join(f"{r['compile_s'][name]:.2f}" for name in OPTIONS)
        ms = " / ".join(f"{r['ms'][name]:.2f}" for name in OPTIONS)
        same = " / ".join(against(r, name) for name in list(OPTIONS)[1:])
        out.append(f"| {r['case']} | {r['particles']:,} | {compile_s} | {ms} | {same} |")
    out += [
        "",
        "## A float64 rollout gradient (4 steps), as the tests compile it",
        "",
        "Each in a fresh process with the options set in XLA_FLAGS, as the suite does, the "
        "processes alternating; one number per process.",
        "",
        f"| case | trace + lower s {names} | "
        + " | ".join(f"XLA compile s {name}" for name in OPTIONS)
        + " |",
        "|---|---|" + "---|" * len(OPTIONS),
    ]

    def listed(runs, key):
        return ", ".join(f"{run[key]:.2f}" for run in runs)

    for r in gradients:
        lower = " / ".join(listed(r[name], "lower_s") for name in OPTIONS)
        compiles = " | ".join(listed(r[name], "compile_s") for name in OPTIONS)
        out.append(f"| {r['case']} | {lower} | {compiles} |")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["2:64", "2:128", "3:32", "3:64"])
    parser.add_argument("--gradient-sizes", nargs="*", default=["2:16", "3:8"])
    parser.add_argument("--rounds", type=int, default=20)
    add_out_argument(parser, "compile_options.md")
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
