"""Compiled CPU kernels for the particle transfers, the pressure solve, the particles' move,
the fluid mark, the body-force accelerations and the velocity extrapolation, with XLA's
derivatives.

Four sources (and two shared headers, `two_threads.h` and `walls.h`), built into one
library:

- `hat_kernel.cc`, the hat-kernel transfers and the gradient of the interpolant. XLA:CPU
  turns `grid.scatter` and `grid.gather` into 2^d scatter-add or gather loops that each
  re-read the stencil's index and weight arrays; at 3D 64^3 the dam break's P2G took ~26 ms
  of a ~95 ms step that way. The kernel computes the same sums in one pass over the points,
  on two threads for large inputs (experiments/results/performance.md, section 9). It also
  holds the end of a substep without colliders (`advance.advance`: G2P, the advection
  velocity, the move and walls of `walls.h`, the dismissal) in one pass (section 41).
- `vcycle_kernel.cc`, the multigrid V-cycle of `jaxflip.multigrid` and the whole MGPCG
  iteration of `projection.conjugate_gradient` around it. XLA runs the cycle as dozens of
  small loops per level, each a pass over memory; after the transfers it was more than half
  of the 3D step (performance.md, section 12).
- `particle_kernel.cc`, the end of a substep's advection: x + u dt on the live particles,
  then the wall collisions (`collide.advance_and_collide_walls`), one pass over the
  particles where XLA made four to six (performance.md, section 20); and the fluid mark
  (`surface.mark_fluid`), one pass over the particles where XLA made five to six
  (section 29); and the colour groups' accelerations (`forces.accelerations`) below 64k
  particles, where XLA's split of a few operations per particle between two threads cost
  more than the operations (section 33).
- `extrapolate_kernel.cc`, the velocity extrapolation into the air
  (`extrapolate.extrapolate_component`), all layers of a face component in one call, in
  place and only on the rows near the liquid, where XLA makes four to six passes over the
  whole array per layer (performance.md, section 29).

Two threads: the passes over the particles (P2G, G2P and the RK2 sample, the move) from
8,192 particles, and the solve's passes from 16,384 solved cells, are split between the
calling thread and a task on XLA's intra-op pool (the FFI's `ThreadPool`; `two_threads.h`
and the solve's `Team`). A std::thread per call had cost ~50 us; on the pool the split pays
at 16k-25k particles too (performance.md, section 35). The results do not depend on which
thread runs which half.

How they are used:

- `splat(x, values, config, lattice_shape, offset)` is `grid.scatter(values,
  grid.hat_stencil(x, ...))` and `interpolate(x, field, ...)` is `grid.gather(field, ...)`.
  `splat_faces` and `interpolate_faces` do the same for the d face lattices of the MAC grid
  in one pass over the points, which G2P and the RK2 sample use: the same sums, bit for
  bit, as d one-lattice calls, for a third of the passes over x and of the stencil
  arithmetic. P2G's `splat_face_velocity` is `splat_faces` on the operator's own arrays (v
  and alive, no stacked copy), with the same sums bit for bit. With
  `Config.transfer_kernels == "native"`, float32 or float64 and 1-4 channels they call the
  kernel on the CPU (`lax.platform_dependent`: any other platform lowers the XLA
  expression); otherwise the XLA expression. Their derivatives are the XLA expression's
  to float rounding, computed by kernels too (`linear`): a transfer's tangent is linear in
  the transferred values, which reverse mode transposes from a gather into the splat kernel
  and back, and in the points' dx, through the gradient of the interpolant (its own
  kernel, also what reverse mode uses for a splat). XLA's transposes of its stencil
  expression had taken ~70 % of a 3D rollout's gradient (performance.md, section 37).
- `mgpcg(b, levels, ...)` is the `solve` of the pressure's `lax.custom_linear_solve` with
  `Config.multigrid_kernel == "native"` (`multigrid.native_solve`), and `v_cycle(r,
  levels, ...)` the preconditioner alone. A solve is never differentiated: reverse and
  forward mode solve one more system with the same operator, by the same kernel.
- `advance_particles(x, v, alive, u_old, u_new, ...)` is `advance.advance` without
  colliders, from `ADVANCE_KERNEL_MIN_POINTS` particles: its values are the composition's
  bit for bit, its derivative the composition's.
- `move_particles(x, u, v, alive, ...)` is that move and the walls, and
  `extrapolate_component(values, valid, solid, layers, reference)` the extrapolation, each
  with the derivative of the XLA expression (the caller's `reference`), as for the
  transfers; the extrapolation's values are the expression's bit for bit.
  `mark_fluid(x, alive, solid, config, reference)` gives the expression's cells exactly
  (a mask: no derivative). `accelerations(colour, ..., reference)` gives the expression's
  values to float rounding (its exponential is not XLA's) and its derivative.
- The library is compiled on first use with the system C++ compiler (`$CXX`, else `c++`)
  against jaxlib's XLA FFI headers, into `$JAXFLIP_CACHE_DIR` (default `~/.cache/jaxflip`)
  for this CPU, keyed by a hash of the sources, the flags, the jaxlib version and the CPU's
  features, so it is built once per machine and environment (10-20 s on 2 cores). Where it
  cannot be built the XLA path is used with one `RuntimeWarning` naming the reason;
  `JAXFLIP_NATIVE=0` turns the kernels off without a warning.

The two paths agree to float rounding (sums are taken in a different order): see
tests/test_native.py and tests/test_native_multigrid.py.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import math
import os
import pathlib
import platform
import subprocess
import tempfile
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from jaxflip import grid, rows
from jaxflip.config import Config
from jaxflip.native import linear

# Compiled together into one library: the particle transfers, the multigrid V-cycle, the
# particles' move with the wall collisions and the velocity extrapolation; HEADERS are
# included by them (and hashed too).
SOURCES = tuple(
    pathlib.Path(__file__).with_name(name)
    for name in (
        "hat_kernel.cc",
        "vcycle_kernel.cc",
        "particle_kernel.cc",
        "extrapolate_kernel.cc",
    )
)
HEADERS = tuple(pathlib.Path(__file__).with_name(name) for name in ("two_threads.h", "walls.h"))
# -ffp-contract=off: no multiply-adds the source does not ask for, so the sums are the XLA
# expressions' where the kernels promise that. -fno-trapping-math: the kernels' loops are
# selects around operations that are done unconditionally (a division by a diagonal that
# is 1 off the solved cells, say); under GCC's default -ftrapping-math such a loop is not
# if-converted, so it stays scalar, with a branch and a division per cell. No floating-point
# exceptions are enabled in these processes, and the flag permits no reassociation and no
# contraction, so every result is the same bit for bit (performance.md, section 27).
FLAGS = (
    "-O3",
    "-std=c++17",
    "-shared",
    "-fPIC",
    "-pthread",
    "-ffp-contract=off",
    "-fno-trapping-math",
)
TUNED_FLAGS = ("-march=native",)
TARGETS = {
    np.dtype(np.float32): {
        "splat": "JaxflipHatSplatF32",
        "gather": "JaxflipHatGatherF32",
        "gather_gradient": "JaxflipHatGatherGradientF32",
        "splat_velocity": "JaxflipHatSplatVelocityF32",
        "vcycle": "JaxflipVCycleF32",
        "mgpcg": "JaxflipMGPCGF32",
        "move": "JaxflipMoveParticlesF32",
        "extrapolate": "JaxflipExtrapolateF32",
        "mark_fluid": "JaxflipMarkFluidF32",
        "accelerations": "JaxflipAccelerationsF32",
        "advance": "JaxflipAdvanceParticlesF32",
    },
    np.dtype(np.float64): {
        "splat": "JaxflipHatSplatF64",
        "gather": "JaxflipHatGatherF64",
        "gather_gradient": "JaxflipHatGatherGradientF64",
        "splat_velocity": "JaxflipHatSplatVelocityF64",
        "vcycle": "JaxflipVCycleF64",
        "mgpcg": "JaxflipMGPCGF64",
        "move": "JaxflipMoveParticlesF64",
        "extrapolate": "JaxflipExtrapolateF64",
        "mark_fluid": "JaxflipMarkFluidF64",
        "accelerations": "JaxflipAccelerationsF64",
        "advance": "JaxflipAdvanceParticlesF64",
    },
}
MAX_CHANNELS = 4
MAX_ROW = 4096  # cells along the last axis the V-cycle kernel takes (its per-row scratch)


class NativeBuildError(RuntimeError):
    """The C++ kernels could not be compiled or loaded."""


def cache_dir() -> pathlib.Path:
    """Where built kernels are kept: `$JAXFLIP_CACHE_DIR`, else `~/.cache/jaxflip`."""
    configured = os.environ.get("JAXFLIP_CACHE_DIR")
    return pathlib.Path(configured) if configured else pathlib.Path.home() / ".cache" / "jaxflip"


def _cpu_signature() -> str:
    """What `-march=native` depends on: the CPU's feature flags (Linux), else its name."""
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                if line.startswith(("flags", "Features")):
                    return line
    except OSError:
        pass
    return f"{platform.machine()} {platform.processor()}"


