"""Triangle meshes: load .obj / .ply, make simple models, turn a mesh into a grid SDF.

The thesis imports its collision objects (a lighthouse, a bridge, a farm house) as .obj files
and converts them to signed distance volumes with Houdini's IsoOffset. Here:

- `load_obj`, `load_ply` (ASCII and binary little-endian), `load_mesh`, `save_obj`;
- generators of our own: `lathe` (a profile turned about the vertical axis), `extrude` (a
  polygon swept along an axis), `box_mesh`, `sphere_mesh`, and the three thesis models
  (`lighthouse_mesh`, `bridge_mesh`, `house_mesh`), shipped as small .obj files in
  `jaxflip/data/` (`python -m jaxflip.data` rewrites them) and read back by the scenes;
- `mesh_sdf`: the signed distance on a regular grid, built once on the host. The sign comes
  from the generalized winding number (Jacobson et al. 2013: the solid angle of every
  triangle, summed; |w| > 1/2 is inside), which is robust to holes and to either face
  orientation; the distance is the exact point-to-triangle distance to the nearest
  triangle. Both are one fused, jitted (points x triangles) block per chunk of points:
  O(nodes * triangles) work, well under a second for the meshes here (hundreds of
  triangles on grids of ~10^5 nodes).

Coordinates are metres, y up. A model is defined once, in its local frame with the base
centre at the origin, both as a mesh and as the matching analytic collider (`*_collider`),
so tests can compare the two.
"""

from __future__ import annotations

import argparse
import math
import os
from importlib import resources
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxflip.colliders import GridSDF, Prism, Revolved, polygon_area


class Mesh(NamedTuple):
    """A triangle mesh.

    Attributes:
      vertices: [V, 3] float64 positions [m].
      faces: [F, 3] int64 vertex indices of each triangle.
    """

    vertices: np.ndarray
    faces: np.ndarray


def _mesh(vertices, faces) -> Mesh:
    vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(
            f"mesh faces index vertices 0..{len(vertices) - 1}, got indices "
            f"{faces.min()}..{faces.max()}"
        )
    if not np.all(np.isfinite(vertices)):
        raise ValueError("mesh vertices must be finite (no NaN or inf)")
    return Mesh(vertices, faces)


# ---------------------------------------------------------------------------------------------
# files


def load_obj(path) -> Mesh:
    """Read the vertices (`v`) and faces (`f`, fan-triangulated polygons, `i/t/n` tokens and
    negative indices allowed) of a Wavefront .obj file; other records are ignored."""
    vertices, faces = [], []
    with open(path) as f:
        for number, line in enumerate(f, 1):
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "v":
                if len(parts) < 4:
                    raise ValueError(f"{path}:{number}: a vertex needs 3 coordinates: {line!r}")
                vertices.append([float(c) for c in parts[1:4]])
            elif parts[0] == "f":
                try:
                    index = [int(tok.split("/")[0]) for tok in parts[1:]]
                except ValueError:
                    raise ValueError(f"{path}:{number}: bad face record {line!r}") from None
                if len(index) < 3:
                    raise ValueError(f"{path}:{number}: a face needs 3 vertices: {line!r}")
                index = [i - 1 if i > 0 else len(vertices) + i for i in index]
                faces.extend([index[0], index[k], index[k + 1]] for k in range(1, len(index) - 1))
    if not faces:
        raise ValueError(f"{path} holds no faces")
    return _mesh(vertices, faces)


def save_obj(path, mesh: Mesh, comment: str = "") -> None:
    """Write a mesh as a Wavefront .obj file (1-based faces, 6 significant digits)."""
    with open(path, "w") as f:
        for line in comment.splitlines():
            f.write(f"# {line}\n")
        for v in mesh.vertices:
            f.write("v {:.6g} {:.6g} {:.6g}\n".format(*v))
        for tri in mesh.faces:
            f.write("f {} {} {}\n".format(*(tri + 1)))


_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


