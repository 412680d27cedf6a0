"""Static colliders as signed distance fields (SDFs): negative inside the solid, in metres.

A collider is a small frozen dataclass of Python floats and tuples, so it is hashable and can
travel in `Config.colliders` (static, never traced). Its `sdf(x)` maps positions `[..., d]`
to signed distances `[...]` with `jax.numpy`, on the host (grid geometry, seeding) and inside
the jitted step (particle collisions), with one code path for 2D and 3D: y (axis 1) is up,
"horizontal" means the other axes, and a 2D collider is the x-y slice of the 3D one.

Primitives: `HalfSpace` (the thesis' ground plane at a height: `ground`), `Box`, `Sphere`,
`Cylinder` (vertical), `Capsule`, `HeightField` (slope plus bumps: the beach), `Prism` (a
polygon extruded along an axis: gabled house, bridge), `Revolved` (a profile turned about a
vertical axis: lighthouse) and `GridSDF` (a sampled field, e.g. of a triangle mesh, see
`jaxflip.mesh_sdf`). CSG: `Union`, `Intersection`, `Difference` (min / max / max(a, -b); exact
outside a union and inside an intersection, bounds elsewhere, which is what collisions need).

Gradients: every norm and square root is guarded with the double-`where` pattern, so
`jax.grad` of an SDF (the surface normal) and its second derivatives are finite everywhere.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxflip import rows
from jaxflip.config import check_finite_number

UP = 1  # the vertical axis


# ---------------------------------------------------------------------------------------------
# guarded elementary functions


def _safe_sqrt(q):
    ok = q > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, q, 1.0)), 0.0)


def _safe_norm(v):
    return _safe_sqrt(rows.row_norm2(v))


def _combine(a, b):
    """Exact SDF of the intersection of two orthogonal slabs given their distances `a`, `b`
    (the extrusion / capped-cylinder formula)."""
    outside = _safe_sqrt(jnp.maximum(a, 0.0) ** 2 + jnp.maximum(b, 0.0) ** 2)
    return jnp.minimum(jnp.maximum(a, b), 0.0) + outside


def _horizontal(dim: int) -> tuple[int, ...]:
    return tuple(k for k in range(dim) if k != UP)


# ---------------------------------------------------------------------------------------------
# validation helpers


def _point(owner: str, name: str, value, dim: int | None = None) -> tuple[float, ...]:
    label = f"{owner}.{name}"
    try:
        coords = tuple(value)
    except TypeError:
        raise ValueError(f"{label} must be a tuple of 2 or 3 numbers, got {value!r}") from None
    if dim is None and len(coords) not in (2, 3):
        raise ValueError(f"{label} must have 2 or 3 entries (2D or 3D), got {value!r}")
    if dim is not None and len(coords) != dim:
        raise ValueError(f"{label} must have {dim} entries, got {value!r}")
    return tuple(check_finite_number(f"{label}[{k}]", c) for k, c in enumerate(coords))


def _positive(owner: str, name: str, value) -> float:
    return check_finite_number(f"{owner}.{name}", value, low=0.0, low_open=True)


def _polygon(owner: str, name: str, value, min_vertices: int = 3) -> tuple:
    label = f"{owner}.{name}"
    try:
        vertices = tuple(tuple(v) for v in value)
    except TypeError:
        raise ValueError(f"{label} must be a sequence of (u, v) vertices, got {value!r}") from None
    if len(vertices) < min_vertices or any(len(v) != 2 for v in vertices):
        raise ValueError(
            f"{label} must have at least {min_vertices} vertices of 2 numbers, got {value!r}"
        )
    vertices = tuple(
        (
            check_finite_number(f"{label}[{i}][0]", v[0]),
            check_finite_number(f"{label}[{i}][1]", v[1]),
        )
        for i, v in enumerate(vertices)
    )
    for i, (a, b) in enumerate(zip(vertices, vertices[1:] + vertices[:1])):
        if a == b:
            raise ValueError(f"{label} has repeated consecutive vertices at index {i}: {a}")
    return vertices


def polygon_area(vertices) -> float:
    """Signed area of a 2D polygon (positive when counter-clockwise)."""
    v = np.asarray(vertices, np.float64)
    return 0.5 * float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))


def _polygon_sdf(p, vertices) -> jnp.ndarray:
    """Exact signed distance from points `p` [..., 2] to a simple polygon (even-odd sign).

    All edges at once: [..., E] distances to each edge segment, minimised, and the parity of
    the edges a horizontal ray from p crosses."""
    a = np.asarray(vertices, np.float64)  # [E, 2] edge starts
    b = np.roll(a, 1, axis=0)  # edge ends (the previous vertex)
    e = b - a
    inv_e2 = 1.0 / np.sum(e * e, axis=1)
    au, av, eu, ev = (jnp.asarray(c, p.dtype) for c in (a[:, 0], a[:, 1], e[:, 0], e[:, 1]))
    bv = jnp.asarray(b[:, 1], p.dtype)
    wu = p[..., 0, None] - au  # [..., E]
    wv = p[..., 1, None] - av
    t = jnp.clip((wu * eu + wv * ev) * jnp.asarray(inv_e2, p.dtype), 0.0, 1.0)
    qu, qv = wu - eu * t, wv - ev * t
    d2 = jnp.min(qu * qu + qv * qv, axis=-1)
    above_a = p[..., 1, None] >= av
    below_b = p[..., 1, None] < bv
    left = eu * wv > ev * wu
    flips = (above_a & below_b & left) | (~above_a & ~below_b & ~left)
    inside = jnp.sum(flips.astype(jnp.int32), axis=-1) % 2 == 1
    distance = _safe_sqrt(d2)
    return jnp.where(inside, -distance, distance)


# ---------------------------------------------------------------------------------------------
# the colliders


class Collider:
    """Base of every collider; subclasses are frozen dataclasses with a `dim` (2 or 3, a
    field or a property) and `sdf(x)`."""

    def sdf(self, x: jnp.ndarray) -> jnp.ndarray:  # pragma: no cover
        """[..., d] positions [m] -> [...] signed distance [m], negative inside."""
        raise NotImplementedError


def _set(obj, **values):
    for key, value in values.items():
        object.__setattr__(obj, key, value)


@dataclass(frozen=True)
class HalfSpace(Collider):
    """Everything below a plane: sdf = x . n - offset, `n` the unit normal pointing out of
    the solid (into the liquid). `ground(height, dim)` is the thesis' ground plane.

    Attributes:
      normal: [d] outward normal (normalised here; must be non-zero).
      offset: [m] the plane is {x : x . n = offset}.
    """

    normal: tuple
    offset: float = 0.0

    def __post_init__(self):
        normal = _point("HalfSpace", "normal", self.normal)
        length = math.sqrt(sum(c * c for c in normal))
        if length == 0:
            raise ValueError(f"HalfSpace.normal must be non-zero, got {self.normal!r}")
        _set(
            self,
            normal=tuple(c / length for c in normal),
            offset=check_finite_number("HalfSpace.offset", self.offset),
        )

    @property
    def dim(self) -> int:
        return len(self.normal)

    def sdf(self, x):
        n = jnp.asarray(self.normal, x.dtype)
        return rows.row_dot(x, n) - self.offset


def ground(height: float, dim: int) -> HalfSpace:
    """The ground plane y = `height` [m] (solid below), in `dim` dimensions."""
    normal = tuple(1.0 if k == UP else 0.0 for k in range(dim))
    return HalfSpace(normal=normal, offset=check_finite_number("height", height))


@dataclass(frozen=True)
class Box(Collider):
    """An axis-aligned box [low, high] [m] (a rectangle in 2D)."""

    low: tuple
    high: tuple

    def __post_init__(self):
        low = _point("Box", "low", self.low)
        high = _point("Box", "high", self.high, len(low))
        for k, (a, b) in enumerate(zip(low, high)):
            if not b > a:
                raise ValueError(f"Box.high[{k}] must be > Box.low[{k}]={a}, got {b}")
        _set(self, low=low, high=high)

    @property
    def dim(self) -> int:
        return len(self.low)

    def sdf(self, x):
        low = jnp.asarray(self.low, x.dtype)
        high = jnp.asarray(self.high, x.dtype)
        q = jnp.abs(x - 0.5 * (low + high)) - 0.5 * (high - low)
        return _safe_norm(jnp.maximum(q, 0.0)) + jnp.minimum(jnp.max(q, axis=-1), 0.0)


@dataclass(frozen=True)
class Sphere(Collider):
    """A ball (a disc in 2D) of `radius` [m] around `centre`."""

    centre: tuple
    radius: float

    def __post_init__(self):
        _set(
            self,
            centre=_point("Sphere", "centre", self.centre),
            radius=_positive("Sphere", "radius", self.radius),
        )

    @property
    def dim(self) -> int:
        return len(self.centre)

    def sdf(self, x):
        return _safe_norm(x - jnp.asarray(self.centre, x.dtype)) - self.radius


@dataclass(frozen=True)
class Cylinder(Collider):
    """A vertical cylinder: axis along y through `base` (the centre of its bottom disc),
    `radius` and `height` [m]. In 2D it is the rectangle |x - base_x| <= radius."""

    base: tuple
    radius: float
    height: float

    def __post_init__(self):
        _set(
            self,
            base=_point("Cylinder", "base", self.base),
            radius=_positive("Cylinder", "radius", self.radius),
            height=_positive("Cylinder", "height", self.height),
        )

    @property
    def dim(self) -> int:
        return len(self.base)

    def sdf(self, x):
        rel = x - jnp.asarray(self.base, x.dtype)
        radial = _safe_norm(jnp.stack([rel[..., k] for k in _horizontal(self.dim)], axis=-1))
        vertical = jnp.abs(rel[..., UP] - 0.5 * self.height) - 0.5 * self.height
        return _combine(radial - self.radius, vertical)


@dataclass(frozen=True)
class Capsule(Collider):
    """All points within `radius` [m] of the segment from `a` to `b`."""

    a: tuple
    b: tuple
    radius: float

    def __post_init__(self):
        a = _point("Capsule", "a", self.a)
        _set(
            self,
            a=a,
            b=_point("Capsule", "b", self.b, len(a)),
            radius=_positive("Capsule", "radius", self.radius),
        )

    @property
    def dim(self) -> int:
        return len(self.a)

    def sdf(self, x):
        a = jnp.asarray(self.a, x.dtype)
        e = jnp.asarray(self.b, x.dtype) - a
        w = x - a
        e2 = float(sum((q - p) ** 2 for p, q in zip(self.a, self.b)))
        t = jnp.clip(rows.row_dot(w, e) / e2, 0.0, 1.0) if e2 > 0 else 0.0
        return _safe_norm(w - e * jnp.asarray(t)[..., None]) - self.radius


@dataclass(frozen=True)
class HeightField(Collider):
    """Ground below the surface y = g(h), h the horizontal coordinates (x, or x and z):

        g(h) = height + slope . h + A sin(2 pi x / L + bump_phase) [cos(2 pi z / L)]

    with A = `bump_amplitude`, L = `bump_wavelength` (the cosine factor only in 3D). The SDF
    is the first-order distance (y - g) / sqrt(1 + |grad g|^2), exact for a plane.

    Attributes:
      dim: 2 or 3.
      height: [m] ground height at the origin.
      slope: [d - 1] dg/dx (and dg/dz), default flat.
      bump_amplitude: [m] >= 0; bump_wavelength: [m] > 0; bump_phase: [rad].
    """

    dim: int
    height: float
    slope: tuple | None = None
    bump_amplitude: float = 0.0
    bump_wavelength: float = 1.0
    bump_phase: float = 0.0

    def __post_init__(self):
        if self.dim not in (2, 3) or isinstance(self.dim, bool):
            raise ValueError(f"HeightField.dim must be 2 or 3, got {self.dim!r}")
        slope = (0.0,) * (self.dim - 1) if self.slope is None else self.slope
        try:
            slope = tuple(slope)
        except TypeError:
            raise ValueError(f"HeightField.slope must be a tuple, got {self.slope!r}") from None
        if len(slope) != self.dim - 1:
            raise ValueError(
                f"HeightField.slope must have dim - 1 = {self.dim - 1} entries, got {self.slope!r}"
            )
        _set(
            self,
            dim=int(self.dim),
            height=check_finite_number("HeightField.height", self.height),
            slope=tuple(
                check_finite_number(f"HeightField.slope[{k}]", s) for k, s in enumerate(slope)
            ),
            bump_amplitude=check_finite_number(
                "HeightField.bump_amplitude", self.bump_amplitude, low=0.0
            ),
            bump_wavelength=_positive("HeightField", "bump_wavelength", self.bump_wavelength),
            bump_phase=check_finite_number("HeightField.bump_phase", self.bump_phase),
        )

    def surface(self, h):
        """Ground height g [...] and its gradient [..., d - 1] at horizontal positions h."""
        k = 2.0 * math.pi / self.bump_wavelength
        arg_x = k * h[..., 0] + self.bump_phase
        g = self.height + sum(s * h[..., i] for i, s in enumerate(self.slope))
        grad = [jnp.full(h.shape[:-1], s, h.dtype) for s in self.slope]
        amp = self.bump_amplitude
        if self.dim == 2:
            g = g + amp * jnp.sin(arg_x)
            grad[0] = grad[0] + amp * k * jnp.cos(arg_x)
        else:
            cz = jnp.cos(k * h[..., 1])
            g = g + amp * jnp.sin(arg_x) * cz
            grad[0] = grad[0] + amp * k * jnp.cos(arg_x) * cz
            grad[1] = grad[1] - amp * k * jnp.sin(arg_x) * jnp.sin(k * h[..., 1])
        return g, jnp.stack(grad, axis=-1)

    def sdf(self, x):
        h = jnp.stack([x[..., k] for k in _horizontal(self.dim)], axis=-1)
        g, grad = self.surface(h)
        return (x[..., UP] - g) / jnp.sqrt(1.0 + rows.row_norm2(grad))


@dataclass(frozen=True)
class Prism(Collider):
    """A simple polygon extruded along an axis.

    In 2D (`low`, `high` left as None) it is the polygon itself, in x-y. In 3D the polygon
    lies in the plane of the two axes other than `axis` (in increasing order: (y, z) for
    axis 0, (x, z) for axis 1, (x, y) for axis 2) and is extruded over [low, high] along
    `axis`. The gabled house is a pentagon extruded along z; the bridge (deck on two pillars)
    a 12-gon extruded along x.

    Attributes:
      polygon: vertices (u, v) [m], either orientation, no repeated consecutive vertices.
      axis: extrusion axis in 3D (0, 1 or 2).
      low, high: [m] extent along `axis` (3D only).
    """

    polygon: tuple
    axis: int = 2
    low: float | None = None
    high: float | None = None

    def __post_init__(self):
        polygon = _polygon("Prism", "polygon", self.polygon)
        if abs(polygon_area(polygon)) == 0:
            raise ValueError(f"Prism.polygon must enclose a non-zero area, got {self.polygon!r}")
        if self.axis not in (0, 1, 2) or isinstance(self.axis, bool):
            raise ValueError(f"Prism.axis must be 0, 1 or 2, got {self.axis!r}")
        if (self.low is None) != (self.high is None):
            raise ValueError("Prism.low and Prism.high must both be given (3D) or both be None")
        values = dict(polygon=polygon, axis=int(self.axis))
        if self.low is not None:
            low = check_finite_number("Prism.low", self.low)
            high = check_finite_number("Prism.high", self.high)
            if not high > low:
                raise ValueError(f"Prism.high must be > Prism.low={low}, got {high}")
            values.update(low=low, high=high)
        elif self.axis != 2:
            raise ValueError(f"a 2D Prism lies in the x-y plane: axis must be 2, got {self.axis}")
        _set(self, **values)

    @property
    def dim(self) -> int:
        return 2 if self.low is None else 3

    def sdf(self, x):
        if self.dim == 2:
            return _polygon_sdf(x, self.polygon)
        u, v = (k for k in range(3) if k != self.axis)
        planar = _polygon_sdf(jnp.stack([x[..., u], x[..., v]], axis=-1), self.polygon)
        mid, half = 0.5 * (self.low + self.high), 0.5 * (self.high - self.low)
        return _combine(planar, jnp.abs(x[..., self.axis] - mid) - half)


@dataclass(frozen=True)
class Revolved(Collider):
    """A solid of revolution about the vertical axis through `centre`.

    `profile` is a polyline of (r, y) points [m], r >= 0 the distance from the axis and y the
    height above `centre`, from the bottom to the top; it is closed through the axis (a first
    or last point with r > 0 gives a flat cap). The SDF is the exact 2D distance to the
    profile mirrored about the axis, evaluated in the meridian plane; in 2D the solid is that
    mirrored polygon itself (the x-y slice through the axis). The lighthouse: a tapered tower,
    a gallery, a lantern and a conical roof.
    """

    centre: tuple
    profile: tuple

    def __post_init__(self):
        profile = _polygon("Revolved", "profile", self.profile, min_vertices=2)
        for i, (r, _) in enumerate(profile):
            if r < 0:
                raise ValueError(f"Revolved.profile[{i}][0] (a radius) must be >= 0, got {r}")
        if all(r == 0 for r, _ in profile):
            raise ValueError("Revolved.profile must leave the axis (some radius > 0)")
        _set(self, centre=_point("Revolved", "centre", self.centre), profile=profile)

    @property
    def dim(self) -> int:
        return len(self.centre)

    @property
    def meridian_polygon(self) -> tuple:
        """The profile and its mirror image (r -> -r): a closed polygon in (r, y); points on
        the axis appear once."""
        profile = list(self.profile)
        return tuple(profile + [(-r, y) for r, y in reversed(profile) if r > 0])

    def sdf(self, x):
        rel = x - jnp.asarray(self.centre, x.dtype)
        radial = _safe_norm(jnp.stack([rel[..., k] for k in _horizontal(self.dim)], axis=-1))
        return _polygon_sdf(jnp.stack([radial, rel[..., UP]], axis=-1), self.meridian_polygon)


class GridSDF(Collider):
    """A signed distance field sampled on a regular grid, interpolated (bi/tri)linearly.

    Built once on the host (e.g. by `jaxflip.mesh_sdf.mesh_sdf` from a triangle mesh) and held
    as a read-only numpy array, so it can travel in the static `Config`: it hashes by a
    digest of its content and compares by array equality. Outside its box the distance is
    the value at the nearest box point plus the distance to the box (an upper bound that is
    exact for the positive far field that collisions never look at).

    Attributes:
      values: [*n] float64 node values [m] (n >= 2 per axis), negative inside.
      origin: [d] position of node 0 [m]; spacing: node spacing [m].
    """

    __slots__ = ("values", "origin", "spacing", "digest")

    def __init__(self, values, origin, spacing: float):
        values = np.array(values, np.float64)
        if values.ndim not in (2, 3) or min(values.shape) < 2:
            raise ValueError(
                f"GridSDF.values must be a 2D or 3D array with >= 2 nodes per axis, "
                f"got shape {values.shape}"
            )
        if not np.all(np.isfinite(values)):
            raise ValueError("GridSDF.values must be finite (no NaN or inf)")
        values.setflags(write=False)
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "origin", _point("GridSDF", "origin", origin, values.ndim))
        object.__setattr__(self, "spacing", _positive("GridSDF", "spacing", spacing))
        digest = hashlib.sha1(values.tobytes()).hexdigest()[:16]
        object.__setattr__(self, "digest", digest)

    def __setattr__(self, name, value):
        raise dataclasses.FrozenInstanceError(f"cannot assign to field {name!r}")

    def __hash__(self):
        return hash((self.digest, self.values.shape, self.origin, self.spacing))

    def __eq__(self, other):
        return (
            isinstance(other, GridSDF)
            and self.values.shape == other.values.shape
            and self.origin == other.origin
            and self.spacing == other.spacing
            and np.array_equal(self.values, other.values)
        )

    def __repr__(self):
        return (
            f"GridSDF(shape={self.values.shape}, origin={self.origin}, "
            f"spacing={self.spacing:.6g}, digest={self.digest!r})"
        )

    def __reduce__(self):
        return (GridSDF, (self.values, self.origin, self.spacing))

    @property
    def dim(self) -> int:
        return self.values.ndim

    @property
    def upper(self) -> tuple[float, ...]:
        """Position of the last node [m]."""
        return tuple(o + (n - 1) * self.spacing for o, n in zip(self.origin, self.values.shape))

    def sdf(self, x):
        shape = self.values.shape
        origin = jnp.asarray(self.origin, x.dtype)
        upper = jnp.asarray(self.upper, x.dtype)
        inside_box = jnp.clip(x, origin, upper)
        s = (inside_box - origin) / self.spacing
        base = [jnp.clip(jnp.floor(s[..., k]), 0, n - 2) for k, n in enumerate(shape)]
        frac = [s[..., k] - base[k] for k in range(len(shape))]
        index = [b.astype(jnp.int32) for b in base]
        flat = jnp.asarray(self.values, x.dtype).reshape(-1)
        stride = [math.prod(shape[k + 1 :]) for k in range(len(shape))]
        total = 0.0
        for corner in itertools.product((0, 1), repeat=len(shape)):
            node = sum((index[k] + corner[k]) * stride[k] for k in range(len(shape)))
            weight = math.prod(frac[k] if corner[k] else 1.0 - frac[k] for k in range(len(shape)))
            total = total + weight * flat[node]
        return total + _safe_norm(x - inside_box)


def _children(owner: str, children) -> tuple:
    try:
        children = tuple(children)
    except TypeError:
        raise ValueError(f"{owner}.children must be a tuple of colliders") from None
    if not children:
        raise ValueError(f"{owner}.children must hold at least one collider")
    for i, c in enumerate(children):
        if not isinstance(c, Collider):
            raise ValueError(
                f"{owner}.children[{i}] must be a Collider, got {type(c).__name__}: {c!r}"
            )
    dims = {c.dim for c in children}
    if len(dims) != 1:
        raise ValueError(f"{owner}.children mix dimensions {sorted(dims)}; use one dim")
    return children


@dataclass(frozen=True)
class Union(Collider):
    """Solid where any child is: sdf = min over children."""

    children: tuple

    def __post_init__(self):
        _set(self, children=_children("Union", self.children))

    @property
    def dim(self) -> int:
        return self.children[0].dim

    def sdf(self, x):
        out = self.children[0].sdf(x)
        for c in self.children[1:]:
            out = jnp.minimum(out, c.sdf(x))
        return out


@dataclass(frozen=True)
class Intersection(Collider):
    """Solid where every child is: sdf = max over children."""

    children: tuple

    def __post_init__(self):
        _set(self, children=_children("Intersection", self.children))

    @property
    def dim(self) -> int:
        return self.children[0].dim

    def sdf(self, x):
        out = self.children[0].sdf(x)
        for c in self.children[1:]:
            out = jnp.maximum(out, c.sdf(x))
        return out


@dataclass(frozen=True)
class Difference(Collider):
    """Solid in `base` but not in `cut`: sdf = max(base, -cut)."""

    base: Collider
    cut: Collider

    def __post_init__(self):
        _children("Difference", (self.base, self.cut))

    @property
    def dim(self) -> int:
        return self.base.dim

    def sdf(self, x):
        return jnp.maximum(self.base.sdf(x), -self.cut.sdf(x))


def union(*colliders: Collider) -> Collider:
    """The union of the given colliders (the collider itself when there is one)."""
    return colliders[0] if len(colliders) == 1 else Union(colliders)


# ---------------------------------------------------------------------------------------------
# evaluation


def check_colliders(colliders, dim: int, name: str = "colliders") -> tuple:
    """Return `colliders` as a tuple of `Collider`s of dimension `dim`, or raise ValueError."""
    if isinstance(colliders, Collider):
        colliders = (colliders,)
    try:
        colliders = tuple(colliders)
    except TypeError:
        raise ValueError(f"{name} must be a tuple of colliders, got {colliders!r}") from None
    for i, c in enumerate(colliders):
        if not isinstance(c, Collider):
            raise ValueError(
                f"{name}[{i}] must be a jaxflip.colliders.Collider, got {type(c).__name__}"
            )
        if c.dim != dim:
            raise ValueError(f"{name}[{i}] is {c.dim}-dimensional but dim={dim}: {c!r}")
    return colliders


def sdf(colliders: tuple, x: jnp.ndarray) -> jnp.ndarray:
    """[...] signed distance [m] of the union of `colliders` at `x` [..., d]."""
    out = colliders[0].sdf(x)
    for c in colliders[1:]:
        out = jnp.minimum(out, c.sdf(x))
    return out


def sdf_and_gradient(colliders: tuple, x: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Signed distance [N] and its gradient [N, d] (`jax.grad`) at points `x` [N, d]."""

    def one(p):
        return sdf(colliders, p)

    return jax.vmap(jax.value_and_grad(one))(x)