def build(directory: pathlib.Path, compiler: str) -> pathlib.Path:
    """Compile `SOURCES` into one library in `directory` (unless there); returns its path.

    It is built for this CPU (`-march=native`: the gather measured 2-3x faster with the
    vector units and instructions of the machine than for baseline x86-64), falling back
    to portable flags where the compiler refuses that. The file name hashes the source,
    the flags, the jaxlib version and the CPU's feature flags, so a cache shared between
    machines never hands one a library built for another. The library is written to a
    temporary name and renamed into place, so processes that build at the same time never
    load a half-written file.

    Raises:
      NativeBuildError: the compiler is missing or failed (its last output lines included).
    """
    import jaxlib

    attempts = []
    for flags in ((*FLAGS, *TUNED_FLAGS), FLAGS):
        key = hashlib.sha256()
        sources = [source.read_bytes() for source in (*SOURCES, *HEADERS)]
        for part in (*sources, " ".join(flags), jaxlib.__version__, _cpu_signature()):
            key.update(part if isinstance(part, bytes) else part.encode())
        attempts.append((flags, directory / f"kernels-{key.hexdigest()[:16]}.so"))
    for _, target in attempts:
        if target.exists():
            return target
    directory.mkdir(parents=True, exist_ok=True)
    error = None
    for flags, target in attempts:
        try:
            _compile(compiler, flags, target)
            return target
        except NativeBuildError as failure:
            error = failure
    raise error


