"""The compiled V-cycle and MGPCG solve: XLA's operator and iterates, XLA's derivatives."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflip
from jaxflip import multigrid, native, projection

pytestmark = pytest.mark.skipif(
    not native.available(), reason=f"native kernel unavailable: {native.unavailable_reason()}"
)

# Odd and even sizes (coarse levels padded), and a 2D grid above the kernel's two-thread
# threshold of 16384 cells.
SHAPES = [(13, 18), (9, 12, 10), (136, 130)]


def _system(shape, rng, dtype=jnp.float64, region=None):
    """A pressure system with every feature: a random fluid/air/solid mix, walls, fractional
    faces cut by a collider and ghost-fluid surface factors; fluid only inside the optional
    [*shape] bool `region`."""
    dim = len(shape)
    cells = rng.uniform(size=shape)
    fluid = jnp.asarray((cells < 0.6) & (True if region is None else region))
    solid = cells > 0.93
    faces = []
    for axis, n in enumerate(shape):
        solid_face = np.zeros(tuple(m + (k == axis) for k, m in enumerate(shape)), bool)
        index = [slice(None)] * dim
        for end in (0, n):
            index[axis] = end
            solid_face[tuple(index)] = True
        pad = [(0, 0)] * dim
        pad[axis] = (1, 1)
        padded = np.pad(solid, pad)
        lo = tuple(slice(0, -1) if k == axis else slice(None) for k in range(dim))
        hi = tuple(slice(1, None) if k == axis else slice(None) for k in range(dim))
        faces.append(jnp.asarray(solid_face | padded[lo] | padded[hi]))
    weight = tuple(jnp.asarray(rng.uniform(0.2, 1.0, size=f.shape), dtype) for f in faces)
    ghost = tuple(jnp.asarray(rng.uniform(1.0, 4.0, size=f.shape), dtype) for f in faces)
    air = ~fluid & jnp.asarray(~solid)
    return projection.make_pressure_system(fluid, tuple(faces), weight, air=air, ghost_scale=ghost)


def _residual_vector(system, rng, dtype):
    r = np.where(np.asarray(system.fluid), rng.normal(size=system.fluid.shape), 0.0)
    return jnp.asarray(r, dtype)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_the_native_v_cycle_is_the_xla_v_cycle(shape, dtype, rng):
    system = jax.tree_util.tree_map(
        lambda a: a.astype(dtype) if a.dtype == jnp.float64 else a, _system(shape, rng)
    )
    r = _residual_vector(system, rng, dtype)
    cycles = {
        kernel: jax.jit(lambda r, k=kernel: multigrid.make_preconditioner(system, kernel=k)(r))
        for kernel in ("xla", "native")
    }
    xla, compiled = cycles["xla"](r), cycles["native"](r)
    assert compiled.dtype == dtype and float(jnp.max(jnp.abs(xla))) > 0
    scale = float(jnp.max(jnp.abs(xla)))
    tol = 1e-5 if dtype == jnp.float32 else 1e-12
    np.testing.assert_allclose(compiled, xla, rtol=0, atol=tol * scale)
    # Nothing leaks onto the cells that are not solved for.
    assert not np.any(np.asarray(compiled)[~np.asarray(system.fluid)])


@pytest.mark.parametrize("shape", SHAPES)
def test_the_native_solve_takes_the_xla_iterations(shape, rng):
    system = _system(shape, rng)
    b = _residual_vector(system, rng, jnp.float64)
    config = jaxflip.Config(dim=len(shape), shape=shape, dx=0.1, dt=0.01, cg_tol=1e-10)
    solutions = {}
    for kernel in ("xla", "native"):
        c = config.replace(multigrid_kernel=kernel)
        solutions[kernel] = jax.jit(lambda b, c=c: projection.solve_pressure(b, system, c))(b)
    (p_xla, info_xla), (p_native, info_native) = solutions["xla"], solutions["native"]
    assert int(info_native.iterations) == int(info_xla.iterations) < 30
    assert float(info_native.residual) <= 1e-10
    np.testing.assert_allclose(info_native.residual, info_xla.residual, rtol=1e-3)
    np.testing.assert_allclose(p_native, p_xla, rtol=0, atol=1e-9 * float(jnp.max(jnp.abs(p_xla))))
    # The solution solves the system (the kernel's own residual is not taken on trust).
    ax = projection.apply_pressure_operator(p_native, system)
    assert float(jnp.linalg.norm(ax - b) / jnp.linalg.norm(b)) <= 1e-9


def _regions(shape):
    """Three fluid regions of `shape`: a dam-break corner block plus a thin floor layer and a
    single cell at the far end of a row; the same moved by one cell along the rows, as a
    liquid moves between steps; then a column elsewhere. Most rows hold no fluid, and most
    of the others only part of a row (the kernel works on each row's span)."""
    index = np.indices(shape)
    first = (index[0] < shape[0] // 3) & (index[-1] < shape[-1] // 2)
    first |= index[1] == 0 if len(shape) == 3 else index[0] == shape[0] - 1
    first[(0,) * (len(shape) - 1) + (shape[-1] - 1,)] = True
    moved = np.zeros_like(first)
    moved[..., 1:] = first[..., :-1]
    second = (abs(index[0] - shape[0] // 2) <= 1) & (index[-1] >= shape[-1] - 3)
    return first, moved, second


@pytest.mark.parametrize("shape", SHAPES)
def test_sparse_fluid_and_a_moved_fluid_match_xla(shape, rng):
    """The compiled cycle and solve against XLA's where little of the grid is fluid, and
    again after the fluid moved: the kernel's scratch then holds the last call's values on
    cells that are no longer solved for."""
    config = jaxflip.Config(dim=len(shape), shape=shape, dx=0.1, dt=0.01, cg_tol=1e-10)
    kernels = ("xla", "native")
    cycle = {
        k: jax.jit(lambda system, r, k=k: multigrid.make_preconditioner(system, kernel=k)(r))
        for k in kernels
    }
    configs = {k: config.replace(multigrid_kernel=k) for k in kernels}
    solve = {
        k: jax.jit(lambda system, r, k=k: projection.solve_pressure(r, system, configs[k]))
        for k in kernels
    }
    for region in _regions(shape):
        system = _system(shape, rng, region=region)
        assert 0 < int(jnp.sum(system.fluid)) < 0.4 * np.prod(shape)
        r = _residual_vector(system, rng, jnp.float64)
        xla, compiled = cycle["xla"](system, r), cycle["native"](system, r)
        np.testing.assert_allclose(compiled, xla, rtol=0, atol=1e-12 * float(jnp.max(abs(xla))))
        assert not np.any(np.asarray(compiled)[~np.asarray(system.fluid)])
        solutions = {k: solve[k](system, r) for k in kernels}
        (p_xla, info_xla), (p_native, info_native) = solutions["xla"], solutions["native"]
        assert int(info_native.iterations) == int(info_xla.iterations)
        # (A small island can converge to rounding level, ~1e-18, where only atol means much.)
        np.testing.assert_allclose(info_native.residual, info_xla.residual, rtol=1e-3, atol=1e-15)
        assert float(info_native.residual) <= 1e-10
        scale = float(jnp.max(jnp.abs(p_xla)))
        np.testing.assert_allclose(p_native, p_xla, rtol=0, atol=1e-9 * scale)
        assert not np.any(np.asarray(p_native)[~np.asarray(system.fluid)])


def test_solves_run_at_once_from_two_threads_give_the_result_of_one_solve(rng, run_at_once):
    """The solve's second thread is a task on XLA's pool, taken back at the end of the call
    if it never started. Two solves run at once compete for that pool; each solution is
    still, bit for bit, the one a solve alone gives (the chunks and their order of summation
    do not depend on which thread takes them)."""
    shape = SHAPES[-1]  # above the two-thread threshold
    system = _system(shape, rng)
    b = _residual_vector(system, rng, jnp.float64)
    config = jaxflip.Config(dim=2, shape=shape, dx=0.1, dt=0.01, cg_tol=1e-10)
    solve = jax.jit(lambda b: projection.solve_pressure(b, system, config))
    p_alone, info_alone = jax.block_until_ready(solve(b))
    for p, info in run_at_once(solve, (b,)):
        np.testing.assert_array_equal(p, p_alone)
        assert int(info.iterations) == int(info_alone.iterations)


def test_the_native_solve_stops_at_max_iter_and_on_a_zero_rhs(rng):
    system = _system((13, 18), rng)
    b = _residual_vector(system, rng, jnp.float64)
    config = jaxflip.Config(dim=2, shape=(13, 18), dx=0.1, dt=0.01, cg_tol=1e-14, cg_max_iter=3)
    results = {
        kernel: projection.solve_pressure(b, system, config.replace(multigrid_kernel=kernel))
        for kernel in ("xla", "native")
    }
    assert int(results["native"][1].iterations) == int(results["xla"][1].iterations) == 3
    np.testing.assert_allclose(results["native"][0], results["xla"][0], rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(results["native"][1].residual, results["xla"][1].residual, rtol=1e-8)
    p, info = projection.solve_pressure(jnp.zeros_like(b), system, config)
    assert int(info.iterations) == 0 and float(info.residual) == 0.0
    assert not np.any(np.asarray(p))


def _projection_problem(rng, shape=(12, 14)):
    system = _system(shape, rng)
    config = jaxflip.Config(dim=len(shape), shape=shape, dx=0.1, dt=0.01, cg_tol=1e-14)
    u = tuple(jnp.asarray(rng.normal(size=w.shape)) * (w > 0) for w in system.face_weight)
    return system, config, u


def test_derivatives_through_the_native_solve_are_the_xla_derivatives(rng):
    system, config, u = _projection_problem(rng)
    weights = tuple(jnp.asarray(rng.normal(size=c.shape)) for c in u)

    def loss(scale, kernel):
        scaled = tuple(c * (1.0 + scale * w) for c, w in zip(u, weights))
        b = projection.pressure_rhs(scaled, system, config.dx)
        p, _ = projection.solve_pressure(b, system, config.replace(multigrid_kernel=kernel))
        return jnp.sum(jnp.sin(p) * jnp.arange(p.size).reshape(p.shape))

    grads = {k: jax.jit(jax.grad(loss), static_argnums=1)(0.0, k) for k in ("xla", "native")}
    np.testing.assert_allclose(grads["native"], grads["xla"], rtol=1e-9)
    eps = 1e-5
    value = jax.jit(loss, static_argnums=1)
    fd = (value(eps, "native") - value(-eps, "native")) / (2 * eps)
    np.testing.assert_allclose(grads["native"], fd, rtol=1e-6)
    # Forward mode solves the tangent system with the same kernel.
    _, tangent = jax.jvp(lambda s: loss(s, "native"), (0.0,), (1.0,))
    np.testing.assert_allclose(tangent, grads["native"], rtol=1e-9)


def test_the_native_solve_vmaps(rng):
    system, config, _ = _projection_problem(rng)
    bs = jnp.stack([_residual_vector(system, rng, jnp.float64) for _ in range(3)])
    batched, info = jax.vmap(lambda b: projection.solve_pressure(b, system, config))(bs)
    for k in range(3):
        one, one_info = projection.solve_pressure(bs[k], system, config)
        np.testing.assert_allclose(batched[k], one, rtol=1e-12, atol=1e-15)
        assert int(info.iterations[k]) == int(one_info.iterations)


@pytest.mark.parametrize("dim", [2, 3])
def test_a_dam_break_runs_the_same_with_either_multigrid_kernel(dim, assert_same_dam_break):
    assert_same_dam_break(dim, "multigrid_kernel", ("native", "xla"), cg_tol=1e-12)


def test_an_unavailable_kernel_solves_with_xla_and_one_warning(monkeypatch, rng):
    system, config, _ = _projection_problem(rng)
    b = _residual_vector(system, rng, jnp.float64)
    expected = projection.solve_pressure(b, system, config.replace(multigrid_kernel="xla"))
    monkeypatch.setattr(native, "_registered", lambda: "no compiler for the V-cycle here")
    with pytest.warns(RuntimeWarning, match="no compiler for the V-cycle here"):
        p, info = projection.solve_pressure(b, system, config)
    np.testing.assert_array_equal(p, expected[0])
    assert int(info.iterations) == int(expected[1].iterations)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the second call is silent
        projection.solve_pressure(b, system, config)


def test_rows_longer_than_the_kernel_takes_go_to_the_xla_path():
    # The kernel keeps per-row scratch of native.MAX_ROW cells; a longer last axis must take
    # the XLA default (here a marker), not reach the kernel and fail there.
    n = native.MAX_ROW + 1
    b = jnp.ones((3, n))
    levels = [(jnp.ones((3, n)), jnp.ones((4, n)), jnp.ones((3, n + 1)))]
    z = native.v_cycle(b, levels, 2, multigrid.COARSE_SWEEPS, multigrid.OMEGA, lambda r: -r)
    np.testing.assert_array_equal(z, -b)
    x, iterations, _ = native.mgpcg(
        b,
        levels,
        2,
        multigrid.COARSE_SWEEPS,
        multigrid.OMEGA,
        1e-6,
        10,
        lambda b: (-b, jnp.int32(7), jnp.sum(b)),
    )
    np.testing.assert_array_equal(x, -b)
    assert int(iterations) == 7


def test_multigrid_kernel_is_validated():
    with pytest.raises(ValueError, match="multigrid_kernel"):
        jaxflip.Config(dim=2, shape=(8, 8), dx=0.1, dt=0.01, multigrid_kernel="cuda")