def load_ply(path) -> Mesh:
    """Read vertices (x, y, z) and faces (a vertex index list, fan-triangulated) of a .ply
    file, ASCII or binary little-endian."""
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise ValueError(f"{path} is not a PLY file (no 'ply' magic line)")
        fmt, elements = None, []
        while True:
            line = f.readline()
            if not line:
                raise ValueError(f"{path}: the PLY header has no end_header")
            words = line.decode("ascii", "replace").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property":
                elements[-1][2].append(words[1:])
            elif words[0] == "end_header":
                break
        if fmt not in ("ascii", "binary_little_endian"):
            raise ValueError(
                f"{path}: PLY format must be ascii or binary_little_endian, got {fmt!r}"
            )
        body = f.read()
    vertices, faces = None, []
    if fmt == "ascii":
        tokens = iter(body.split())
    offset = 0
    for name, count, props in elements:
        if fmt == "ascii":
            rows = []
            for _ in range(count):
                row = []
                for prop in props:
                    if prop[0] == "list":
                        n = int(next(tokens))
                        row.append([float(next(tokens)) for _ in range(n)])
                    else:
                        row.append(float(next(tokens)))
                rows.append(row)
        else:
            rows, offset = _read_binary_ply(body, offset, count, props, path)
        names = [p[-1] for p in props]
        if name == "vertex":
            columns = [names.index(axis) for axis in ("x", "y", "z")]
            vertices = np.asarray([[row[c] for c in columns] for row in rows], np.float64)
        elif name == "face":
            if "vertex_indices" in names:
                column = names.index("vertex_indices")
            elif "vertex_index" in names:
                column = names.index("vertex_index")
            else:
                raise ValueError(f"{path}: the face element has no vertex_indices list")
            for row in rows:
                index = [int(i) for i in row[column]]
                faces.extend([index[0], index[k], index[k + 1]] for k in range(1, len(index) - 1))
    if vertices is None or not faces:
        raise ValueError(f"{path} holds no vertices or no faces")
    return _mesh(vertices, faces)


def _read_binary_ply(body: bytes, offset: int, count: int, props, path):
    scalars = [p for p in props if p[0] != "list"]
    if len(scalars) == len(props):  # fixed-size records: one structured read
        dtype = np.dtype([(p[1], "<" + _PLY_TYPES[p[0]]) for p in props])
        data = np.frombuffer(body, dtype, count, offset)
        rows = [list(r) for r in data.tolist()]
        return rows, offset + dtype.itemsize * count
    rows = []
    for _ in range(count):
        row = []
        for prop in props:
            if prop[0] == "list":
                n_type = np.dtype("<" + _PLY_TYPES[prop[1]])
                i_type = np.dtype("<" + _PLY_TYPES[prop[2]])
                n = int(np.frombuffer(body, n_type, 1, offset)[0])
                offset += n_type.itemsize
                row.append(np.frombuffer(body, i_type, n, offset).tolist())
                offset += i_type.itemsize * n
            else:
                t = np.dtype("<" + _PLY_TYPES[prop[0]])
                row.append(float(np.frombuffer(body, t, 1, offset)[0]))
                offset += t.itemsize
        rows.append(row)
    return rows, offset


def load_mesh(path) -> Mesh:
    """Read a .obj or .ply file (by extension)."""
    extension = os.path.splitext(os.fspath(path))[1].lower()
    if extension == ".obj":
        return load_obj(path)
    if extension == ".ply":
        return load_ply(path)
    raise ValueError(f"mesh files must end in .obj or .ply, got {os.fspath(path)!r}")


def transform(mesh: Mesh, scale: float = 1.0, translate=(0.0, 0.0, 0.0)) -> Mesh:
    """The mesh scaled uniformly about the origin, then moved by `translate` [m]."""
    return Mesh(mesh.vertices * float(scale) + np.asarray(translate, np.float64), mesh.faces)


def signed_volume(mesh: Mesh) -> float:
    """Enclosed volume [m^3] (positive for outward-facing triangles)."""
    a, b, c = (mesh.vertices[mesh.faces[:, k]] for k in range(3))
    return float(np.sum(a * np.cross(b, c)) / 6.0)


def _outward(vertices, faces) -> Mesh:
    mesh = _mesh(vertices, faces)
    if signed_volume(mesh) < 0:
        mesh = Mesh(mesh.vertices, mesh.faces[:, ::-1].copy())
    return mesh


# ---------------------------------------------------------------------------------------------
# generators


def triangulate_polygon(polygon) -> np.ndarray:
    """[n - 2, 3] triangles (indices into `polygon`) of a simple 2D polygon, by ear clipping;
    counter-clockwise output."""
    points = np.asarray(polygon, np.float64)
    order = list(range(len(points)))
    if polygon_area(points) < 0:
        order.reverse()
    triangles = []

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    guard = 0
    while len(order) > 3:
        n = len(order)
        for k in range(n):
            i, j, m = order[k - 1], order[k], order[(k + 1) % n]
            a, b, c = points[i], points[j], points[m]
            if cross(a, b, c) <= 1e-14:
                continue  # reflex or degenerate corner
            others = [points[q] for q in order if q not in (i, j, m)]
            if any(
                cross(a, b, p) >= 0 and cross(b, c, p) >= 0 and cross(c, a, p) >= 0 for p in others
            ):
                continue
            triangles.append((i, j, m))
            order.pop(k)
            break
        guard += 1
        if guard > 10 * len(points):
            raise ValueError("triangulate_polygon: the polygon is not simple")
    triangles.append(tuple(order))
    return np.asarray(triangles, np.int64)


