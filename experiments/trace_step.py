"""Where a jitted step's time goes, inside the step: XLA:CPU's own trace, thunk by thunk.

    python experiments/trace_step.py                      # 3D 64^3
    python experiments/trace_step.py --sizes 2:128 3:64 --steps 10 --top 30

`profile_step.py` jits each operator alone, which changes what XLA fuses. This script runs
the whole jitted dam-break step under `jax.profiler.trace` instead: XLA:CPU records one
event per thunk it executes (a loop fusion, a compiled kernel's custom call, a copy, a
while loop), named as in the compiled HLO. Each thunk is attributed to the operator whose
`jax.named_scope` (p2g, extrapolate, project, ...) its HLO instruction's metadata names,
and to "particles" or "grid" by its result's leading dimension.

Thunks may run at the same time on the two threads (XLA runs independent thunks
concurrently, and a loop fusion may itself be split over both), so their times add up to
more than the step's wall time; a thunk that shares the cores with another also looks
slower than it is alone. A while loop's event contains the events of its body's thunks,
so while loops are listed but left out of the sums.

Each traced call is also marked on the trace (`jax.profiler.TraceAnnotation`), so that its
wall time can be split into what happens before XLA starts the first thunk (Python, the
arguments, the hand-over to XLA's executor), the span of the thunks (and within it the
time no thunk runs on any thread) and what follows the last thunk (waking the caller, the
output arrays, `block_until_ready`): `call_timeline`.
Writes experiments/results/trace.md (`--out` to send it elsewhere).
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import statistics
import sys
import tempfile
import time

from report import add_out_argument, host, write_report

HERE = os.path.dirname(os.path.abspath(__file__))
# An instruction of the compiled HLO: name, result type, and its metadata's op_name.
_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = (\(?[a-z0-9]+\[[0-9,]*\])[^\n]*$", re.M)
_OP_NAME = re.compile(r'op_name="([^"]*)"')
# Scopes that are not operators: jit wrappers, loop bodies, lax.cond branches.
_NOT_OPERATORS = re.compile(r"^(jit\(|while|body|cond|branch_|closed_call|checkpoint)")
CALL = "trace_step: one step call"  # the annotation around each traced call


def hlo_instructions(hlo_text: str) -> dict[str, tuple[str, str]]:
    """{instruction name: (result type, op_name)} of a compiled module's text."""
    table = {}
    for match in _INSTRUCTION.finditer(hlo_text):
        op_name = _OP_NAME.search(match.group(0))
        table[match.group(1)] = (match.group(2), op_name.group(1) if op_name else "")
    return table


def operator_of(op_name: str) -> str:
    """The first `named_scope` of an op_name that names an operator ("" if none): its parts
    but the last, which is the primitive itself."""
    for part in op_name.split("/")[:-1]:
        if part and not _NOT_OPERATORS.match(part):
            return part
    return ""


def trace_events(directory: str) -> list[dict]:
    """The complete ("X") events of the newest trace written under `directory`."""
    files = sorted(glob.glob(os.path.join(directory, "plugins", "profile", "*", "*.trace.json.gz")))
    if not files:
        raise RuntimeError(f"jax.profiler wrote no *.trace.json.gz under {directory}")
    with gzip.open(files[-1]) as f:
        events = json.load(f)["traceEvents"]
    return [e for e in events if e.get("ph") == "X"]


def call_timeline(events: list[dict], thunk_names) -> dict[str, float]:
    """Where the wall time of the annotated calls goes: medians over the calls, in ms.

    Args:
      events: complete trace events ({"name", "ts", "dur"} in us, any thread), with one
        event named `CALL` around each call; thunk_names: the names of the thunks (the
        compiled HLO's instructions). While loops are left out: their bodies' thunks are
        events of their own.

    Returns: {"call", "before", "span", "idle", "after", "thunks"}: the call's wall time;
      from its start to the first thunk's; from the first thunk's start to the last one's
      end; the part of that span in which no thunk runs on any thread; from the last
      thunk's end to the call's; the thunks' summed times (they may overlap).
    """
    calls = sorted((e for e in events if e["name"] == CALL), key=lambda e: e["ts"])
    thunks = sorted(
        (e["ts"], e["ts"] + e["dur"])
        for e in events
        if e["name"] in thunk_names and not e["name"].startswith("while")
    )
    columns = collections.defaultdict(list)
    for call in calls:
        start, end = call["ts"], call["ts"] + call["dur"]
        inside = [(a, b) for a, b in thunks if start <= a < end]
        if not inside:
            continue
        busy, (low, high) = 0.0, inside[0]
        for a, b in inside[1:]:  # the union of the intervals, sorted by start
            if a > high:
                busy += high - low
                low, high = a, b
            else:
                high = max(high, b)
        busy += high - low
        first, last = inside[0][0], max(b for _, b in inside)
        columns["call"].append(end - start)
        columns["before"].append(first - start)
        columns["span"].append(last - first)
        columns["idle"].append(last - first - busy)
        columns["after"].append(end - last)
        columns["thunks"].append(sum(b - a for a, b in inside))
    return {key: statistics.median(values) * 1e-3 for key, values in columns.items()}


