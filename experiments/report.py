"""The one way the experiment scripts publish a report: write it, then print it. Also the
command line shared by the kernel comparisons (`transfer_kernels.py`, `multigrid_kernel.py`),
and the compiled kernels made ready before a benchmark times anything."""

from __future__ import annotations

import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_SIZES = ("2:64", "2:128", "2:256", "3:32", "3:64")


def ready_kernels() -> float:
    """Builds (or loads from JAXFLIP_CACHE_DIR) jaxflip's compiled kernels; seconds taken.

    Once per machine and source: a first call builds the library (~1 minute), later ones
    load it. The benchmarks call it before they time anything, so that no compile time
    includes it."""
    from jaxflip import native

    tick = time.perf_counter()
    native.available()
    return time.perf_counter() - tick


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
    parser.add_argument("--out", default=os.path.join(HERE, "results", report_name))
    args = parser.parse_args(argv)
    from jaxflip import native

    if not native.available():
        print(
            f"the compiled kernels are unavailable: {native.unavailable_reason()}", file=sys.stderr
        )
        return None
    return args