def lathe(profile, segments: int = 48, centre=(0.0, 0.0, 0.0)) -> Mesh:
    """A closed surface of revolution about the vertical axis through `centre`.

    Args:
      profile: (r, y) points [m] from bottom to top (r >= 0); an end with r > 0 is capped.
      segments: facets around the axis.
    """
    profile = [(float(r), float(y)) for r, y in profile]
    theta = 2 * np.pi * np.arange(segments) / segments
    vertices, rings = [], []
    for r, y in profile:
        if r == 0:
            rings.append([len(vertices)])
            vertices.append([0.0, y, 0.0])
        else:
            rings.append(list(range(len(vertices), len(vertices) + segments)))
            vertices.extend([r * np.cos(t), y, r * np.sin(t)] for t in theta)
    faces = []
    for lower, upper in zip(rings, rings[1:]):
        for j in range(segments):
            k = (j + 1) % segments
            if len(lower) > 1 and len(upper) > 1:
                faces += [[lower[j], upper[j], upper[k]], [lower[j], upper[k], lower[k]]]
            elif len(lower) > 1:
                faces.append([lower[j], upper[0], lower[k]])
            elif len(upper) > 1:
                faces.append([lower[0], upper[j], upper[k]])
    for ring, y in ((rings[0], profile[0][1]), (rings[-1], profile[-1][1])):
        if len(ring) > 1:  # cap with a fan around a centre vertex
            hub = len(vertices)
            vertices.append([0.0, y, 0.0])
            faces += [[hub, ring[j], ring[(j + 1) % segments]] for j in range(segments)]
    vertices = np.asarray(vertices) + np.asarray(centre, np.float64)
    return _outward(vertices, faces)


def extrude(polygon, axis: int, low: float, high: float) -> Mesh:
    """A closed prism: the simple polygon (in the two axes other than `axis`, in increasing
    order) swept along `axis` from `low` to `high` [m]."""
    polygon = np.asarray(polygon, np.float64)
    if polygon_area(polygon) < 0:
        polygon = polygon[::-1]  # counter-clockwise, so caps and sides agree
    n = len(polygon)
    u, v = (k for k in range(3) if k != axis)
    vertices = np.zeros((2 * n, 3))
    for layer, level in enumerate((low, high)):
        block = vertices[layer * n : (layer + 1) * n]
        block[:, u], block[:, v], block[:, axis] = polygon[:, 0], polygon[:, 1], level
    caps = triangulate_polygon(polygon)
    faces = [tri[::-1] for tri in caps] + [tri + n for tri in caps]
    for i in range(n):
        j = (i + 1) % n
        faces += [[i, j, j + n], [i, j + n, i + n]]
    return _outward(vertices, faces)


def box_mesh(low, high) -> Mesh:
    """The axis-aligned box [low, high] [m] as 12 triangles."""
    (x0, y0, z0), (x1, y1, z1) = low, high
    return extrude([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], 2, z0, z1)


