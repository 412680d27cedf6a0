"""The one way the experiment scripts publish a report: write it, then print it. Also the
command line shared by the kernel comparisons (`transfer_kernels.py`, `multigrid_kernel.py`),
the compiled kernels made ready before a benchmark times anything, whole calls timed in
alternating rounds, the host's name and its copy bandwidth for the reports' headers."""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_SIZES = ("2:64", "2:128", "2:256", "3:32", "3:64")
FLOAT = 4  # bytes of a float32


def ready_kernels() -> float:
    """Builds (or loads from JAXFLIP_CACHE_DIR) jaxflip's compiled kernels; seconds taken.

    Once per machine and source: a first call builds the library (~1 minute), later ones
    load it. The benchmarks call it before they time anything, so that no compile time
    includes it."""
    from jaxflip import native

    tick = time.perf_counter()
    native.available()
    return time.perf_counter() - tick


def timed_rounds(runs: dict, rounds: int) -> tuple[dict, dict]:
    """Each of `runs` (name -> a function of no arguments returning JAX arrays) called once,
    which compiles it, then `rounds` (>= 1) rounds calling each in turn, blocked on: so on a
    shared host every run sees the same load. Returns ({name: seconds of the first call},
    {name: median seconds of the rounds})."""
    import jax

    first, times = {}, {name: [] for name in runs}
    for name, run in runs.items():
        tick = time.perf_counter()
        jax.block_until_ready(run())
        first[name] = time.perf_counter() - tick
    for _ in range(rounds):
        for name, run in runs.items():
            tick = time.perf_counter()
            jax.block_until_ready(run())
            times[name].append(time.perf_counter() - tick)
    return first, {name: statistics.median(t) for name, t in times.items()}


def bandwidth(size_bytes: int = 2**30, repeats: int = 5) -> dict:
    """Best-of-`repeats` copy bandwidth [GB/s] (bytes read + bytes written per second) of a
    float32 array of `size_bytes`, with NumPy (`np.copyto`) and with XLA (`a + 1` jitted).
    Also a 1 MiB copy (cache resident) repeated, for the cache ceiling.

    The same code on this project's shared hosts ran 1.7x apart within one session
    (performance.md, sections 43 and 45) and the copy bandwidth moved with it, so the
    benchmarks report it beside their times: a reader can tell a slow phase of the host
    from a slower simulator."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    def best(fn, moved, reps):
        times = []
        for _ in range(reps):
            tick = time.perf_counter()
            fn()
            times.append(time.perf_counter() - tick)
        return moved / min(times) / 1e9

    def numpy_copy():
        a = np.ones(size_bytes // FLOAT, np.float32)
        b = np.empty_like(a)
        np.copyto(b, a)
        return best(lambda: np.copyto(b, a), 2 * size_bytes, repeats)

    def xla_copy():
        # Donated input: the output reuses its buffer, so no fresh pages are faulted in.
        scale = jax.jit(lambda x: x + jnp.float32(1.0), donate_argnums=0)
        box = [scale(jnp.ones(size_bytes // FLOAT, jnp.float32))]

        def once():
            box[0] = jax.block_until_ready(scale(box[0]))

        once()
        return best(once, 2 * size_bytes, repeats)

    numpy_gbs = numpy_copy()
    xla_gbs = xla_copy()
    small = np.ones(2**18, np.float32)  # 1 MiB
    small_out = np.empty_like(small)
    inner = 200

    def many():
        for _ in range(inner):
            np.copyto(small_out, small)

    cache_gbs = best(many, 2 * small.nbytes * inner, repeats)
    return {
        "array_gib": size_bytes / 2**30,
        "numpy_copy_gbs": numpy_gbs,
        "xla_copy_gbs": xla_gbs,
        "cache_copy_gbs": cache_gbs,
        "dram_gbs": max(numpy_gbs, xla_gbs),
    }


def host() -> str:
    """The machine in words for a report's header: CPU model, its widest vector extension
    and the core count ("AMD EPYC (AVX2, FMA), 2 cores"). Two hosts of this project ran the
    same step 1.9x apart (performance.md, section 39), so a table names its host."""
    import platform

    model, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name" and value.strip():
                    model = value.strip()
                elif key.strip() == "flags":
                    flags = set(value.split())
                    break
    except OSError:
        pass  # not Linux: the platform's name only
    widest = {"avx512f": "AVX-512", "avx2": "AVX2", "avx": "AVX", "asimd": "NEON"}
    extensions = [name for flag, name in widest.items() if flag in flags][:1]  # the widest
    if "fma" in flags:
        extensions.append("FMA")
    described = f"{model} ({', '.join(extensions)})" if extensions else model
    return f"{described}, {os.cpu_count()} cores"


def report_path(default_name: str):
    """An argparse `type` for a report's `--out`: a file path, or an existing folder (the
    report then goes into it as `default_name`). Checked when the arguments are parsed, so
    that a run of many minutes does not end on a path it cannot write: the folder is made if
    missing and must be writable, and the file must not be a folder."""

    def check(value: str) -> str:
        path = os.path.abspath(os.path.join(value, default_name) if os.path.isdir(value) else value)
        folder = os.path.dirname(path)
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError as error:
            raise argparse.ArgumentTypeError(f"cannot make the folder {folder}: {error}") from None
        if os.path.isdir(path) or not os.access(folder, os.W_OK):
            raise argparse.ArgumentTypeError(f"cannot write the report to {path}")
        return path

    return check


def add_out_argument(parser: argparse.ArgumentParser, default_name: str) -> None:
    """`--out`: where the report goes (default results/`default_name`; see `report_path`)."""
    parser.add_argument(
        "--out",
        type=report_path(default_name),
        default=os.path.join(HERE, "results", default_name),
        help=f"report file, or a folder for {default_name} (default: results/{default_name})",
    )


def write_report(text: str, path: str) -> None:
    """Write `text` to `path` (creating its folder) and print it."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write(text)
    print(text)


def kernel_comparison_args(
    description: str, report_name: str, argv=None, *, sizes=DEFAULT_SIZES, rounds: int = 15
):
    """Parse `--sizes`, `--rounds` and `--out` (defaults `sizes`, `rounds`, results/
    `report_name`) of a comparison of compiled kernels; None (with the reason on stderr)
    where the compiled kernels are unavailable."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--sizes", nargs="+", default=list(sizes))
    parser.add_argument("--rounds", type=int, default=rounds)
    add_out_argument(parser, report_name)
    args = parser.parse_args(argv)
    from jaxflip import native

    if not native.available():
        print(
            f"the compiled kernels are unavailable: {native.unavailable_reason()}", file=sys.stderr
        )
        return None
    return args