def _compile(compiler: str, flags, target: pathlib.Path) -> None:
    handle, partial = tempfile.mkstemp(dir=target.parent, suffix=".so.tmp")
    os.close(handle)
    command = [compiler, *flags, f"-I{jax.ffi.include_dir()}", *map(str, SOURCES), "-o", partial]
    try:
        result = subprocess.run(command, capture_output=True, text=True, timeout=600)
    except (OSError, subprocess.TimeoutExpired) as error:
        os.unlink(partial)
        raise NativeBuildError(f"{compiler!r} could not be run: {error}") from None
    if result.returncode != 0:
        os.unlink(partial)
        tail = "\n".join(result.stderr.strip().splitlines()[-5:])
        raise NativeBuildError(f"{' '.join(command)} failed:\n{tail}")
    os.replace(partial, target)


@functools.cache
def _registered() -> str | None:
    """Build, load and register the kernel once per process; None, or why it is unavailable."""
    if os.environ.get("JAXFLIP_NATIVE", "1") == "0":
        return "turned off by JAXFLIP_NATIVE=0"
    try:
        library = ctypes.cdll.LoadLibrary(str(build(cache_dir(), os.environ.get("CXX", "c++"))))
        for name in (name for names in TARGETS.values() for name in names.values()):
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(library, name)), "cpu")
    except (NativeBuildError, OSError, AttributeError) as error:
        return str(error)
    return None


def available() -> bool:
    """Whether the compiled kernel is usable in this process (builds it on first call)."""
    return _registered() is None


def unavailable_reason() -> str | None:
    """Why the compiled kernel is not usable here (None when it is)."""
    return _registered()


@functools.cache
def _warn_unavailable(reason: str) -> None:
    if not reason.startswith("turned off"):
        warnings.warn(
            "jaxflip: the native kernels are unavailable, XLA's scatter, gather and V-cycle "
            "are used instead (Config.transfer_kernels='xla' and multigrid_kernel='xla' "
            f"silence this). Reason: {reason}",
            RuntimeWarning,
            stacklevel=4,
        )


def _kernel_runs(usable: bool) -> bool:
    """Whether a kernel takes a call that it can compute (`usable`): the library must be
    built and registered too; where it is not, warns once and the caller lowers XLA."""
    if not usable:
        return False
    reason = _registered()
    if reason is not None:
        _warn_unavailable(reason)
        return False
    return True


def reference(kind: str, x, data, config: Config, lattice_shape, offset) -> jnp.ndarray:
    """The XLA expression: `grid.scatter` ("splat") or `grid.gather` ("gather") with the hat
    stencil of `x` on the lattice."""
    stencil = grid.hat_stencil(x, config, lattice_shape, offset)
    return grid.scatter(data, stencil) if kind == "splat" else grid.gather(data, stencil)


def splat(x, values, config: Config, lattice_shape, offset) -> jnp.ndarray:
    """Hat-weighted sums of per-point values on the lattice nodes.

    Args:
      x: [N, d] positions [m].
      values: [N, C] (or [N]) per-point quantities (any units).
      lattice_shape: nodes per axis; offset: node 0 relative to `config.origin`, in cells
        (as in `grid.hat_stencil`).

    Returns: [M, C] (or [M]), M = prod(lattice_shape): sum_p w_pk values_p per node k.
    """
    if values.ndim == 1:  # one channel: XLA's expression stays the 1D scatter
        if config.transfer_kernels != "native":
            return reference("splat", x, values, config, lattice_shape, offset)
        return splat(x, values[:, None], config, lattice_shape, offset)[:, 0]
    lattices = ((tuple(lattice_shape), tuple(offset)),)
    return _dispatch("splat", x, values[:, None, :], config, lattices)[0]


def interpolate(x, field, config: Config, lattice_shape, offset) -> jnp.ndarray:
    """A lattice field interpolated at points with the hat kernel.

    Args:
      x: [N, d] positions [m].
      field: [M, C] (or [M]), the lattice array with its nodes flattened row-major.
      lattice_shape, offset: as in `splat`.

    Returns: [N, C] (or [N]): sum_k w_pk field_k per point p.
    """
    if field.ndim == 1:  # one channel: XLA's expression stays the 1D gather
        if config.transfer_kernels != "native":
            return reference("gather", x, field, config, lattice_shape, offset)
        return interpolate(x, field[:, None], config, lattice_shape, offset)[:, 0]
    lattices = ((tuple(lattice_shape), tuple(offset)),)
    return _dispatch("gather", x, (field,), config, lattices)[:, :, 0]


def face_lattices(config: Config) -> tuple[tuple[tuple[int, ...], tuple[float, ...]], ...]:
    """(nodes per axis, offset in cells) of the d face lattices of the MAC grid, by axis."""
    return tuple(
        (grid.face_shape(config.shape, a), grid.face_offset(config.dim, a))
        for a in range(config.dim)
    )


def splat_faces(x, values, config: Config) -> tuple[jnp.ndarray, ...]:
    """`splat` onto each of the d MAC face lattices in one pass over the points.

    Args:
      x: [N, d] positions [m].
      values: [N, d, C] per-point quantities, values[:, a] for the axis-a faces.

    Returns: d arrays [M_a, C], M_a the axis-a face count (`grid.face_shape`): for each a,
    exactly `splat(x, values[:, a], config, *face_lattices(config)[a])`.
    """
    return _dispatch("splat", x, values, config, face_lattices(config))


