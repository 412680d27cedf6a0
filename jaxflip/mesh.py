"""Surfaces from particles (the thesis' Particle Fluid Surface, 4.2.1).

The liquid surface is the zero level of a particle level set on a lattice finer than the
simulation grid (Zhu & Bridson 2005, "Animating sand as a fluid", section 3):

    phi(q) = |q - xbar(q)| - r,   xbar(q) = sum_p k(|q - x_p| / R) x_p / sum_p k(...),
    k(s) = max(0, 1 - s^2)^3,

with r the particle radius and R the kernel radius. Each particle is splatted onto the
lattice nodes within R of it (a fixed, small block of offsets around its node: N * (2m+1)^d
work, never an N x M distance matrix); nodes no particle reaches are outside. The level set
is intersected with the domain box, so liquid resting on a wall gets a closed surface along
that wall. In 3D, marching cubes (scikit-image) gives a triangle mesh with outward normals,
optionally Taubin-smoothed (volume-preserving); in 2D, marching squares gives closed contour
polylines.

Foam is split off by colour, as in the thesis' Delete node: red >= FOAM_RED_THRESHOLD.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from jaxflip.state import FOAM_RED_THRESHOLD


@dataclass(frozen=True)
class Grid:
    """Where the simulation domain is: `origin` [d] m, `shape` [d] cells of size `dx` m."""

    origin: tuple
    shape: tuple
    dx: float

    @property
    def dim(self) -> int:
        return len(self.shape)

    @staticmethod
    def of(config) -> Grid:
        """From a `Config` or the decoded `config` attribute of a file."""
        get = config.get if isinstance(config, dict) else lambda k: getattr(config, k)
        shape = tuple(int(n) for n in get("shape"))
        origin = get("origin") or (0.0,) * len(shape)
        return Grid(tuple(float(o) for o in origin), shape, float(get("dx")))


@dataclass(frozen=True)
class Field:
    """A level set on a lattice: `values[i]` at `origin + i * spacing` (negative inside)."""

    values: np.ndarray
    origin: np.ndarray
    spacing: float


@dataclass(frozen=True)
class Mesh:
    """A closed triangle mesh.

    Attributes:
      vertices: [V, 3] float positions [m]; faces: [F, 3] int vertex indices, counter-clockwise
      seen from outside; normals: [V, 3] unit outward normals.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray


@dataclass(frozen=True)
class Contours:
    """2D surface: closed polylines, each [n, 2] positions [m] with the first point repeated
    at the end."""

    polylines: tuple


def split_foam(colour, alive) -> tuple[np.ndarray, np.ndarray]:
    """([N] water mask, [N] foam mask) of the live particles: foam has red >= 0.35."""
    colour = np.asarray(colour)
    alive = np.asarray(alive, bool)
    foam = colour[:, 0] >= FOAM_RED_THRESHOLD
    return alive & ~foam, alive & foam


def particle_spacing(dx: float, dim: int, particles_per_cell: int | None = None) -> float:
    """Mean particle spacing [m] at `particles_per_cell` (default 2^d) per cell of size dx."""
    ppc = 2**dim if particles_per_cell is None else particles_per_cell
    return dx / ppc ** (1.0 / dim)


def particle_field(
    x,
    grid: Grid,
    *,
    radius: float | None = None,
    kernel_radius: float | None = None,
    refine: int = 2,
    particles_per_cell: int | None = None,
) -> Field:
    """The particle level set phi (see the module docstring) on a lattice `refine` times finer
    than the simulation grid, padded by one node outside the domain.

    Args:
      x: [N, d] positions [m] of the particles that make the surface.
      grid: the simulation domain.
      radius: particle radius r [m]; default 0.6 particle spacings.
      kernel_radius: R [m]; default 2 particle spacings. (With these defaults a seeded ball
        meshes to within about 1 % of its volume.)
      refine: lattice nodes per simulation cell along each axis (>= 1).
      particles_per_cell: seeding density, for the default spacing (default 2^d).

    Returns: a `Field` of shape [refine * n_a + 3 per axis] (one outside node each side).
    """
    x = np.asarray(x, np.float64)
    dim = grid.dim
    spacing = particle_spacing(grid.dx, dim, particles_per_cell)
    r = 0.6 * spacing if radius is None else float(radius)
    big_r = 2.0 * spacing if kernel_radius is None else float(kernel_radius)
    if not (r > 0 and big_r > 0 and refine >= 1):
        raise ValueError(
            f"radius, kernel_radius must be > 0 and refine >= 1, got {r}, {big_r}, {refine}"
        )
    h = grid.dx / int(refine)
    nodes = tuple(n * int(refine) + 3 for n in grid.shape)  # nodes -h .. size + h
    origin = np.asarray(grid.origin) - h
    n_total = math.prod(nodes)
    weight = np.zeros(n_total)
    moment = np.zeros((dim, n_total))
    if len(x):
        s = (x - origin) / h
        base = np.floor(s).astype(np.int64)
        reach = math.ceil(big_r / h)
        strides = np.array([math.prod(nodes[k + 1 :]) for k in range(dim)])
        upper = np.asarray(nodes) - 1
        for offset in itertools.product(range(-reach + 1, reach + 1), repeat=dim):
            node = base + np.asarray(offset)
            d2 = np.sum(((node - s) * h) ** 2, axis=1) / big_r**2
            ok = (d2 < 1.0) & np.all((node >= 0) & (node <= upper), axis=1)
            if not ok.any():
                continue
            w = (1.0 - d2[ok]) ** 3
            flat = node[ok] @ strides
            weight += np.bincount(flat, weights=w, minlength=n_total)
            for k in range(dim):
                moment[k] += np.bincount(flat, weights=w * x[ok, k], minlength=n_total)
    reached = weight > 0
    mean = np.where(reached, moment / np.where(reached, weight, 1.0), 0.0)
    q = np.stack(
        np.meshgrid(*[origin[k] + h * np.arange(nodes[k]) for k in range(dim)], indexing="ij"),
        axis=0,
    ).reshape(dim, -1)
    phi = np.where(reached, np.linalg.norm(q - mean, axis=0) - r, big_r)
    # Intersect with the domain box (negative inside it) so the surface closes on the walls.
    low = np.asarray(grid.origin)[:, None]
    high = low + (np.asarray(grid.shape)[:, None] * grid.dx)
    box = np.max(np.maximum(low - q, q - high), axis=0)
    return Field(np.maximum(phi, box).reshape(nodes), origin, h)


