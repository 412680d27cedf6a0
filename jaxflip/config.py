"""Static solver configuration.

`Config` holds everything that fixes an array shape or a branch of Python control flow:
dimension, grid shape, cell size, time step, solver settings. It is a frozen, hashable
dataclass of Python scalars and tuples, so it can be bound into a jitted step by
`make_step(config)` and is never traced. Continuous knobs that may be differentiated live in
`jaxflip.state.Params` instead.

Every field is validated in `__post_init__`; a bad value raises `ValueError` naming the field,
the value and the allowed range, before anything is traced.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

PRECONDITIONERS = ("jacobi", "none")
ADVECTION_SCHEMES = ("rk2", "euler", "particle")
WALL_RESPONSES = ("reflect", "thesis")
COLLIDER_RESPONSES = ("thesis", "reflect", "slip")
COLLIDER_FACES = ("fractional", "binary")
MIN_CELLS_PER_AXIS = 4


def check_finite_number(name: str, value, *, low=None, high=None, low_open=False) -> float:
    """Return `value` as a float, or raise ValueError naming `name` and the allowed range.

    `low`/`high` bound the range (inclusive unless `low_open`).
    """
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(number):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if low is not None and (number <= low if low_open else number < low):
        bound = f"> {low}" if low_open else f">= {low}"
        raise ValueError(f"{name} must be {bound}, got {value!r}")
    if high is not None and number > high:
        raise ValueError(f"{name} must be <= {high}, got {value!r}")
    return number


def check_int(name: str, value, *, low=None, high=None) -> int:
    """Return `value` as an int, or raise ValueError naming `name` and the allowed range."""
    if isinstance(value, bool) or not isinstance(value, int | float) or int(value) != value:
        raise ValueError(f"{name} must be an integer, got {value!r}")
    number = int(value)
    if low is not None and number < low:
        raise ValueError(f"{name} must be >= {low}, got {value!r}")
    if high is not None and number > high:
        raise ValueError(f"{name} must be <= {high}, got {value!r}")
    return number


def check_choice(name: str, value, choices) -> str:
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")
    return value


def check_dim(value) -> int:
    if value not in (2, 3) or isinstance(value, bool):
        raise ValueError(f"dim must be 2 or 3, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class Config:
    """Static, hashable configuration of one simulation.

    Attributes:
      dim: spatial dimension, 2 or 3.
      shape: cells per axis, `(nx, ny)` or `(nx, ny, nz)`; at least 4 each. Axis 1 (y) is up.
      dx: cell size [m] (cubic cells).
      dt: time advanced by one `step` call [s]. The step splits it into `ceil(CFL / cfl)`
        equal substeps (at most `max_substeps`) when the fastest particle would otherwise cross
        more than `cfl` cells.
      origin: world position of the lower domain corner [m].
      cfl: largest allowed particle displacement per substep, in cells.
      max_substeps: cap on the substeps one `step` may take (fixed loop length under jit).
      cg_tol: relative residual ||r|| / ||b|| at which the pressure CG stops.
      cg_max_iter: iteration cap of the pressure CG.
      preconditioner: "jacobi" (diagonal) or "none".
      extrapolation_layers: face layers into the air filled by velocity extrapolation.
      advection: "rk2" (midpoint rule through the grid velocity), "euler" (forward Euler
        through the grid velocity) or "particle" (the thesis: x += v_p dt with the new
        particle velocity).
      wall_response: velocity response of particles that touch a domain wall:
        "reflect" - the inward normal component is reversed and scaled by
        `Params.collision_damping`, the tangential part scaled by `1 - Params.friction`;
        "thesis" - the thesis' VEX rule `v = -damper * v`, then no inward normal component.
      wall_margin: particles are kept this many cells inside the domain walls.
      kill_speed: particles faster than this [m/s] are dismissed (the thesis' removepoint).
      colliders: static solids inside the domain, a tuple of `jaxflip.colliders.Collider`
        (signed distance fields of this `dim`; hashable, so the config stays static).
      collider_response: velocity response of particles pushed out of a collider:
        "thesis" (default) - `v = -damper * v`, then no inward normal component;
        "reflect" - as for the walls; "slip" - the inward normal component is removed and the
        tangential part scaled by `1 - Params.friction`.
      collider_faces: "fractional" - each face is weighted by its open area fraction in the
        pressure solve (Batty et al. 2007); "binary" - cells whose centre is inside a collider
        are solid (a voxelised collision field).
      collider_margin: particles are pushed this many cells outside the colliders' surface.
    """

    dim: int
    shape: tuple[int, ...]
    dx: float
    dt: float
    origin: tuple[float, ...] | None = None
    cfl: float = 1.0
    max_substeps: int = 8
    cg_tol: float = 1e-6
    cg_max_iter: int = 2000
    preconditioner: str = "jacobi"
    extrapolation_layers: int = 2
    advection: str = "rk2"
    wall_response: str = "reflect"
    wall_margin: float = 1e-3
    kill_speed: float = 100.0
    colliders: tuple = ()
    collider_response: str = "thesis"
    collider_faces: str = "fractional"
    collider_margin: float = 0.01

    def __post_init__(self):
        dim = check_dim(self.dim)
        try:
            shape = tuple(self.shape)
        except TypeError:
            raise ValueError(f"shape must be a tuple of {dim} ints, got {self.shape!r}") from None
        if len(shape) != dim:
            raise ValueError(f"shape must have dim={dim} entries, got {self.shape!r}")
        shape = tuple(
            check_int(f"shape[{axis}]", n, low=MIN_CELLS_PER_AXIS) for axis, n in enumerate(shape)
        )
        origin = (0.0,) * dim if self.origin is None else tuple(self.origin)
        if len(origin) != dim:
            raise ValueError(f"origin must have dim={dim} entries, got {self.origin!r}")
        origin = tuple(check_finite_number(f"origin[{a}]", o) for a, o in enumerate(origin))
        set_field = object.__setattr__  # frozen dataclass: normalise fields once, here
        set_field(self, "dim", dim)
        set_field(self, "shape", shape)
        set_field(self, "origin", origin)
        set_field(self, "dx", check_finite_number("dx", self.dx, low=0.0, low_open=True))
        set_field(self, "dt", check_finite_number("dt", self.dt, low=0.0, low_open=True))
        set_field(self, "cfl", check_finite_number("cfl", self.cfl, low=0.0, low_open=True))
        set_field(self, "max_substeps", check_int("max_substeps", self.max_substeps, low=1))
        set_field(
            self, "cg_tol", check_finite_number("cg_tol", self.cg_tol, low=0.0, low_open=True)
        )
        set_field(self, "cg_max_iter", check_int("cg_max_iter", self.cg_max_iter, low=1))
        check_choice("preconditioner", self.preconditioner, PRECONDITIONERS)
        set_field(
            self,
            "extrapolation_layers",
            check_int("extrapolation_layers", self.extrapolation_layers, low=0),
        )
        check_choice("advection", self.advection, ADVECTION_SCHEMES)
        check_choice("wall_response", self.wall_response, WALL_RESPONSES)
        set_field(
            self,
            "wall_margin",
            check_finite_number("wall_margin", self.wall_margin, low=0.0, high=0.5),
        )
        set_field(
            self,
            "kill_speed",
            check_finite_number("kill_speed", self.kill_speed, low=0.0, low_open=True),
        )
        from jaxflip.colliders import check_colliders  # colliders imports this module

        set_field(self, "colliders", check_colliders(self.colliders, dim))
        check_choice("collider_response", self.collider_response, COLLIDER_RESPONSES)
        check_choice("collider_faces", self.collider_faces, COLLIDER_FACES)
        set_field(
            self,
            "collider_margin",
            check_finite_number("collider_margin", self.collider_margin, low=0.0, high=0.5),
        )

    @property
    def domain_size(self) -> tuple[float, ...]:
        """Extent of the domain per axis [m]."""
        return tuple(n * self.dx for n in self.shape)

    @property
    def n_cells(self) -> int:
        return math.prod(self.shape)

    def replace(self, **changes) -> Config:
        """A copy with `changes` applied (validated again)."""
        return dataclasses.replace(self, **changes)