def interpolate_faces(x, fields, config: Config) -> jnp.ndarray:
    """`interpolate` of the d MAC face fields at the same points in one pass over them.

    Args:
      x: [N, d] positions [m].
      fields: d arrays [M_a, C] (one C; or all [M_a]), the axis-a face field with its faces
        flattened.

    Returns: [N, C, d] (or [N, d]); [:, j, a] is exactly `interpolate(x, fields[a], config,
    *face_lattices(config)[a])[:, j]`, so [:, 0, :] of a velocity field is a velocity [N, d].
    """
    lattices = face_lattices(config)
    if all(f.ndim == 1 for f in fields):  # one channel: XLA's expression stays the 1D gather
        if config.transfer_kernels != "native":
            return _reference_many("gather", x, tuple(fields), config, lattices)
        return interpolate_faces(x, [f[:, None] for f in fields], config)[:, 0, :]
    return _dispatch("gather", x, tuple(fields), config, lattices)


def splat_face_velocity(x, v, alive, config: Config) -> tuple[jnp.ndarray, ...]:
    """P2G's splat: each live particle's velocity component v_a and its weight onto the
    axis-a face lattice, for the d axes in one pass over the points.

    Args:
      x: [N, d] positions [m]; v: [N, d] velocities [m/s]; alive: [N] bool.

    Returns: d arrays [M_a, 2] (`grid.face_shape`): per face, (sum_p w_p v_p,a [m/s],
    sum_p w_p), the sums over the particles that are alive and hold a finite x and v. The
    others add nothing, whatever they hold (a dead particle keeps its last values, and 0 *
    NaN is NaN). Equal to `splat_faces` of those particles' (v_a, 1) bit for bit.
    """
    return _dispatch("splat_velocity", x, (v, alive), config, face_lattices(config))


def flip_fields(u_old, u_new) -> list[jnp.ndarray]:
    """G2P's d face fields [M_a, 2]: (u_new, u_new - u_old) of each face, side by side.

    One gather of both channels reads a corner pair's four values from one cache line; two
    arrays gathered separately measured no faster in the step (performance.md, sections 22
    and 33), however the stacks cost."""
    return [
        jnp.stack([new.reshape(-1), (new - old).reshape(-1)], axis=1)
        for new, old in zip(u_new, u_old, strict=True)
    ]


def contributes(x, v, alive) -> jnp.ndarray:
    """[N] bool: the particles that P2G splats, alive with a finite x and v."""
    # Column-wise ands (`rows`): a reduction over the short minor axis would be a library
    # call that XLA:CPU cannot fuse with the work around it.
    finite = rows.row_all(jnp.isfinite(x)) & rows.row_all(jnp.isfinite(v))
    return alive & finite


def _contributions(x, v, alive, config: Config):
    """What P2G splats: keep [N, 1] (`contributes`), the points [N, d], kept or moved to the
    origin, and the values [N, d, 2], (v_a, 1) kept or (0, 0)."""
    keep = contributes(x, v, alive)[:, None]
    # Wheres, not mass * v: a particle that is not kept adds exact zeros, at a finite place
    # (a NaN position gives NaN weights, and 0 * NaN is NaN).
    momentum = jnp.where(keep, v, 0.0)
    weight = jnp.broadcast_to(keep.astype(x.dtype), v.shape)
    x = jnp.where(keep, x, jnp.asarray(config.origin, x.dtype))
    return keep, x, jnp.stack([momentum, weight], 2)


def _reference_many(kind, x, data, config, lattices):
    """The XLA expression of `_native`, lattice by lattice."""
    if kind == "splat":
        return linear.reference_splat(x, data, config, lattices)
    if kind == "splat_velocity":
        _, x, values = _contributions(x, *data, config)
        return linear.reference_splat(x, values, config, lattices)
    return linear.reference_gather(x, data, config, lattices)


def _dispatch(kind, x, data, config, lattices):
    """`_native` where the kernel takes the call, else the XLA expression.

    data: splat values [N, L, C]; for a gather, the L fields [M_l, C]; for
    "splat_velocity", (v [N, L], alive [N])."""
    if kind == "splat_velocity":
        v, alive = data
        usable = v.dtype == x.dtype and alive.dtype == jnp.bool_ and v.shape[1] == len(lattices)
    else:
        arrays = data if kind == "gather" else (data,)
        channels = {a.shape[-1] for a in arrays}
        usable = (
            len(channels) == 1
            and 1 <= min(channels) <= MAX_CHANNELS
            and {a.dtype for a in arrays} == {x.dtype}
        )
    usable = usable and config.transfer_kernels == "native" and x.dtype in TARGETS
    if not _kernel_runs(usable):
        return _reference_many(kind, x, data, config, lattices)
    return _native(kind, x, data, config, lattices)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 3, 4))
