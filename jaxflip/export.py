"""Frame sequences for Houdini and Blender: PLY point clouds and PLY / OBJ surfaces.

`export_file(h5, out_dir)` writes, for every frame k of a simulation file (numbered from 1,
as Houdini's $F and Blender's frame range start; zero-padded to 4 digits):

    water_0001.ply           live water particles (red < 0.35), binary little-endian PLY
    foam_0001.ply            live foam particles (red >= 0.35), the same layout
    water_surface_0001.obj   the water surface: a closed triangle mesh in 3D (`--format obj`
    (or .ply)                gives OBJ, `ply` gives PLY), closed polylines in 2D

Particle PLY vertex properties (float32 unless noted):

    x y z          position [m] (z = 0 for 2D runs); y is up, as in jaxflip and Houdini
    vx vy vz       velocity [m/s]
    red green blue uchar 0..255, the particle colour
    pscale         float, particle radius [m] (half the seeding spacing)
    id             int32, the particle's slot in the simulation (stable across frames)

x y z and red green blue are the standard PLY names that Houdini's and Blender's PLY readers
turn into positions and colours; the others are extra per-point values, imported under
these names by readers that keep unknown properties. Surface meshes carry x y z and unit
outward normals nx ny nz (PLY) or `vn` (OBJ); faces wind counter-clockwise seen from outside.
2D polylines are PLY `edge` elements or OBJ `l` lines.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np

from jaxflip import io, mesh

FORMATS = ("ply", "obj")


def _as_3d(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, np.float64)
    if a.shape[1] == 3:
        return a
    return np.concatenate([a, np.zeros((len(a), 3 - a.shape[1]))], axis=1)


def _ply_header(comment: str, elements) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0", f"comment {comment}"]
    for name, count, properties in elements:
        lines.append(f"element {name} {count}")
        lines.extend(f"property {p}" for p in properties)
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def write_points_ply(path, x, v, colour, ids, *, pscale: float, comment: str = "jaxflip") -> None:
    """A binary PLY point cloud (properties in the module docstring).

    Args:
      x, v: [N, d] positions [m] and velocities [m/s] (d = 2 gets z = 0); colour: [N, 3]
      in [0, 1]; ids: [N] int particle ids; pscale: particle radius [m].
    """
    x, v = _as_3d(x), _as_3d(v)
    dtype = np.dtype(
        [(n, "<f4") for n in ("x", "y", "z", "vx", "vy", "vz")]
        + [(n, "u1") for n in ("red", "green", "blue")]
        + [("pscale", "<f4"), ("id", "<i4")]
    )
    rows = np.empty(len(x), dtype)
    for k, axis in enumerate("xyz"):
        rows[axis] = x[:, k]
        rows["v" + axis] = v[:, k]
    rgb = np.round(np.clip(np.asarray(colour, np.float64), 0.0, 1.0) * 255).astype(np.uint8)
    for k, name in enumerate(("red", "green", "blue")):
        rows[name] = rgb[:, k]
    rows["pscale"] = pscale
    rows["id"] = np.asarray(ids)
    properties = [f"{'float' if dtype[n].kind == 'f' else 'uchar'} {n}" for n in dtype.names[:-1]]
    properties.append("int id")
    with open(path, "wb") as f:
        f.write(_ply_header(comment, [("vertex", len(rows), properties)]))
        f.write(rows.tobytes())


def _polyline_indices(contours: mesh.Contours) -> tuple[np.ndarray, list[np.ndarray]]:
    """Stacked [V, 2] vertices and each closed polyline as vertex indices (first repeated)."""
    vertices, lines, start = [], [], 0
    for line in contours.polylines:
        closed = len(line) > 2 and np.allclose(line[0], line[-1])
        points = line[:-1] if closed else line
        vertices.append(points)
        index = start + np.arange(len(points))
        lines.append(np.append(index, index[0]) if closed else index)
        start += len(points)
    stacked = np.concatenate(vertices) if vertices else np.zeros((0, 2))
    return stacked, lines


def write_surface_ply(path, surface, *, comment: str = "jaxflip") -> None:
    """A `mesh.Mesh` as a binary PLY triangle mesh with normals, or `mesh.Contours` as PLY
    vertices and edges."""
    with open(path, "wb") as f:
        if isinstance(surface, mesh.Mesh):
            vdtype = np.dtype([(n, "<f4") for n in ("x", "y", "z", "nx", "ny", "nz")])
            verts = np.empty(len(surface.vertices), vdtype)
            for k, axis in enumerate("xyz"):
                verts[axis] = surface.vertices[:, k]
                verts["n" + axis] = surface.normals[:, k]
            fdtype = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
            faces = np.empty(len(surface.faces), fdtype)
            faces["n"] = 3
            faces["i"] = surface.faces
            f.write(
                _ply_header(
                    comment,
                    [
                        ("vertex", len(verts), [f"float {n}" for n in vdtype.names]),
                        ("face", len(faces), ["list uchar int vertex_indices"]),
                    ],
                )
            )
            f.write(verts.tobytes())
            f.write(faces.tobytes())
        else:
            points, lines = _polyline_indices(surface)
            points = _as_3d(points).astype("<f4")
            edges = np.concatenate(
                [np.stack([ln[:-1], ln[1:]], axis=1) for ln in lines if len(ln) > 1]
                or [np.zeros((0, 2), np.int64)]
            ).astype("<i4")
            f.write(
                _ply_header(
                    comment,
                    [
                        ("vertex", len(points), ["float x", "float y", "float z"]),
                        ("edge", len(edges), ["int vertex1", "int vertex2"]),
                    ],
                )
            )
            f.write(points.tobytes())
            f.write(edges.tobytes())


def write_surface_obj(path, surface, *, comment: str = "jaxflip") -> None:
    """A `mesh.Mesh` as a Wavefront OBJ (v, vn, f a//a b//b c//c) or `mesh.Contours` as OBJ
    polylines (v, l)."""
    with open(path, "w") as f:
        f.write(f"# {comment}\n")
        if isinstance(surface, mesh.Mesh):
            np.savetxt(f, surface.vertices, fmt="v %.7g %.7g %.7g")
            np.savetxt(f, surface.normals, fmt="vn %.6g %.6g %.6g")
            one = surface.faces + 1
            np.savetxt(f, np.repeat(one, 2, axis=1), fmt="f %d//%d %d//%d %d//%d")
        else:
            points, lines = _polyline_indices(surface)
            np.savetxt(f, _as_3d(points), fmt="v %.7g %.7g %.7g")
            for line in lines:
                f.write("l " + " ".join(str(i + 1) for i in line) + "\n")


@dataclass(frozen=True)
class ExportResult:
    """What `export_file` wrote: `paths` per frame, and the wall `seconds` it took."""

    paths: list
    seconds: float
    n_frames: int


def frame_name(group: str, frame: int, extension: str, n_frames: int) -> str:
    """`water_0001.ply` for frame index 0 (numbered from 1, at least 4 digits)."""
    digits = max(4, len(str(n_frames)))
    return f"{group}_{frame + 1:0{digits}d}.{extension}"


def parse_frames(spec: str | None, n_frames: int) -> list[int]:
    """Frame indices from "START:STOP[:STEP]" (Python slice, indices from 0), "A,B,C" or None
    (all)."""
    if spec is None or spec == "":
        return list(range(n_frames))
    try:
        if ":" in spec:
            parts = [int(p) if p.strip() else None for p in spec.split(":")]
            if len(parts) > 3:
                raise ValueError
            return list(range(n_frames))[slice(*parts)]
        chosen = [int(p) for p in spec.split(",")]
    except ValueError:
        raise ValueError(f"frames must look like 0:10, 0:100:5 or 3,7,9, got {spec!r}") from None
    for k in chosen:
        if not -n_frames <= k < n_frames:
            raise ValueError(f"frame {k} is outside the file's frames 0..{n_frames - 1}")
    return [k % n_frames for k in chosen]


def export_file(
    h5_path,
    out_dir,
    *,
    fmt: str = "obj",
    frames=None,
    particles: bool = True,
    surface: bool = True,
    refine: int = 2,
    smoothing: int = 0,
    progress=None,
) -> ExportResult:
    """Export frames of a jaxflip `.h5` file as PLY particles and PLY / OBJ surfaces.

    Args:
      out_dir: folder for the files (created if needed; files there are replaced).
      fmt: surface format, "ply" or "obj" (particles are always PLY: OBJ has no velocity).
      frames: frame indices (default all).
      particles, surface: what to write.
      refine, smoothing: surface lattice refinement and Taubin iterations (see `jaxflip.mesh`).
      progress: optional factory `(total, start) -> Progress`.
    """
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    started = time.perf_counter()
    info = io.describe(h5_path)
    frames = list(range(info.n_frames)) if frames is None else list(frames)
    os.makedirs(out_dir, exist_ok=True)
    grid = mesh.Grid.of(info.config)
    ppc = info.settings.get("particles_per_cell") if isinstance(info.settings, dict) else None
    pscale = 0.5 * mesh.particle_spacing(grid.dx, grid.dim, ppc)
    write_surface = write_surface_obj if fmt == "obj" else write_surface_ply
    comment = f"jaxflip {info.jaxflip_version} scene {info.scene}"
    bar = progress(len(frames), 0) if progress else None
    paths = []
    for done, data in enumerate(io.iter_frames(h5_path, frames), start=1):
        k = data["frame"]
        water, foam = mesh.split_foam(data["colour"], data["alive"])
        written = []
        if particles:
            ids = np.arange(len(water))
            for group, mask in (("water", water), ("foam", foam)):
                path = os.path.join(out_dir, frame_name(group, k, "ply", info.n_frames))
                write_points_ply(
                    path,
                    data["x"][mask],
                    data["v"][mask],
                    data["colour"][mask],
                    ids[mask],
                    pscale=pscale,
                    comment=f"{comment} t {float(data['t']):.6f}",
                )
                written.append(path)
        if surface:
            shape = mesh.surface(
                data["x"][water],
                grid,
                refine=refine,
                smoothing=smoothing,
                particles_per_cell=ppc,
            )
            path = os.path.join(out_dir, frame_name("water_surface", k, fmt, info.n_frames))
            write_surface(path, shape, comment=f"{comment} t {float(data['t']):.6f}")
            written.append(path)
        paths.append(written)
        if bar is not None:
            bar.update(done, f"file frame {k}  t={float(data['t']):.3f} s")
    if bar is not None:
        bar.close()
    return ExportResult(paths, time.perf_counter() - started, len(frames))
