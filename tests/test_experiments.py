"""Pieces of the experiment scripts that carry logic: the validation report's reference data
and error measures, and the benchmark's byte count (the scripts themselves run for minutes)."""

import json
import os
import sys

import numpy as np
import pytest

EXPERIMENTS = os.path.join(
    os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments"
)
sys.path.insert(0, EXPERIMENTS)

import compare_phiflow  # noqa: E402
import validate  # noqa: E402


def test_martin_moyce_data_is_the_n2_2_table():
    t, z = validate.load_martin_moyce("table2")
    assert len(t) == 15 and np.all(np.diff(t) > 0) and np.all(np.diff(z) > 0)
    assert (t[0], z[0], t[-1], z[-1]) == (0.41, 1.11, 3.33, 4.11)
    # The digitised figure agrees with the table to a few per cent where they overlap.
    tf, zf = validate.load_martin_moyce("fig3")
    assert np.max(np.abs(np.interp(tf, t, z) / zf - 1)) < 0.05


def test_front_errors_and_best_time_shift():
    t_exp, z_exp = validate.load_martin_moyce()
    t_sim = np.linspace(0, 4, 401)
    z_exact = np.interp(t_sim, t_exp, z_exp)
    assert validate.front_errors(t_sim, z_exact, t_exp, z_exp)["mean_abs"] == pytest.approx(
        0, abs=1e-9
    )
    ahead = validate.front_errors(t_sim, 1.1 * z_exact, t_exp, z_exp)
    assert ahead["mean_abs"] == pytest.approx(0.1) and ahead["mean_signed"] > 0
    # A simulation that runs 0.2 ahead in time is realigned by a delay of 0.2.
    z_early = np.interp(t_sim + 0.2, t_exp, z_exp)
    shift, error = validate.best_time_shift(t_sim, z_early, t_exp[2:-2], z_exp[2:-2])
    assert shift == pytest.approx(0.2, abs=0.011) and error < 0.01


def test_step_bytes_counts_particles_grid_and_cg():
    small = compare_phiflow.step_bytes(1000, (32, 32), 2, 50)
    assert small["total"] == pytest.approx(
        sum(v for k, v in small.items() if k not in ("total", "working_set"))
    )
    more_cg = compare_phiflow.step_bytes(1000, (32, 32), 2, 100)
    # Each CG iteration moves ~13 cell vectors and the face coefficients, 4 bytes each.
    per_iteration = (more_cg["cg"] - small["cg"]) / 50
    cells, faces = 32 * 32, 2 * 32 * 33
    assert per_iteration == pytest.approx((13 * cells + faces) * 4)
    more_particles = compare_phiflow.step_bytes(2000, (32, 32), 2, 50)
    assert more_particles["total"] > small["total"] and more_particles["cg"] == small["cg"]
    assert compare_phiflow.step_bytes(1000, (16, 16, 16), 2, 50)["total"] > 0