def _native(kind, x, data, config, lattices):
    """The kernel over L lattices ((shape, offset) pairs): a splat of values [N, L, C] to L
    arrays [M_l, C], or a gather of L fields [M_l, C] to [N, C, L]; "splat_velocity" as
    `splat_face_velocity`."""
    attributes = linear.attributes(config, lattices)
    target = TARGETS[np.dtype(x.dtype)][kind]

    def kernel(x, data):
        if kind in ("splat", "splat_velocity"):
            channels = 2 if kind == "splat_velocity" else data.shape[-1]
            results = tuple(
                jax.ShapeDtypeStruct((math.prod(shape), channels), x.dtype) for shape, _ in lattices
            )
            call = jax.ffi.ffi_call(target, results, vmap_method="sequential")
            operands = data if kind == "splat_velocity" else (data,)
            return tuple(call(x, *operands, **attributes))
        result = jax.ShapeDtypeStruct((x.shape[0], data[0].shape[1], len(lattices)), x.dtype)
        call = jax.ffi.ffi_call(target, result, vmap_method="sequential")
        return call(x, *data, **attributes)

    def xla(x, data):
        return _reference_many(kind, x, data, config, lattices)

    # The kernel is registered for the CPU only; elsewhere the XLA expression is lowered.
    return jax.lax.platform_dependent(x, data, cpu=kernel, default=xla)


@_native.defjvp
def _native_jvp(kind, config, lattices, primals, tangents):
    # The value from the kernel. The tangent is linear in the transferred values (the fields
    # of a gather, the values of a splat) and in the points' dx; reverse mode transposes the
    # first into the other kernel (`linear`), and the second into the gradient kernel. XLA's
    # transposes of its own stencil expression had taken ~70 % of the thunk time of a 3D
    # rollout's gradient (experiments/results/performance.md, section 37).
    value = _native(kind, *primals, config, lattices)
    x, data = primals
    dx, d_data = tangents
    kernels = TARGETS[np.dtype(x.dtype)]
    targets = (kernels["gather"], kernels["splat"], kernels["gather_gradient"])
    if kind == "gather":
        tangent = linear.gather(x, d_data, config, lattices, targets)
        slope = linear.gather_gradient(x, data, config, lattices, targets)
        return value, tangent + linear.along_x(slope, dx)
    if kind == "splat":
        by_values = linear.splat(x, d_data, config, lattices, targets)
        by_x = linear.splat_by_x(x, data, dx, config, lattices, targets)
        return value, tuple(a + b for a, b in zip(by_values, by_x, strict=True))
    # "splat_velocity": the splat of (v_a, 1) of the particles that contribute, moved to the
    # origin otherwise (`_contributions`); v's tangent enters the momentum channel only.
    keep, x, values = _contributions(x, *data, config)
    momentum = linear.splat(
        x, jnp.where(keep, d_data[0], 0.0)[:, :, None], config, lattices, targets
    )
    by_x = linear.splat_by_x(x, values, jnp.where(keep, dx, 0.0), config, lattices, targets)
    return value, tuple(
        jnp.concatenate([m, jnp.zeros_like(m)], axis=1) + b
        for m, b in zip(momentum, by_x, strict=True)
    )


def _solver_kernel_takes(r) -> bool:
    """Whether the V-cycle kernel can run on `r`: float32/64, rows of at most `MAX_ROW`
    cells, and the library usable (warns once where it could not be built)."""
    return _kernel_runs(np.dtype(r.dtype) in TARGETS and r.shape[-1] <= MAX_ROW)


def v_cycle(r, levels, sweeps: int, coarse_sweeps: int, omega: float, default):
    """One multigrid V-cycle z = M^-1 r by the compiled kernel (`vcycle_kernel.cc`).

    Args:
      r: [*shape] residual, float32 or float64.
      levels: per level, fine to coarse, the tuple (diagonal, c_0, ..., c_{d-1}): the
        operator's diagonal on the solved cells and 0 elsewhere [*shape_l] (the zero marks
        the cells not solved for) and its d face-coefficient arrays [*shape_l + e_a].
      sweeps, coarse_sweeps: Jacobi sweeps per side of each level, and on the coarsest.
      omega: the Jacobi damping, in (0, 1].
      default: r -> z, the XLA cycle, lowered on platforms other than the CPU, for rows
        longer than `MAX_ROW` cells and where the kernel is unusable (with one warning when
        it could not be built).

    Returns: z [*shape], 0 off the solved cells. Not differentiable (a preconditioner).
    """
    if not _solver_kernel_takes(r):
        return default(r)
    arrays = [a for level in levels for a in level]
    target = TARGETS[np.dtype(r.dtype)]["vcycle"]

    def kernel(r, *arrays):
        call = jax.ffi.ffi_call(
            target, jax.ShapeDtypeStruct(r.shape, r.dtype), vmap_method="sequential"
        )
        return call(
            r,
            *arrays,
            dim=np.int64(r.ndim),
            sweeps=np.int64(sweeps),
            coarse_sweeps=np.int64(coarse_sweeps),
            omega=float(omega),
        )

    return jax.lax.platform_dependent(r, *arrays, cpu=kernel, default=lambda r, *arrays: default(r))