def trace_case(
    dim: int, resolution: int, warm: int, steps: int, max_substeps: int | None = None
) -> dict:
    """Per-thunk times [ms per step] of the jitted dam-break step, with their attribution.

    `max_substeps` None keeps the scene's adaptive schedule; 1 is one fixed substep per
    step, as in `compare_phiflow.py`.
    """
    import jax

    import jaxflip

    extra = {} if max_substeps is None else {"max_substeps": max_substeps}
    scene = jaxflip.scenes.dam_break(dim=dim, resolution=resolution, **extra)
    step = jaxflip.make_step(scene.config)
    state, params = scene.state, scene.params
    for _ in range(warm):
        state = step(state, params)
    state = jax.block_until_ready(state)
    # The same compilation the step runs: lowered from the same argument types.
    compiled = step._jitted.lower(state, params).compile()
    table = hlo_instructions(compiled.as_text())
    n_particles = state.x.shape[0]
    # Without the Python tracer, which records every Python call and would lengthen the
    # host's part of each call several times over; XLA's thunks are host-tracer events.
    options = jax.profiler.ProfileOptions()
    options.python_tracer_level = 0
    with tempfile.TemporaryDirectory() as directory:
        with jax.profiler.trace(directory, profiler_options=options):
            tick = time.perf_counter()
            for _ in range(steps):
                with jax.profiler.TraceAnnotation(CALL):
                    state = jax.block_until_ready(step(state, params))
            wall_ms = (time.perf_counter() - tick) * 1e3 / steps
        events = trace_events(directory)
    thunks = collections.defaultdict(float)
    for event in events:
        if event["name"] in table:
            thunks[event["name"]] += event["dur"] * 1e-3 / steps  # us -> ms per step
    rows = []
    for name, ms in thunks.items():
        result, op_name = table[name]
        kind = {"ffi_call": "kernel", "while": "while"}.get(name.split(".")[0], "xla")
        leading = re.match(r"\(?[a-z0-9]+\[(\d+)", result)
        place = "particles" if leading and int(leading.group(1)) == n_particles else "grid"
        rows.append(
            {
                "thunk": name,
                "ms": ms,
                "operator": operator_of(op_name) or "(unscoped)",
                "kind": kind,
                "place": place,
                "result": result,
            }
        )
    return {
        "case": f"{dim}D {'x'.join(map(str, scene.config.shape))}",
        "particles": int(state.n_alive),
        "wall_ms": wall_ms,
        "rows": rows,
        "timeline": call_timeline(events, table),
    }


def markdown(results, argv, top: int) -> str:
    import jax

    out = [
        "# Inside the step: XLA:CPU's trace, thunk by thunk\n",
        f"`python experiments/trace_step.py {' '.join(argv)}`  ",
        f"{host()}, "
        f"jax {jax.__version__} on {jax.devices()[0].platform}, float32, the default dam "
        "break. ms are per step, summed over a thunk's executions; thunks overlap on the two "
        "threads, so the sums exceed the wall time (see the script's docstring). "
        "'kernel': a compiled jaxflip kernel (custom call); 'xla': XLA's own fusions and "
        "copies; while loops contain their bodies' thunks and are not summed.\n",
    ]
    for r in results:
        rows = [row for row in r["rows"] if row["kind"] != "while"]
        total = sum(row["ms"] for row in rows)
        out.append(
            f"\n## {r['case']}, {r['particles']:,} particles: {r['wall_ms']:.2f} ms per step "
            f"on the wall (traced), {total:.2f} ms of thunks\n"
        )
        groups = collections.defaultdict(lambda: [0.0, 0])
        for row in rows:
            key = (row["operator"], row["kind"], row["place"])
            groups[key][0] += row["ms"]
            groups[key][1] += 1
        t = r["timeline"]
        if t:
            out.append(
                "Where a call's wall time goes (`call_timeline`, medians over the traced "
                "calls, ms):\n\n"
                "| call | before the first thunk | thunks' span | of it, no thunk running "
                "| after the last thunk | thunks summed |\n|---|---|---|---|---|---|\n"
                f"| {t['call']:.3f} | {t['before']:.3f} | {t['span']:.3f} | {t['idle']:.3f} "
                f"| {t['after']:.3f} | {t['thunks']:.3f} |\n"
            )
        out.append("| operator (named scope) | kind | on | ms | thunks | share |")
        out.append("|---|---|---|---|---|---|")
        for (operator, kind, place), (ms, count) in sorted(groups.items(), key=lambda g: -g[1][0]):
            if ms >= 0.005:
                out.append(
                    f"| {operator} | {kind} | {place} | {ms:.2f} | {count} | "
                    f"{100 * ms / total:.0f}% |"
                )
        out.append(f"\nThe {top} longest thunks:\n")
        out.append("| thunk | operator | result | ms |\n|---|---|---|---|")
        for row in sorted(r["rows"], key=lambda row: -row["ms"])[:top]:
            out.append(
                f"| {row['thunk']} | {row['operator']} | `{row['result']}` | {row['ms']:.3f} |"
            )
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["3:64"])
    parser.add_argument("--warm", type=int, default=5, help="dam-break steps before tracing")
    parser.add_argument("--steps", type=int, default=10, help="steps traced")
    parser.add_argument("--top", type=int, default=25, help="longest thunks listed")
    parser.add_argument(
        "--max-substeps",
        type=int,
        default=None,
        help="substeps per step at most (1: one fixed substep, as in compare_phiflow.py)",
    )
    add_out_argument(parser, "trace.md")
    args = parser.parse_args(argv)
    results = []
    for size in args.sizes:
        dim, resolution = map(int, size.split(":"))
        results.append(trace_case(dim, resolution, args.warm, args.steps, args.max_substeps))
    write_report(markdown(results, argv, args.top), args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
