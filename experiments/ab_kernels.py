"""Two versions of the compiled kernels, timed side by side in one process.

    python experiments/ab_kernels.py --base HEAD~1                  # 2D 64^2 ... 3D 64^3
    python experiments/ab_kernels.py --base 1eb6411 --sizes 3:32 --rounds 60

On a shared 2-core VM the same step has measured up to 2.4x as long in one minute as in
another (performance.md, sections 24 and 39), so two trees timed in separate processes, even
alternating, differ by more than most kernel changes gain. Here the kernel sources of a git
revision (`--base`) and of the working tree are each compiled into their own library, with
every FFI target renamed (`JaxflipX` -> `AbBaseX`, `AbNewX`), and registered in the same
process. The Python code is this tree's for both: the experiment compares the kernels only,
so the base revision's kernels must take the arguments and attributes this tree passes
(a mismatch shows as an FFI error or a differing hash).

For each size, on the dam break:

- the pressure solve alone (`native.mgpcg` to the configured tolerance) on systems taken
  every 4th of 40 steps, both versions on the same systems, alternating call by call;
- the whole jitted step, one `StepFn` traced against each library, 5 steps of each in turn
  for `--rounds` rounds;
- whether the versions agree: the solves' largest difference and iteration counts, and a
  hash of x and v after 70 steps of each from the same start.

Two libraries in one process share the caches, so the absolute times are not those of a
process that runs one; compare the ratios. Writes experiments/results/ab_kernels.md.
"""

from __future__ import annotations

import argparse
import copy
import ctypes
import hashlib
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

from report import DEFAULT_SIZES, HERE, add_out_argument, host, write_report

ROOT = pathlib.Path(HERE).parent
VERSIONS = ("base", "new")
PREFIX = {"base": "AbBase", "new": "AbNew"}
# native.TARGETS as this tree defines them (filled by `main`), kept while `use_version`
# swaps them.
TARGETS: dict = {}


def kernel_sources(version: str, revision: str, folder: pathlib.Path) -> list[pathlib.Path]:
    """The kernel sources of `version` (the git `revision`, or the working tree for "new")
    written to `folder` with their FFI targets renamed; returns the .cc paths."""
    from jaxflip import native

    folder.mkdir(parents=True, exist_ok=True)
    sources = []
    for path in (*native.SOURCES, *native.HEADERS):
        if version == "new":
            text = path.read_text()
        else:
            relative = path.relative_to(ROOT).as_posix()
            shown = subprocess.run(
                ["git", "-C", str(ROOT), "show", f"{revision}:{relative}"],
                capture_output=True,
                text=True,
            )
            if shown.returncode != 0:  # a file this tree added: the revision's do not need it
                continue
            text = shown.stdout
        target = folder / path.name
        target.write_text(text.replace("Jaxflip", PREFIX[version]))
        if path.suffix == ".cc":
            sources.append(target)
    return sources


def load_version(version: str, revision: str, folder: pathlib.Path) -> list[str]:
    """Compile and register `version`'s kernels under its renamed targets; returns the
    targets this tree calls that the version does not define (a kernel added since)."""
    import jax

    from jaxflip import native

    library = folder / f"kernels-{version}.so"
    command = [
        os.environ.get("CXX", "c++"),
        *native.FLAGS,
        *native.TUNED_FLAGS,
        f"-I{jax.ffi.include_dir()}",
        f"-I{folder / version}",
        *map(str, kernel_sources(version, revision, folder / version)),
        "-o",
        str(library),
    ]
    subprocess.run(command, check=True, capture_output=True)
    handle = ctypes.cdll.LoadLibrary(str(library))
    missing = []
    for names in TARGETS.values():
        for name in names.values():
            renamed = name.replace("Jaxflip", PREFIX[version])
            if not hasattr(handle, renamed):
                missing.append(name)
                continue
            jax.ffi.register_ffi_target(renamed, jax.ffi.pycapsule(getattr(handle, renamed)), "cpu")
    return missing


def use_version(version: str) -> None:
    """Make the next traces call `version`'s kernels."""
    from jaxflip import native

    for dtype, names in TARGETS.items():
        native.TARGETS[dtype] = {k: v.replace("Jaxflip", PREFIX[version]) for k, v in names.items()}


def pressure_systems(scene, step, count: int = 10):
    """(b, kernel levels) of the dam break's pressure solve every 4th of 4 * count steps."""
    import jax
    import jax.numpy as jnp

    from jaxflip import boundary, extrapolate, multigrid, projection, surface, transfer

    config = scene.config
    geometry = boundary.make_geometry(config)
    solid = jnp.asarray(geometry.solid)
    solid_face = tuple(jnp.asarray(s) for s in geometry.solid_face)

    @jax.jit
    def system_of(x, v, alive):
        fluid = surface.mark_fluid(x, alive, solid, config)
        u, valid = transfer.p2g(x, v, alive, config)
        layers, kernels = config.extrapolation_layers, config.transfer_kernels
        u, _ = extrapolate.extrapolate(u, valid, solid_face, layers, kernels, with_valid=False)
        system = projection.make_pressure_system(fluid, solid_face, None)
        b = projection.pressure_rhs(boundary.enforce_boundary(u, solid_face), system, config.dx)
        return b, multigrid.kernel_levels(multigrid.build_hierarchy(system))

    state, systems = scene.state, []
    for k in range(4 * count):
        state = step(state, scene.params)
        if k % 4 == 3:
            systems.append(system_of(state.x, state.v, state.alive))
    return systems