def mgpcg(
    b, levels, sweeps: int, coarse_sweeps: int, omega: float, tol: float, max_iter: int, default
):
    """Conjugate gradients preconditioned by the V-cycle, all in the compiled kernel.

    The iteration of `projection.conjugate_gradient` with the `v_cycle` preconditioner, from
    x = 0, stopping at ||r|| <= tol ||b|| or after `max_iter` iterations; the operator is the
    finest level's (`levels[0]`).

    Args:
      b: [*shape] right-hand side (0 off the solved cells), float32 or float64.
      levels, sweeps, coarse_sweeps, omega: as in `v_cycle`.
      default: b -> (x, iterations, residual), the XLA solve, lowered where `v_cycle` lowers
        its default.

    Returns: x [*shape], iterations [] int32, residual [] (relative, b's dtype). Not
    differentiable: use it as the `solve` of `lax.custom_linear_solve`.
    """
    if not _solver_kernel_takes(b):
        return default(b)
    arrays = [a for level in levels for a in level]
    target = TARGETS[np.dtype(b.dtype)]["mgpcg"]

    def kernel(b, *arrays):
        results = (
            jax.ShapeDtypeStruct(b.shape, b.dtype),
            jax.ShapeDtypeStruct((), jnp.int32),
            jax.ShapeDtypeStruct((), b.dtype),
        )
        call = jax.ffi.ffi_call(target, results, vmap_method="sequential")
        return call(
            b,
            *arrays,
            dim=np.int64(b.ndim),
            sweeps=np.int64(sweeps),
            coarse_sweeps=np.int64(coarse_sweeps),
            omega=float(omega),
            tol=float(tol),
            max_iter=np.int64(max_iter),
        )

    return jax.lax.platform_dependent(b, *arrays, cpu=kernel, default=lambda b, *arrays: default(b))


RESPONSES = {"reflect": 0, "thesis": 1}  # the wall responses; particle_kernel.cc's `Response`


def move_particles(x, u, v, alive, dt, damping, friction, bounds, response: str, reference):
    """The particles' move and wall collision, `reference(x, u, v, alive, dt, damping,
    friction)`, by the compiled kernel (`particle_kernel.cc`) where it takes the call.

    Args:
      x: [N, d] positions [m]; u: [N, d] the velocity to move them with [m/s]; v: [N, d]
        the velocities to respond [m/s]; alive: [N] bool; dt, damping, friction: [] scalars.
      bounds: (low, high), d floats each [m]: the box particles are kept in, as the
        reference computes it in x's dtype.
      response: a wall response mode of `collide.collision_response` ("reflect", "thesis").
      reference: the XLA expression, returning (x, v) [N, d] each; it is lowered where the
        kernel does not run (Config.transfer_kernels == "xla", another platform, mixed
        dtypes, no library) and gives the derivative everywhere.

    Returns: (x, v), the positions and velocities after the move and the walls.
    """
    scalars = [jnp.asarray(s) for s in (dt, damping, friction)]
    usable = (
        x.dtype in TARGETS
        and x.ndim == 2
        and x.shape[1] in (2, 3)
        and response in RESPONSES
        and {a.dtype for a in (x, u, v, *scalars)} == {x.dtype}
        and alive.dtype == jnp.bool_
    )
    if not _kernel_runs(usable):
        return reference(x, u, v, alive, *scalars)
    low, high = (tuple(float(b) for b in bound) for bound in bounds)
    return _native_move(reference, (low, high, RESPONSES[response]), x, u, v, alive, *scalars)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _native_move(reference, attributes, x, u, v, alive, dt, damping, friction):
    low, high, response = attributes
    target = TARGETS[np.dtype(x.dtype)]["move"]

    def kernel(*operands):
        results = (jax.ShapeDtypeStruct(x.shape, x.dtype),) * 2
        call = jax.ffi.ffi_call(target, results, vmap_method="sequential")
        return tuple(
            call(
                *operands,
                low=np.asarray(low, np.float64),
                high=np.asarray(high, np.float64),
                response=np.int64(response),
            )
        )

    operands = (x, u, v, alive, dt, damping, friction)
    return jax.lax.platform_dependent(*operands, cpu=kernel, default=reference)


@_native_move.defjvp
def _native_move_jvp(reference, attributes, primals, tangents):
    # As for the transfers: the value from the kernel, the tangent from the XLA expression.
    value = _native_move(reference, attributes, *primals)
    _, tangent = jax.jvp(reference, primals, tangents)
    return value, tangent


ADVECTIONS = {"rk2": 0, "euler": 1, "particle": 2}  # hat_kernel.cc's `Advection`
# Particles from which the fused pass takes the call: where its pass splits between two
# threads (two_threads.h's 2 kMinPointsPerThread). There it saves two of the three kernels'
# hand-overs to XLA's pool and XLA's own two-thread passes (the substep's end 0.78-0.94x the
# time at 2D 128^2, 3D 32^3 and 64^3); on one thread the composition was as fast or faster
# (1.00-1.07x at 2D 64^2). experiments/results/performance.md, section 41.
ADVANCE_KERNEL_MIN_POINTS = 8192