def sphere_mesh(centre, radius: float, segments: int = 48) -> Mesh:
    """A UV sphere: `segments` facets around, `segments // 2` from pole to pole."""
    rings = max(segments // 2, 2)
    angle = np.pi * np.arange(rings + 1) / rings
    profile = [(radius * np.sin(a), -radius * np.cos(a)) for a in angle]
    profile[0], profile[-1] = (0.0, -radius), (0.0, radius)
    return lathe(profile, segments, centre)


# The thesis models, in their local frames (metres, base centre at the origin, y up).

# Every model reaches 0.1 m below its base (y < 0), into the ground: a solid whose bottom face
# lay exactly on the domain floor would let particles slide along the floor underneath it
# (pushed down out of the solid, then clamped back up by the floor, again and again).
FOUNDATION = 0.1

LIGHTHOUSE_PROFILE = (
    (0.12, -FOUNDATION),  # foundation
    (0.12, 0.0),  # tower foot
    (0.10, 0.55),  # tapered tower top
    (0.14, 0.55),  # gallery floor
    (0.14, 0.60),
    (0.08, 0.60),  # lantern
    (0.08, 0.70),
    (0.11, 0.70),  # roof eaves
    (0.0, 0.82),  # roof apex
)
LIGHTHOUSE_RADIUS = 0.12  # of the tower foot

HOUSE_POLYGON = (
    (-0.15, -FOUNDATION),
    (0.15, -FOUNDATION),
    (0.15, 0.30),
    (0.0, 0.48),
    (-0.15, 0.30),
)  # (x, y)
HOUSE_HALF_LENGTH = 0.35  # along z: the house is wider than it is deep

BRIDGE_DECK = (0.30, 0.38)  # deck bottom and top [m]
BRIDGE_PILLARS = ((-0.25, -0.15), (0.15, 0.25))  # z extent of each pillar
BRIDGE_HALF_SPAN = 0.6  # the deck spans z in [-0.6, 0.6]: through the 1 m channel's walls
BRIDGE_HALF_THICKNESS = 0.08  # along x (the flow direction)


def bridge_polygon() -> tuple:
    """The bridge seen along x: a deck on two pillars, as one simple polygon in (y, z)."""
    bottom, top = BRIDGE_DECK
    (a0, a1), (b0, b1) = BRIDGE_PILLARS
    span = BRIDGE_HALF_SPAN
    foot = -FOUNDATION
    zs = [(foot, a0), (foot, a1), (bottom, a1), (bottom, b0), (foot, b0), (foot, b1)]
    zs += [(bottom, b1), (bottom, span), (top, span), (top, -span), (bottom, -span)]
    zs += [(bottom, a0)]
    return tuple(zs)


def lighthouse_mesh(segments: int = 32) -> Mesh:
    return lathe(LIGHTHOUSE_PROFILE, segments)


def house_mesh() -> Mesh:
    return extrude(HOUSE_POLYGON, 2, -HOUSE_HALF_LENGTH, HOUSE_HALF_LENGTH)


def bridge_mesh() -> Mesh:
    return extrude(bridge_polygon(), 0, -BRIDGE_HALF_THICKNESS, BRIDGE_HALF_THICKNESS)


def lighthouse_collider(scale: float, base) -> Revolved:
    """The analytic lighthouse (exact, up to the mesh's facets), scaled and placed with its
    foot centre at `base` ([d], 2D: the slice through its axis)."""
    profile = tuple((r * scale, y * scale) for r, y in LIGHTHOUSE_PROFILE)
    return Revolved(centre=tuple(base), profile=profile)


def house_collider(scale: float, base) -> Prism:
    """The analytic gabled house, scaled and placed ([d]; 2D: its x-y cross-section)."""
    bx, by = base[0], base[1]
    polygon = tuple((bx + scale * x, by + scale * y) for x, y in HOUSE_POLYGON)
    if len(base) == 2:
        return Prism(polygon=polygon)
    half = scale * HOUSE_HALF_LENGTH
    return Prism(polygon=polygon, axis=2, low=base[2] - half, high=base[2] + half)


def bridge_collider(scale: float, base) -> Prism:
    """The analytic 3D bridge (deck on two pillars), scaled and placed at `base` [3]."""
    bx, by, bz = base
    polygon = tuple((by + scale * y, bz + scale * z) for y, z in bridge_polygon())
    half = scale * BRIDGE_HALF_THICKNESS
    return Prism(polygon=polygon, axis=0, low=bx - half, high=bx + half)


MODELS = {"lighthouse": lighthouse_mesh, "bridge": bridge_mesh, "farm_house": house_mesh}


def model_path(name: str):
    """Path of a shipped model (`lighthouse`, `bridge`, `farm_house`) in `jaxflip/data/`."""
    if name not in MODELS:
        raise ValueError(f"model must be one of {tuple(MODELS)}, got {name!r}")
    return resources.files("jaxflip") / "data" / f"{name}.obj"


def load_model(name: str) -> Mesh:
    """Read a shipped model from its .obj file."""
    with resources.as_file(model_path(name)) as path:
        return load_obj(path)


# ---------------------------------------------------------------------------------------------
# distance and sign


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _segment_distance2(p, a, b):
    e = _sub(b, a)
    w = _sub(p, a)
    e2 = _dot(e, e)
    t = jnp.clip(_dot(w, e) / jnp.where(e2 > 0, e2, 1.0), 0.0, 1.0)
    q = (w[0] - t * e[0], w[1] - t * e[1], w[2] - t * e[2])
    return _dot(q, q)


@jax.jit
def _winding_and_distance(triangles, points):
    """Winding number [P] and squared distance [P] of `points` [P, 3] to `triangles`
    [T, 3, 3]: one fused (points x triangles) block, reduced over the triangles."""
    corners = [[triangles[None, :, c, k] for k in range(3)] for c in range(3)]  # [1, T]
    p = [points[:, k, None] for k in range(3)]  # [P, 1]
    a, b, c = (_sub(q, p) for q in corners)  # [P, T] components, relative to p
    la, lb, lc = (jnp.sqrt(_dot(q, q)) for q in (a, b, c))
    numerator = _dot(a, _cross(b, c))
    denominator = la * lb * lc + _dot(a, b) * lc + _dot(b, c) * la + _dot(c, a) * lb
    winding = jnp.sum(jnp.arctan2(numerator, denominator), axis=1) / (2 * jnp.pi)

    a, b, c = corners
    normal = _cross(_sub(b, a), _sub(c, a))
    length = jnp.sqrt(_dot(normal, normal))
    proper = length > 0
    normal = tuple(n / jnp.where(proper, length, 1.0) for n in normal)
    height = _dot(_sub(p, a), normal)  # [P, T]
    foot = tuple(p[k] - height * normal[k] for k in range(3))
    inside = proper
    edges = ((a, b), (b, c), (c, a))
    for q0, q1 in edges:
        inside = inside & (_dot(_cross(_sub(q1, q0), _sub(foot, q0)), normal) >= 0)
    d2 = jnp.where(inside, height**2, jnp.inf)
    for q0, q1 in edges:
        d2 = jnp.minimum(d2, _segment_distance2(p, q0, q1))
    return winding, jnp.min(d2, axis=1)


def _query(mesh: Mesh, points, block: int = 2048):
    """Winding numbers and distances at `points` [P, 3], in fixed-size jitted blocks."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    dtype = jnp.result_type(float)
    triangles = jnp.asarray(mesh.vertices[mesh.faces], dtype)
    winding = np.empty(len(points))
    distance2 = np.empty(len(points))
    for start in range(0, len(points), block):
        chunk = points[start : start + block]
        n = len(chunk)
        if n < block:
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], block - n, axis=0)])
        w, d2 = _winding_and_distance(triangles, jnp.asarray(chunk, dtype))
        winding[start : start + n] = np.asarray(w)[:n]
        distance2[start : start + n] = np.asarray(d2)[:n]
    return winding, np.sqrt(distance2)


def winding_number(mesh: Mesh, points) -> np.ndarray:
    """[P] generalized winding number of the mesh at `points` [P, 3]: ~1 inside a closed
    outward mesh, ~0 outside (sum of signed solid angles / 4 pi, Van Oosterom-Strackee)."""
    return _query(mesh, points)[0]


def unsigned_distance(mesh: Mesh, points) -> np.ndarray:
    """[P] exact Euclidean distance [m] from `points` [P, 3] to the nearest triangle (the
    foot of the perpendicular when it falls inside a triangle, else the nearest edge)."""
    return _query(mesh, points)[1]


def mesh_sdf(mesh: Mesh, spacing: float, padding: int = 3, bounds=None) -> GridSDF:
    """The signed distance of a (closed) triangle mesh sampled on a grid.

    Args:
      mesh: the mesh [m].
      spacing: node spacing [m] (the simulation's dx is a good choice).
      padding: nodes added around the mesh's bounding box on every side.
      bounds: optional (low, high) [3] to cover instead of the padded bounding box.

    Returns: a `GridSDF` (negative inside: |winding number| > 1/2).
    """
    spacing = float(spacing)
    if not spacing > 0 or not math.isfinite(spacing):
        raise ValueError(f"spacing must be > 0, got {spacing!r}")
    if bounds is None:
        low = mesh.vertices.min(axis=0) - padding * spacing
        high = mesh.vertices.max(axis=0) + padding * spacing
    else:
        low, high = (np.asarray(b, np.float64) for b in bounds)
    counts = np.maximum(np.ceil((high - low) / spacing).astype(int) + 1, 2)
    axes = [low[k] + spacing * np.arange(counts[k]) for k in range(3)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    winding, distance = _query(mesh, nodes)
    inside = np.abs(winding) > 0.5
    values = np.where(inside, -distance, distance).reshape(tuple(counts))
    return GridSDF(values, tuple(low), spacing)


# ---------------------------------------------------------------------------------------------


def write_models(folder) -> list[str]:
    """Write the thesis models as .obj files into `folder`; returns the paths."""
    os.makedirs(folder, exist_ok=True)
    paths = []
    for name, make in MODELS.items():
        path = os.path.join(folder, f"{name}.obj")
        mesh = make()
        save_obj(
            path,
            mesh,
            f"jaxflip {name} model, generated by jaxflip.mesh ({len(mesh.faces)} triangles)\n"
            "metres, y up, base centre at the origin",
        )
        paths.append(path)
    return paths


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Write the jaxflip model meshes (.obj)")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "data"))
    args = parser.parse_args(argv)
    for path in write_models(args.out):
        print(path)
    return 0