def test_step_bytes_adds_one_v_cycle_per_multigrid_iteration():
    jacobi = compare_phiflow.step_bytes(1000, (32, 32), 2, 10)
    multigrid = compare_phiflow.step_bytes(1000, (32, 32), 2, 10, "multigrid", 2)
    assert jacobi["v_cycle"] == 0 and multigrid["cg"] == jacobi["cg"]
    # Levels 32^2, 16^2, 8^2 smooth 3 times (one sweep from zero + 2 after) with a residual,
    # restriction and prolongation; 4^2 is the coarsest with 24 sweeps.
    expected = 0.0
    for n in (32, 16, 8):
        cells, faces = n * n, 2 * n * (n + 1)
        coarse = (n // 2) ** 2
        expected += 3 * (4 * cells + faces) + (3 * cells + faces) + cells + 2 * coarse + 2 * cells
    expected += 24 * (4 * 16 + 2 * 4 * 5)
    assert multigrid["v_cycle"] == pytest.approx(10 * expected * 4)
    assert multigrid["total"] == pytest.approx(jacobi["total"] + multigrid["v_cycle"])


def test_step_bytes_counts_the_solve_over_the_solved_cells_only():
    dense = compare_phiflow.step_bytes(1000, (32, 32), 2, 10, "multigrid", 2)
    quarter = compare_phiflow.step_bytes(1000, (32, 32), 2, 10, "multigrid", 2, 256)
    assert quarter["cg"] == pytest.approx(dense["cg"] / 4)
    assert quarter["v_cycle"] == pytest.approx(dense["v_cycle"] / 4)
    for term in ("forces", "p2g", "mark_fluid", "extrapolate_enforce", "g2p", "advect_collide"):
        assert quarter[term] == dense[term]
    everything = compare_phiflow.step_bytes(1000, (32, 32), 2, 10, "multigrid", 2, 32 * 32)
    assert everything["total"] == pytest.approx(dense["total"])


def test_the_forward_rollouts_are_timed_alternately_from_the_same_states():
    """`compare_phiflow.rollout_times` runs jaxflip's rollout and another simulator's step
    under a scan (here a stand-in for PhiFlow's: the bench extra is not installed in CI),
    and `rollout_table` reports ms per step, particle-steps/s and the ratio of each."""
    import jax.numpy as jnp

    import jaxflip

    scene = jaxflip.scenes.dam_break(dim=2, resolution=16, max_substeps=1)
    step = jaxflip.make_step(scene.config)
    calls = []

    def other(x, v, gravity):  # traced once, under the scan
        calls.append(x.shape)
        return x + 1e-3 * v, v + 1e-3 * gravity

    state = scene.state
    pf_state = (state.x, state.v, jnp.asarray(scene.params.gravity))
    timed = compare_phiflow.rollout_times(step, state, scene.params, other, pf_state, 3, 2)
    assert calls == [state.x.shape] and timed["rollout_steps"] == 3
    assert timed["jaxflip_rollout_ms"] > 0 and timed["phiflow_rollout_ms"] > 0
    ratio = timed["phiflow_rollout_ms"] / timed["jaxflip_rollout_ms"]
    assert timed["rollout_ratio"] == pytest.approx(ratio)
    row = {"dim": 2, "grid": "16x16", "particles": 1000, **timed}
    row.update(jaxflip_rollout_ms=0.5, phiflow_rollout_ms=10.0, rollout_ratio=20.0)
    lines = compare_phiflow.rollout_table([{"case": "3:8", "error": "failed"}, row], 2)
    assert lines[0] == "## Forward rollout: 3 steps in one call"
    assert "| 2D 16x16 | 0.50 | 10.00 | 2e+06 | 1e+05 | **20.0x** |" in "\n".join(lines)
    assert compare_phiflow.rollout_table([{"case": "3:8", "error": "failed"}], 2) == []


def test_a_gradient_disagrees_with_its_central_difference_by_sign_or_a_factor_two():
    assert compare_phiflow._disagrees(0.008247, -0.0008155)  # opposite signs
    assert compare_phiflow._disagrees(-0.003, -0.001)  # a factor 3
    assert not compare_phiflow._disagrees(-0.001111, -0.001062)
    assert not compare_phiflow._disagrees(float("nan"), -0.001)  # reported as NaN instead
    assert not compare_phiflow._disagrees("not run", -0.001)


def test_the_transfer_kernel_comparison_writes_both_tables(tmp_path):
    import transfer_kernels

    from jaxflip import native

    if not native.available():
        pytest.skip(f"native kernel unavailable: {native.unavailable_reason()}")
    out = tmp_path / "kernels.md"
    assert transfer_kernels.main(["--sizes", "2:16", "--rounds", "2", "--out", str(out)]) == 0
    text = out.read_text()
    assert "| 2D 16x16 | P2G splat (2 ch.) |" in text
    assert "## The whole step" in text and "| 2D 16x16 | " in text.split("## The whole step")[1]


def test_the_multigrid_kernel_comparison_reports_same_iterations(tmp_path):
    import multigrid_kernel

    from jaxflip import native

    if not native.available():
        pytest.skip(f"native kernel unavailable: {native.unavailable_reason()}")
    out = tmp_path / "multigrid.md"
    assert multigrid_kernel.main(["--sizes", "2:16", "--rounds", "2", "--out", str(out)]) == 0
    rows = {line.split(" | ")[1]: line for line in out.read_text().splitlines() if "2D 16" in line}
    assert set(rows) == {"one V-cycle", "pressure projection", "whole step"}
    # The same operator, so the same CG iterations with either kernel.
    iterations = rows["pressure projection"].split("CG iterations ")[1].split(" |")[0]
    xla, compiled = iterations.split(" / ")
    assert xla == compiled
    difference = float(rows["one V-cycle"].split("max rel. difference ")[1].split(" |")[0])
    assert difference < 1e-5


def test_the_substep_schedule_comparison_writes_both_schedules(tmp_path):
    import substep_schedule

    out = tmp_path / "schedule.md"
    assert substep_schedule.main(["--sizes", "2:16", "--rounds", "1", "--out", str(out)]) == 0
    rows = [line.split(" | ") for line in out.read_text().splitlines() if "2D 16x16" in line]
    assert [row[2] for row in rows] == ["adaptive", "fixed"]
    assert rows[1][3] == "1.00"  # the fixed schedule: one substep per step
    assert all(float(row[4]) > 0 for row in rows)


def test_the_compiler_options_comparison_finds_the_same_step_to_rounding(tmp_path):
    import compile_options

    out = tmp_path / "emitters.md"
    args = ["--sizes", "2:16", "--gradient-sizes", "--rounds", "1", "--out", str(out)]
    assert compile_options.main(args) == 0
    row = next(line for line in out.read_text().splitlines() if line.startswith("| 2D 16x16"))
    cells = row.strip("| ").split(" | ")
    older, suite = cells[-1].split(" / ")
    assert older == "same"  # the emitters alone round alike on the default path
    assert suite == "same" or 0 < float(suite) < 1e-4  # level 0: rounding, in float64 here
    assert all(float(t) > 0 for t in cells[2].split(" / ") + cells[3].split(" / "))


def test_the_idle_gap_measurement_times_every_mode(tmp_path):
    import idle_gap

    out = tmp_path / "gap.md"
    # Without PhiFlow: loading it would switch this test process to float32.
    args = ["--sizes", "2:16", "--rounds", "1", "--no-phiflow", "--out", str(out)]
    assert idle_gap.main(args) == 0
    lines = out.read_text().splitlines()
    header = next(line for line in lines if line.startswith("| case"))
    row = next(line for line in lines if line.startswith("| 2D 16x16"))
    modes = header.strip("| ").split(" | ")[3:]
    assert modes == ["back to back", "spin", "sleep", "evict caches"]
    assert all(float(t) > 0 for t in row.strip("| ").split(" | ")[3:])


def test_operators_are_read_from_the_named_scopes_of_an_op_name():
    import trace_step

    assert trace_step.operator_of("jit(_traced_step)/while/body/p2g/cond/branch_0_fun/x") == "p2g"
    assert trace_step.operator_of("jit(_traced_step)/forces/exp") == "forces"
    assert trace_step.operator_of("jit(_traced_step)/while/body/jit(_where)/select_n") == ""
    assert trace_step.operator_of("") == ""


def test_a_calls_wall_time_is_split_around_its_thunks():
    """Before the first thunk, the thunks' span and the part of it with no thunk running
    (overlapping thunks counted once), after the last thunk: medians over the calls. While
    loops, events that are not thunks and thunks outside every call are left out."""
    import trace_step

    def event(name, ts, dur):
        return {"name": name, "ts": ts, "dur": dur}

    call = trace_step.CALL
    events = [
        event(call, 0, 100),
        event("fusion.1", 10, 20),  # 10-30
        event("ffi_call.2", 20, 20),  # 20-40, overlaps fusion.1
        event("while.3", 10, 80),  # contains its body's thunks: not counted
        event("copy.4", 50, 10),  # 50-60
        event("ThunkExecutor::Execute", 5, 90),  # not a thunk
        event("fusion.1", 150, 10),  # between the calls
        event(call, 200, 50),
        event("fusion.1", 210, 30),
    ]
    names = {"fusion.1", "ffi_call.2", "while.3", "copy.4"}
    timeline = trace_step.call_timeline(events, names)
    # First call: before 10, span 50 of which 10 idle (40-50), after 40, thunks 50, call 100;
    # second: 10, 30, 0, 10, 30, 50. Medians, in ms.
    expected = {"call": 75, "before": 10, "span": 40, "idle": 5, "after": 25, "thunks": 40}
    assert timeline == pytest.approx({k: v * 1e-3 for k, v in expected.items()})
    assert trace_step.call_timeline([event(call, 0, 10)], names) == {}


def test_the_step_trace_attributes_the_kernels_and_the_fusions(tmp_path):
    """The traced step's thunks are found in the compiled HLO and attributed to operators:
    the P2G kernel to p2g, the pressure solve to project, the extrapolation's kernel (or,
    without the kernels, its fusions) to extrapolate, the forces' fusions to forces."""
    import trace_step

    from jaxflip import native

    kind = "kernel" if native.available() else "xla"
    result = trace_step.trace_case(2, 32, warm=2, steps=2)
    groups = {(row["operator"], row["kind"]) for row in result["rows"]}
    assert {("extrapolate", kind), ("forces", "xla")} <= groups
    if native.available():
        assert {("p2g", "kernel"), ("project", "kernel")} <= groups
    assert all(row["ms"] >= 0 for row in result["rows"]) and result["wall_ms"] > 0
    t = result["timeline"]  # every traced call was annotated and ran thunks
    assert min(t.values()) >= 0 and t["idle"] <= t["span"] and t["thunks"] > 0
    # The three parts make up each call; the median of two calls is their mean, so they
    # make up the medians too.
    assert t["before"] + t["span"] + t["after"] == pytest.approx(t["call"], rel=1e-6)
    # One fixed substep: no while loop around the substep.
    single = trace_step.trace_case(2, 16, warm=1, steps=2, max_substeps=1)
    assert ("(unscoped)", "while") not in {(r["operator"], r["kind"]) for r in single["rows"]}
    out = tmp_path / "trace.md"
    argv = ["--sizes", "2:16", "--steps", "2", "--max-substeps", "1", "--out", str(out)]
    assert trace_step.main(argv) == 0
    text = out.read_text()
    assert "## 2D 16x16" in text and f"| extrapolate | {kind} | grid |" in text
    assert "Where a call's wall time goes" in text


def test_ab_kernels_renames_every_ffi_target_of_both_versions(tmp_path):
    import ab_kernels

    from jaxflip import native

    targets = [name for names in native.TARGETS.values() for name in names.values()]
    for version in ab_kernels.VERSIONS:
        if version == "base" and not (ab_kernels.ROOT / ".git").exists():
            continue  # the base sources come from git
        sources = ab_kernels.kernel_sources(version, "HEAD", tmp_path / version)
        assert {s.name for s in sources} == {s.name for s in native.SOURCES}
        text = "".join(p.read_text() for p in (tmp_path / version).iterdir())
        assert "Jaxflip" not in text
        prefix = ab_kernels.PREFIX[version]
        for name in targets:  # every target the Python side calls is defined, renamed
            assert f"({name.replace('Jaxflip', prefix)}," in text


def test_the_fused_advance_comparison_finds_the_same_particles(tmp_path, cli):
    """As users run it, in a fresh process: the suite's compiler options (conftest) round
    the composition differently from the kernel."""
    import subprocess

    import fused_advance

    from jaxflip import native

    if not native.available():
        pytest.skip(f"native kernel unavailable: {native.unavailable_reason()}")
    threshold = native.ADVANCE_KERNEL_MIN_POINTS
    assert fused_advance.traced_with("fused", lambda: native.ADVANCE_KERNEL_MIN_POINTS) == 0
    assert native.ADVANCE_KERNEL_MIN_POINTS == threshold  # restored
    out = tmp_path / "fused.md"
    script = os.path.join(EXPERIMENTS, "fused_advance.py")
    args = ["--sizes", "2:16", "--rounds", "1", "--out", str(out)]
    child = subprocess.run(
        [sys.executable, script, *args], env=cli.env(), capture_output=True, text=True
    )
    assert child.returncode == 0, child.stderr
    row = next(line for line in out.read_text().splitlines() if line.startswith("| 2D 16^2"))
    cells = row.split(" | ")
    composed, fused = cells[-1].rstrip(" |").split(" / ")
    assert composed == fused  # the same particles after 40 steps, bit for bit
    assert all(float(t) > 0 for t in cells[2].split(" / ") + cells[4].split(" / "))


def test_a_report_names_its_host():
    from report import host

    described = host()
    assert described.endswith(f", {os.cpu_count()} cores") and len(described) > len(" cores")


def test_the_forward_benchmark_states_the_copy_bandwidth_beside_its_table():
    """benchmark.md says how fast the host copied memory before and after the cases (a small
    array here: the report's default is 1 GiB), so that a slow phase of a shared host can be
    told from a slower step; `--bandwidth-gib 0` says it was not measured."""
    from types import SimpleNamespace

    import benchmark
    from report import bandwidth

    measured = bandwidth(2**22, repeats=2)
    assert 0 < measured["dram_gbs"] == max(measured["numpy_copy_gbs"], measured["xla_copy_gbs"])
    assert measured["cache_copy_gbs"] > 0 and measured["array_gib"] == 2**22 / 2**30
    row = {
        "dim": 2, "grid": "16x16", "transfer_kernels": "native", "particles": 100,
        "ms_per_step": 0.5, "particle_steps_per_s": 2e5, "compile_s": 1.0,
        "cg_iterations": 5.0, "substeps": 1.0, "peak_rss_mb": 300.0,
    }  # fmt: skip
    args = SimpleNamespace(steps=2, warmup=1)
    later = dict(measured, dram_gbs=measured["dram_gbs"] / 2)
    text = benchmark.markdown([row], args, {"before": measured, "after": later})
    assert f"{measured['dram_gbs']:.1f} GB/s before the first case" in text
    assert f"{later['dram_gbs']:.1f} GB/s after the last" in text
    assert "not measured" in benchmark.markdown([row], args, {})
    assert "| 0.50 | 2e+05 | not measured | not measured | 1.0 |" in text  # no rollout timed
    rolled = dict(row, rollout_ms_per_step=0.25, rollout_particle_steps_per_s=4e5)
    assert "| 0.50 | 2e+05 | 0.25 | 4e+05 | 1.0 |" in benchmark.markdown([rolled], args, {})
    with pytest.raises(SystemExit):
        benchmark.main(["--bandwidth-gib", "-1", "--sizes", "2:16"])


def test_the_benchmarks_bandwidth_child_prints_one_json_line(capsys):
    """What `benchmark.py` runs in a child process before and after the cases (so that the
    copy's array never sits in the parent's resident set): one line of JSON."""
    import benchmark

    assert benchmark.main(["--bandwidth-case", "--bandwidth-gib", "0.00390625"]) == 0
    measured = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert measured["dram_gbs"] > 0 and measured["array_gib"] == 0.00390625  # 4 MiB


def test_a_benchmark_row_times_the_step_after_the_kernels_are_ready(monkeypatch):
    """benchmark.run_case builds or loads the compiled kernels before it times the first
    call (a first build takes about a minute and is not the step's compile), and reports a
    row of positive times."""
    import benchmark
    import report

    from jaxflip import native

    calls = []
    available = native.available
    monkeypatch.setattr(native, "available", lambda: calls.append("kernels") or available())
    row = benchmark.run_case(2, 16, steps=2, warmup=1, kernels="native", rollout_rounds=2)
    assert calls  # before anything was timed: run_case calls it ahead of the first step
    assert row["particles"] > 0 and row["ms_per_step"] > 0 and row["compile_s"] > 0
    # The same steps as one rollout call: timed, and its throughput is its time's.
    assert row["rollout_ms_per_step"] > 0 and row["rollout_compile_s"] > 0
    rate = row["particles"] / (row["rollout_ms_per_step"] * 1e-3)
    assert row["rollout_particle_steps_per_s"] == pytest.approx(rate)
    assert "rollout_ms_per_step" not in benchmark.run_case(2, 8, 1, 0, "native", 0)
    assert report.ready_kernels() >= 0


def test_the_3d_validation_boxes_hold_the_2d_problems_a_few_cells_deep():
    a = 0.05715
    assert validate.dam_break_box(a, 16, 2) == ((6 * a, 2.5 * a), (a, 2 * a))
    # 3D: a/2 deep (8 cells at a = 16 cells), the column across the whole depth.
    domain, column = validate.dam_break_box(a, 16, 3)
    assert domain == pytest.approx((6 * a, 2.5 * a, a / 2)) and column[2] == domain[2]
    assert column[:2] == pytest.approx((a, 2 * a))
    # Coarse: never fewer than 4 cells across the depth (dx = 6a / (6 cells) = a / 4).
    domain, _ = validate.dam_break_box(a, 4, 3)
    assert domain[2] == pytest.approx(4 * a / 4)
    assert validate.wave_box_depth(64) == 0.125 and validate.wave_box_depth(16) == 0.25
    assert validate._suffix(2) == "" and validate._suffix(3) == "_3d"


def test_the_validation_settings_are_the_given_sizes_else_quick_or_full_defaults():
    parse = validate.make_parser().parse_args
    full = validate.settings_from(parse([]))
    quick = validate.settings_from(parse(["--quick"]))
    assert full["dims"] == [2, 3] and quick["dims"] == [2, 3]
    # Every 2D size has its 3D counterpart, coarser in the 3D runs, finer in the full run.
    for key in ("dam_break_cells", "tank_resolution", "volume_resolution", "wave_resolutions"):
        assert key + "_3d" in full
        assert np.max(full[key + "_3d"]) <= np.max(full[key])
        assert np.max(quick[key + "_3d"]) <= np.max(full[key + "_3d"])
    given = validate.settings_from(parse(["--quick", "--tank-resolution-3d", "20", "--dims", "3"]))
    assert given["tank_resolution_3d"] == 20 and given["tank_resolution"] == 24
    assert given["dims"] == [3]


def _dam_break_result(dim, mean_abs):
    t_exp, z_exp = validate.load_martin_moyce()
    run = {
        "cells_per_a": 8, "surface": "binary", "grid": "48x20" if dim == 2 else "48x20x4",
        "particles": 1000,
        "mean_abs": mean_abs, "max_abs": 2 * mean_abs, "mean_signed": mean_abs,
        "best_shift_T": 0.2, "shifted_mean_abs": 0.02, "max_divergence": 1e-6,
        "wall_s": 1.0, "z_at_exp": list(z_exp), "pass": mean_abs <= validate.FRONT_MEAN_ERROR,
    }  # fmt: skip
    return {"dim": dim, "a": 0.05715, "runs": [run], "T_exp": list(t_exp), "Z_exp": list(z_exp)}


def _tank_result(dim, speed):
    run = {
        "top_cell_fraction": 0.3, "surface": "ghost", "options": {},
        "rms": speed / 10, "max": speed,
        "max_all": speed, "particles": 1000, "wall_s": 1.0,
        "pass": speed / 10 <= validate.TANK_RMS and speed <= validate.TANK_MAX,
    }  # fmt: skip
    return {"dim": dim, "resolution": 16, "seconds": 1.0, "runs": [run]}


def test_the_validation_report_gives_2d_and_3d_their_own_rows_sections_and_plots():
    from types import SimpleNamespace

    results = {
        "dam_break": _dam_break_result(2, 0.07),
        "dam_break_3d": _dam_break_result(3, 0.12),  # fails: above 10 %
        "tank": _tank_result(2, 1e-3),
        "tank_3d": _tank_result(3, 2e-2),  # fails: above 1e-2
    }
    text = validate.markdown(results, SimpleNamespace(quick=True), 60.0)
    assert "2 of 4 checks pass." in text
    assert "| dam break front vs Martin & Moyce, 3D, a = 8 cells, binary | mean 12.0%" in text
    assert "3D, H = 0.5 m + 0.3 dx, ghost: spurious speed" in text
    for check in ("dam_break", "tank"):
        assert f"(validation_{check}.png)" in text and f"(validation_{check}_3d.png)" in text
    assert text.count("### 3D") == 2 and "| 8 | binary | 48x20x4 | 1,000 |" in text
    # A 2D-only report has no 3D section, and the JSON form drops no verdict.
    only_2d = validate.markdown({"tank": results["tank"]}, SimpleNamespace(quick=False), 1.0)
    assert "### 3D" not in only_2d and "1 of 1 checks pass." in only_2d
    stripped = validate._strip(results)
    assert stripped["tank_3d"]["runs"][0]["pass"] is False
    assert "Z" not in stripped["dam_break_3d"]["runs"][0]


def _wave_run(transfer, surface, zeta):
    return {
        "transfer": transfer, "surface": surface, "grid": "64x64", "omega_error": 0.001,
        "damping_ratio": zeta, "energy_left_4_periods": 1.0, "kinetic_last_over_first": 1.0,
        "fit_rms": 0.001, "wall_s": 1.0, "frequency_pass": True, "energy_pass": True,
        "damping_pass": zeta <= validate.DAMPING_RATIO,  # the rule before round 27
    }  # fmt: skip


def test_the_standing_wave_report_fails_a_growing_wave_and_wants_pic_to_damp_more():
    """A wave that grows (zeta < 0) gains energy from nowhere and fails like one that damps;
    on a surface and grid where both ran, PIC must damp more than FLIP."""
    from types import SimpleNamespace

    assert validate.damping_within(0.004) and validate.damping_within(-0.004)
    assert not validate.damping_within(0.02) and not validate.damping_within(-0.02)
    runs = [
        _wave_run("FLIP", "ghost", -0.02),  # grows: fails, although below the threshold
        _wave_run("PIC", "ghost", 0.0100),  # damps more than FLIP: the ordering passes
        _wave_run("FLIP", "binary", 0.12),
        _wave_run("PIC", "binary", 0.11),  # damps less than FLIP: the ordering fails
        _wave_run("APIC", "ghost", 0.0001),  # no PIC counterpart needed
    ]
    assert validate.pic_against_flip(runs) == [
        ("ghost", "64x64", 0.0100, -0.02),
        ("binary", "64x64", 0.11, 0.12),
    ]
    result = {"dim": 2, "depth": 0.5, "amplitude": 0.02, "omega_linear": 5.3166,
              "period": 1.182, "periods": 5, "runs": runs}  # fmt: skip
    text = validate.markdown({"standing_wave": result}, SimpleNamespace(quick=True), 1.0)
    rows = {line.split(" | ")[0][2:]: line for line in text.splitlines() if line.startswith("| ")}
    assert rows["standing-wave damping ratio [FLIP, ghost, 64x64]"].endswith("**FAIL** |")
    assert rows["standing-wave damping ratio [PIC, ghost, 64x64]"].endswith("**pass** |")
    assert rows["PIC damps more than FLIP [ghost, 64x64]"].endswith("**pass** |")
    assert rows["PIC damps more than FLIP [binary, 64x64]"].endswith("**FAIL** |")
    assert "PIC damps more than FLIP [ghost" in text and "\\|ζ\\| ≤ 0.01" in text


def test_a_3d_dam_break_check_runs_and_draws_its_plot(tmp_path):
    """The 3D dam break at 4 cells per column width (24 x 10 x 4 cells): the front is found
    and runs out along the floor, the report's row and the _3d plot are written."""
    result = validate.check_dam_break([4], str(tmp_path), dim=3)
    assert [run["surface"] for run in result["runs"]] == ["binary", "ghost"]
    for run in result["runs"]:
        assert result["dim"] == 3 and run["grid"] == "24x10x4"
        assert np.isfinite(run["mean_abs"]) and run["Z"][-1] > 2.0 > run["Z"][0]
    assert (tmp_path / "validation_dam_break_3d.png").stat().st_size > 0


def test_the_ghost_surface_comparison_writes_the_wave_and_cost_tables(tmp_path):
    import ghost_surface

    out = tmp_path / "ghost_surface.md"
    argv = ["--resolutions", "16", "--amplitudes", "0.03", "--costs", "2:16", "--out", str(out)]
    assert ghost_surface.main(argv) == 0
    text = out.read_text()
    wave_row = next(line for line in text.splitlines() if line.startswith("| 16^2 |"))
    cost_row = next(line for line in text.splitlines() if line.startswith("| 2D 16^2 |"))
    for row in (wave_row, cost_row):
        numbers = [float(c.strip().rstrip("%")) for c in row.strip("|").split("|")[1:]]
        assert all(np.isfinite(numbers)), row


def test_the_volume_check_reports_occupied_cells_and_bulk_volume(tmp_path):
    from types import SimpleNamespace

    result = validate.check_volume(12, 0.1, str(tmp_path), dim=2)
    for run in result["runs"].values():
        assert run["series"]["bulk"][0] > 0 and np.isfinite(run["bulk_end"])
        assert run["bulk_pass"] == (abs(run["bulk_end"]) <= validate.VOLUME_DRIFT)
    text = validate.markdown({"volume": result}, SimpleNamespace(quick=True), 1.0)
    assert "| bulk volume after 0.1 s sloshing [2D, plain] |" in text
    assert "| volume after 0.1 s sloshing [2D, free_surface=ghost, volume_correction=0.2] |" in text
    assert (tmp_path / "validation_volume.png").stat().st_size > 0


def test_a_report_path_is_checked_before_the_run_and_may_name_a_folder(tmp_path):
    """`--out` may name a folder (the report goes in under its default name); a path that
    cannot be written is refused when the arguments are parsed, not after the run."""
    import argparse

    import report

    parser = argparse.ArgumentParser()
    report.add_out_argument(parser, "compare_phiflow.md")
    assert parser.parse_args(["--out", str(tmp_path)]).out == str(tmp_path / "compare_phiflow.md")
    new_folder = tmp_path / "new" / "table.md"
    assert parser.parse_args(["--out", str(new_folder)]).out == str(new_folder)
    assert new_folder.parent.is_dir()
    assert parser.parse_args([]).out.endswith(os.path.join("results", "compare_phiflow.md"))
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(SystemExit):  # a folder cannot be made under a file
        parser.parse_args(["--out", str(blocker / "table.md")])
    (tmp_path / "compare_phiflow.md").mkdir(exist_ok=True)
    with pytest.raises(SystemExit):  # the report's file would be a folder
        parser.parse_args(["--out", str(tmp_path)])


def test_an_interrupted_validation_run_keeps_the_checks_it_finished(tmp_path, monkeypatch):
    """The report is rewritten after every check: a run stopped during its second check
    leaves the first one's rows, marked partial, in validation.md and validation.json."""

    def tank(resolution, seconds, out_dir, dim=2):
        return _tank_result(dim, 1e-3)

    def volume(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(validate, "check_tank", tank)
    monkeypatch.setattr(validate, "check_volume", volume)
    with pytest.raises(KeyboardInterrupt):
        validate.main(
            ["--quick", "--only", "tank", "volume", "--dims", "2", "--out", str(tmp_path)]
        )
    text = (tmp_path / "validation.md").read_text()
    assert "Partial: 1 of 2 checks' sections so far." in text and "1 of 1 checks pass." in text
    saved = json.loads((tmp_path / "validation.json").read_text())
    assert saved["tank"]["runs"][0]["pass"] is True and "volume" not in saved


def test_the_volume_drift_experiment_writes_its_two_tables(tmp_path):
    import volume_drift

    out = tmp_path / "volume_drift.md"
    argv = ["--dims", "2", "--resolution-2d", "16", "--seconds", "0.1", "--densities-2d", "4"]
    assert volume_drift.main([*argv, "--out", str(out)]) == 0
    rows = [line for line in out.read_text().splitlines() if line.startswith("| ") and "%" in line]
    assert len(rows) == len(volume_drift.TRANSFERS) + len(volume_drift.SCHEMES)
    for row in rows:
        bulk, cells = (float(c.strip().rstrip("%")) for c in row.strip("|").split("|")[3:5])
        assert np.isfinite(bulk) and np.isfinite(cells) and abs(bulk) < 100, row