def advance_particles(x, v, alive, u_old, u_new, scalars, config: Config, reference):
    """The end of a substep without colliders, `reference(x, v, alive, u_old, u_new,
    *scalars)`, by the compiled kernel (hat_kernel.cc's `advance_call`) where it takes the
    call (from `ADVANCE_KERNEL_MIN_POINTS` particles): G2P's gather and FLIP blend, the
    advection velocity, the move with the walls, the dismissal and the largest squared
    displacement, in one pass over the particles.

    Args:
      x, v: [N, d] positions [m] and velocities [m/s]; alive: [N] bool.
      u_old, u_new: the MAC velocity before and after the projection [m/s], d face arrays.
      scalars: (flip_ratio, dt [s], damping, friction), [] each.
      reference: the XLA expression, returning (x [N, d], v [N, d], alive [N] bool, largest
        |x_new - x|^2 [m^2] over the live particles whose move is not NaN); lowered where the
        kernel does not run, and the derivative everywhere.

    Returns: what `reference` returns, bit for bit where XLA:CPU rounds as hat_kernel.cc
    assumes (multiply-adds where it contracts them; tests/test_native_advance.py checks it).
    """
    from jaxflip import collide  # collide builds on this module

    scalars = tuple(jnp.asarray(s) for s in scalars)
    usable = (
        config.transfer_kernels == "native"
        and x.dtype in TARGETS
        and x.ndim == 2
        and x.shape[1] in (2, 3)
        and x.shape[0] >= ADVANCE_KERNEL_MIN_POINTS
        and len(u_new) == len(u_old) == x.shape[1]
        and config.wall_response in RESPONSES
        and config.advection in ADVECTIONS
        and {a.dtype for a in (x, v, *u_old, *u_new, *scalars)} == {x.dtype}
        and alive.dtype == jnp.bool_
    )
    if not _kernel_runs(usable):
        return reference(x, v, alive, u_old, u_new, *scalars)
    dtype = np.dtype(x.dtype)
    low, high = collide.wall_bounds(config, dtype)
    domain_low = np.asarray(config.origin, dtype)
    domain_high = domain_low + np.asarray(config.domain_size, dtype)
    attributes = (
        *(tuple(float(b) for b in box) for box in (low, high, domain_low, domain_high)),
        float(dtype.type(config.kill_speed**2)),
        RESPONSES[config.wall_response],
        ADVECTIONS[config.advection],
    )
    operands = (x, v, alive, tuple(u_old), tuple(u_new), *scalars)
    return _native_advance(reference, attributes, config, *operands)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2))
def _native_advance(reference, attributes, config, x, v, alive, u_old, u_new, *scalars):
    low, high, domain_low, domain_high, kill2, response, advection = attributes
    target = TARGETS[np.dtype(x.dtype)]["advance"]

    def kernel(x, v, alive, u_old, u_new, *scalars):
        results = (
            jax.ShapeDtypeStruct(x.shape, x.dtype),
            jax.ShapeDtypeStruct(x.shape, x.dtype),
            jax.ShapeDtypeStruct(alive.shape, jnp.bool_),
            jax.ShapeDtypeStruct((), x.dtype),
        )
        call = jax.ffi.ffi_call(target, results, vmap_method="sequential")
        return tuple(
            call(
                x,
                v,
                alive,
                *scalars,
                *flip_fields(u_old, u_new),
                **linear.attributes(config, face_lattices(config)),
                low=np.asarray(low, np.float64),
                high=np.asarray(high, np.float64),
                domain_low=np.asarray(domain_low, np.float64),
                domain_high=np.asarray(domain_high, np.float64),
                kill2=kill2,
                response=np.int64(response),
                advection=np.int64(advection),
            )
        )

    operands = (x, v, alive, u_old, u_new, *scalars)
    return jax.lax.platform_dependent(*operands, cpu=kernel, default=reference)


@_native_advance.defjvp
def _native_advance_jvp(reference, attributes, config, primals, tangents):
    # As for the move: the value from the kernel, the tangent from the XLA expression.
    value = _native_advance(reference, attributes, config, *primals)
    _, tangent = jax.jvp(reference, primals, tangents)
    return value, tangent


EXTRAPOLATION_MAX_LAYERS = 253  # extrapolate_kernel.cc's kMaxLayers: a layer is one byte


def extrapolate_component(values, valid, solid, layers: int, reference, with_valid=True):
    """Velocity extrapolation of one face component, `reference(values, valid, solid)`, by
    the compiled kernel (`extrapolate_kernel.cc`) where it takes the call.

    Args:
      values: face array [m/s], 1D to 3D, float32 or float64; valid, solid: bool arrays of
        its shape (the faces with a trusted value; the faces neither read nor filled).
      layers: how many layers to fill (0 to EXTRAPOLATION_MAX_LAYERS for the kernel).
      reference: the XLA expression, returning (values, valid); it is lowered where the
        kernel does not run (another platform, other dtypes or ranks, no library) and gives
        the derivative everywhere.
      with_valid: whether the valid mask after extrapolation is wanted; without it the
        kernel skips writing it and None is returned in its place.

    Returns: (values, valid) after extrapolation, the reference's bit for bit.
    """
    usable = (
        values.dtype in TARGETS
        and 1 <= values.ndim <= 3
        and valid.dtype == jnp.bool_
        and solid.dtype == jnp.bool_
        and valid.shape == values.shape == solid.shape
        and 0 <= int(layers) <= EXTRAPOLATION_MAX_LAYERS
    )
    if _kernel_runs(usable):
        attributes = (int(layers), bool(with_valid))
        result, result_valid = _native_extrapolate(reference, attributes, values, valid, solid)
    else:
        result, result_valid = reference(values, valid, solid)
    return result, (result_valid if with_valid else None)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _native_extrapolate(reference, attributes, values, valid, solid):
    layers, with_valid = attributes
    target = TARGETS[np.dtype(values.dtype)]["extrapolate"]

    def kernel(values, valid, solid):
        results = (
            jax.ShapeDtypeStruct(values.shape, values.dtype),
            # An empty mask tells the kernel not to write one.
            jax.ShapeDtypeStruct(values.shape if with_valid else (0,), jnp.bool_),
        )
        # In place: the kernel fills the output buffer, which XLA shares with the input
        # where nothing else reads the input afterwards (else it copies it first).
        call = jax.ffi.ffi_call(
            target, results, vmap_method="sequential", input_output_aliases={0: 0}
        )
        return tuple(call(values, valid, solid, layers=np.int64(layers)))

    def expression(values, valid, solid):
        result, result_valid = reference(values, valid, solid)
        return result, (result_valid if with_valid else jnp.zeros((0,), jnp.bool_))

    return jax.lax.platform_dependent(values, valid, solid, cpu=kernel, default=expression)