def compare_solve(scene, systems, rounds: int) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxflip import multigrid, native

    config = scene.config

    def never(b):  # the kernels are registered, so the XLA fallback is never lowered
        return b, jnp.zeros((), jnp.int32), jnp.zeros((), b.dtype)

    def solver():  # a new function each time: jit shares its traces between wrappers of one
        def solve(b, levels):
            return native.mgpcg(
                b,
                levels,
                config.mg_sweeps,
                multigrid.COARSE_SWEEPS,
                multigrid.OMEGA,
                config.cg_tol,
                config.cg_max_iter,
                never,
            )

        return jax.jit(solve)

    solvers, results = {}, {}
    for version in VERSIONS:
        use_version(version)  # traced now, against this version's targets
        solvers[version] = solver()
        results[version] = [jax.block_until_ready(solvers[version](*s)) for s in systems]
    difference = max(
        float(jnp.max(jnp.abs(a[0] - b[0])) / max(float(jnp.max(jnp.abs(a[0]))), 1e-30))
        for a, b in zip(results["base"], results["new"], strict=True)
    )
    times = {v: [] for v in VERSIONS}
    for r in range(rounds):
        for version in VERSIONS if r % 2 == 0 else VERSIONS[::-1]:
            tick = time.perf_counter()
            for system in systems:
                jax.block_until_ready(solvers[version](*system))
            times[version].append((time.perf_counter() - tick) / len(systems))
    return {
        **{f"solve_{v}_us": statistics.median(times[v]) * 1e6 for v in VERSIONS},
        **{f"iterations_{v}": int(np.sum([int(r[1]) for r in results[v]])) for v in VERSIONS},
        "solve_difference": difference,
    }


def compare_step(scene, rounds: int) -> dict:
    import jax
    import numpy as np

    import jaxflip

    steps, states = {}, {}
    for version in VERSIONS:
        use_version(version)
        steps[version] = jaxflip.make_step(scene.config)
        states[version] = jax.block_until_ready(steps[version](scene.state, scene.params))
    for _ in range(10):
        for version in VERSIONS:
            states[version] = steps[version](states[version], scene.params)
    times = {v: [] for v in VERSIONS}
    for r in range(rounds):
        for version in VERSIONS if r % 2 == 0 else VERSIONS[::-1]:
            for _ in range(5):
                tick = time.perf_counter()
                states[version] = jax.block_until_ready(
                    steps[version](states[version], scene.params)
                )
                times[version].append(time.perf_counter() - tick)
    hashes = {}
    for version in VERSIONS:
        state = scene.state
        for _ in range(70):
            state = steps[version](state, scene.params)
        data = np.asarray(state.x).tobytes() + np.asarray(state.v).tobytes()
        hashes[version] = hashlib.sha1(data).hexdigest()[:10]
    return {
        **{f"step_{v}_ms": statistics.median(times[v]) * 1e3 for v in VERSIONS},
        **{f"hash_{v}": hashes[v] for v in VERSIONS},
    }


def markdown(rows: list[dict], args, argv) -> str:
    import jax

    lines = [
        "# Two versions of the compiled kernels, side by side in one process",
        "",
        f"`python experiments/ab_kernels.py {' '.join(argv)}`  ",
        f"{host()}, jax {jax.__version__}, float32, the "
        f"default dam break. base: the kernels of `{args.base}`; new: the working tree's. "
        "Solve: `native.mgpcg` to the configured tolerance on 10 pressure systems of the first "
        f"40 steps, median of {args.rounds} alternating rounds. Step: the jitted step, 5 steps "
        f"of each in turn for {args.rounds} rounds, median. Two libraries share one process's "
        "caches, so compare the ratios, not the absolute times.",
        "",
        "| size | particles | solve base / new us | ratio | CG iterations base / new | "
        "largest solve difference | step base / new ms | ratio | 70-step hash base / new |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['size']} | {row['particles']:,} | {row['solve_base_us']:.1f} / "
            f"{row['solve_new_us']:.1f} | {row['solve_new_us'] / row['solve_base_us']:.3f} | "
            f"{row['iterations_base']} / {row['iterations_new']} | "
            f"{row['solve_difference']:.1e} | {row['step_base_ms']:.3f} / "
            f"{row['step_new_ms']:.3f} | {row['step_new_ms'] / row['step_base_ms']:.3f} | "
            f"{row['hash_base']} / {row['hash_new']} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", default="HEAD", help="git revision of the base kernels")
    parser.add_argument("--sizes", nargs="+", default=list(DEFAULT_SIZES))
    parser.add_argument("--rounds", type=int, default=40)
    add_out_argument(parser, "ab_kernels.md")
    args = parser.parse_args(argv)

    import jax

    import jaxflip
    from jaxflip import native

    if not native.available():
        print(
            f"the compiled kernels are unavailable: {native.unavailable_reason()}", file=sys.stderr
        )
        return 1
    TARGETS.update(copy.deepcopy(native.TARGETS))
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for version in VERSIONS:
            missing = load_version(version, args.base, pathlib.Path(folder))
            if missing:
                print(
                    f"the {version} kernels ({args.base if version == 'base' else 'this tree'}) "
                    f"lack targets this tree's step calls: {', '.join(missing)}; compare "
                    "against a revision that defines them",
                    file=sys.stderr,
                )
                return 2
        try:
            for size in args.sizes:
                dim, resolution = map(int, size.split(":"))
                scene = jaxflip.scenes.dam_break(dim=dim, resolution=resolution)
                systems = pressure_systems(scene, jaxflip.make_step(scene.config))
                row = {"size": f"{dim}D {resolution}^{dim}", "particles": scene.n_particles}
                row |= compare_solve(scene, systems, args.rounds)
                row |= compare_step(scene, args.rounds)
                rows.append(row)
                print(row, flush=True)
                jax.clear_caches()
        finally:
            native.TARGETS.update(TARGETS)
    write_report(markdown(rows, args, argv), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