def sdf_and_normal(colliders: tuple, x: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Signed distance [N] and unit outward normal [N, d] (the normalised SDF gradient) at
    points `x` [N, d]. Where the gradient vanishes the normal is 0 (double-`where`)."""
    phi, grad = sdf_and_gradient(colliders, x)
    norm2 = rows.row_norm2(grad)[..., None]
    ok = norm2 > 0
    normal = jnp.where(ok, grad / jnp.sqrt(jnp.where(ok, norm2, 1.0)), 0.0)
    return phi, normal


_CHUNK = 1 << 16


@functools.lru_cache(maxsize=64)
def _jitted_sdf(colliders: tuple, gradient: bool):
    if gradient:
        return jax.jit(lambda p: sdf_and_gradient(colliders, p))
    return jax.jit(lambda p: sdf(colliders, p))


def evaluate(colliders: tuple, points, chunk: int = _CHUNK, gradient: bool = False):
    """Host helper: the union SDF at `points` [..., d] (numpy), in jitted chunks of a
    power-of-two size (compiled once per collider set and size).

    Returns: numpy array of shape `points.shape[:-1]`; with `gradient=True` also the SDF
    gradient, shape `points.shape`.
    """
    points = np.asarray(points)
    dim = points.shape[-1]
    flat = points.reshape(-1, dim)
    dtype = jnp.result_type(float)
    fn = _jitted_sdf(tuple(colliders), gradient)
    out = np.empty(flat.shape[0], np.float64)
    grad = np.empty(flat.shape, np.float64) if gradient else None
    size = min(chunk, 1 << max(10, (max(flat.shape[0], 1) - 1).bit_length()))
    for start in range(0, flat.shape[0], size):
        block = flat[start : start + size]
        n = block.shape[0]
        if n < size:
            block = np.concatenate([block, np.repeat(block[-1:], size - n, axis=0)])
        result = fn(jnp.asarray(block, dtype))
        if gradient:
            out[start : start + n] = np.asarray(result[0], np.float64)[:n]
            grad[start : start + n] = np.asarray(result[1], np.float64)[:n]
        else:
            out[start : start + n] = np.asarray(result, np.float64)[:n]
    if gradient:
        return out.reshape(points.shape[:-1]), grad.reshape(points.shape)
    return out.reshape(points.shape[:-1])