@_native_extrapolate.defjvp
def _native_extrapolate_jvp(reference, attributes, primals, tangents):
    # As for the transfers: the value from the kernel, the tangent from the XLA expression.
    value = _native_extrapolate(reference, attributes, *primals)
    _, (tangent, _) = jax.jvp(reference, primals, tangents)
    mask_tangent = np.zeros(value[1].shape, jax.dtypes.float0)
    return value, (tangent, mask_tangent)


def mark_fluid(x, alive, solid, config: Config, reference) -> jnp.ndarray:
    """The fluid cells, `reference(x, alive, solid)` (`surface.mark_fluid`'s expression), by
    the compiled kernel (`particle_kernel.cc`) where it takes the call.

    Args:
      x: [N, d] positions [m]; alive: [N] bool; solid: [*shape] bool cells.
      reference: the XLA expression; it is lowered where the kernel does not run
        (Config.transfer_kernels == "xla", another platform, other dtypes, no library).

    Returns: [*shape] bool, the reference's exactly. A mask has no derivative: the positions
    enter as constants.
    """
    usable = (
        config.transfer_kernels == "native"
        and x.dtype in TARGETS
        and x.ndim == 2
        and x.shape[1] == config.dim
        and alive.dtype == jnp.bool_
        and solid.dtype == jnp.bool_
        and solid.shape == tuple(config.shape)
    )
    if not _kernel_runs(usable):
        return reference(x, alive, solid)
    x = jax.lax.stop_gradient(x)
    target = TARGETS[np.dtype(x.dtype)]["mark_fluid"]

    def kernel(x, alive, solid):
        call = jax.ffi.ffi_call(
            target, jax.ShapeDtypeStruct(solid.shape, jnp.bool_), vmap_method="sequential"
        )
        origin = np.asarray(config.origin, np.float64)
        return call(x, alive, solid, origin=origin, dx=np.float64(config.dx))

    return jax.lax.platform_dependent(x, alive, solid, cpu=kernel, default=reference)


# Particles below which the force kernel takes the call. XLA:CPU splits the expression's
# fusions between two threads; below ~64k particles that hand-over costs more than the
# arithmetic and the one-thread kernel wins (the step 1-7 % faster at 2D 64^2 and 128^2
# and 3D 32^3), above it XLA's two threads win (at 3D 64^3 the step was 5-11 % slower with
# the kernel, on one thread or two). experiments/results/performance.md, section 33.
FORCE_KERNEL_MAX_POINTS = 65536


def accelerations(colour, group_colour, group_accel, gravity, sharpness, reference):
    """The body-force accelerations, `reference(colour, group_colour, group_accel, gravity,
    sharpness)` (`forces.accelerations`' expression), by the compiled kernel
    (`particle_kernel.cc`) where it takes the call: fewer than `FORCE_KERNEL_MAX_POINTS`
    particles.

    Args:
      colour: [N, K] particle colours; group_colour: [G, K]; group_accel: [G, d] m/s^2;
        gravity: [d] m/s^2; sharpness: [] (the `Params` leaves of the same names).
      reference: the XLA expression, returning [N, d]; it is lowered where the kernel does
        not run (another platform, mixed dtypes, no library) and gives the derivative
        everywhere.

    Returns: [N, d] m/s^2, the reference's to float rounding (the exponentials differ).
    """
    operands = (colour, group_colour, group_accel, gravity, jnp.asarray(sharpness))
    usable = (
        colour.dtype in TARGETS
        and {a.dtype for a in operands} == {colour.dtype}
        and colour.ndim == 2
        and colour.shape[0] < FORCE_KERNEL_MAX_POINTS
        and group_colour.ndim == 2
        and group_colour.shape[0] >= 1
        and group_colour.shape[1] == colour.shape[1]
        and 1 <= colour.shape[1] <= 4
        and group_accel.shape[:1] == group_colour.shape[:1]
        and group_accel.ndim == 2
        and group_accel.shape[1] in (2, 3)
        and gravity.shape == group_accel.shape[1:]
        and operands[-1].shape == ()
    )
    if not _kernel_runs(usable):
        return reference(*operands)
    return _native_accelerations(reference, *operands)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _native_accelerations(reference, colour, group_colour, group_accel, gravity, sharpness):
    target = TARGETS[np.dtype(colour.dtype)]["accelerations"]

    def kernel(*operands):
        result = jax.ShapeDtypeStruct((colour.shape[0], group_accel.shape[1]), colour.dtype)
        return jax.ffi.ffi_call(target, result, vmap_method="sequential")(*operands)

    operands = (colour, group_colour, group_accel, gravity, sharpness)
    return jax.lax.platform_dependent(*operands, cpu=kernel, default=reference)


@_native_accelerations.defjvp
def _native_accelerations_jvp(reference, primals, tangents):
    # As for the transfers: the value from the kernel, the tangent from the XLA expression.
    value = _native_accelerations(reference, *primals)
    _, tangent = jax.jvp(reference, primals, tangents)
    return value, tangent