def mesh_field(field: Field) -> Mesh | Contours:
    """The zero level of `field`: a `Mesh` in 3D (marching cubes), `Contours` in 2D."""
    from skimage import measure

    values = field.values
    if values.ndim == 2:
        polylines = []
        for line in measure.find_contours(-values, 0.0):
            polylines.append(field.origin + field.spacing * line)
        return Contours(tuple(polylines))
    if values.min() >= 0.0:
        return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3)))
    verts, faces, _, _ = measure.marching_cubes(-values, 0.0, spacing=(field.spacing,) * 3)
    verts = verts + field.origin
    faces = faces[:, ::-1].astype(np.int64)  # marching cubes of -phi winds inward: flip
    return Mesh(verts, faces, vertex_normals(verts, faces))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """[V, 3] unit normals: area-weighted sums of the faces' normals."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    face_normals = np.cross(b - a, c - a)
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], face_normals)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.where(length > 0, length, 1.0)


def smooth(mesh: Mesh, iterations: int, *, lam: float = 0.5, mu: float = -0.53) -> Mesh:
    """Taubin lambda/mu smoothing (Taubin 1995): `iterations` pairs of Laplacian steps that
    smooth without the shrinkage of plain Laplacian smoothing. Topology is unchanged."""
    if iterations <= 0 or len(mesh.faces) == 0:
        return mesh
    faces = mesh.faces
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    n = len(mesh.vertices)
    degree = np.bincount(edges.ravel(), minlength=n).astype(np.float64)[:, None]
    v = mesh.vertices.copy()

    def laplacian(v):
        total = np.zeros_like(v)
        np.add.at(total, edges[:, 0], v[edges[:, 1]])
        np.add.at(total, edges[:, 1], v[edges[:, 0]])
        return total / np.maximum(degree, 1.0) - v

    for _ in range(int(iterations)):
        v = v + lam * laplacian(v)
        v = v + mu * laplacian(v)
    return Mesh(v, faces, vertex_normals(v, faces))


def surface(x, grid, *, smoothing: int = 0, **field_options) -> Mesh | Contours:
    """The surface of the particles `x` [N, d] in `grid` (a `Grid` or a `Config`): see
    `particle_field` for the options; `smoothing` Taubin iterations in 3D."""
    grid = grid if isinstance(grid, Grid) else Grid.of(grid)
    result = mesh_field(particle_field(x, grid, **field_options))
    if isinstance(result, Mesh):
        result = smooth(result, smoothing)
    return result


def topology(mesh: Mesh) -> dict:
    """Counts that tell whether a mesh is a closed surface: vertices, edges, faces, the Euler
    characteristic V - E + F (2 per sphere-like component), edges on one face only
    ("boundary_edges") and on more than two ("nonmanifold_edges")."""
    faces = mesh.faces
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    used = np.unique(faces)
    return {
        "vertices": int(len(used)),
        "edges": int(len(unique)),
        "faces": int(len(faces)),
        "euler": int(len(used) - len(unique) + len(faces)),
        "boundary_edges": int(np.sum(counts == 1)),
        "nonmanifold_edges": int(np.sum(counts > 2)),
    }


def enclosed_volume(mesh: Mesh) -> float:
    """Signed volume [m^3] of a closed mesh (positive when its faces wind outward)."""
    a, b, c = (mesh.vertices[mesh.faces[:, k]] for k in range(3))
    return float(np.sum(np.einsum("ij,ij->i", a, np.cross(b, c))) / 6.0)
