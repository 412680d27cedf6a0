"""Frame sequences for Houdini / Blender, read back with independent readers (plyfile for
PLY, trimesh for meshes)."""

import numpy as np
import plyfile
import pytest
import trimesh

from jaxflip import export, io, mesh


@pytest.fixture(scope="module")
def runs(small_runs):
    return small_runs


def test_particles_are_ply_point_clouds_with_velocity_and_colour(tmp_path, runs):
    result = export.export_file(runs[3], tmp_path, frames=[0, 3], surface=False)
    assert [[p.split("/")[-1] for p in ps] for ps in result.paths] == [
        ["water_0001.ply", "foam_0001.ply"],
        ["water_0004.ply", "foam_0004.ply"],
    ]
    frame = next(io.iter_frames(runs[3], [3]))
    water, foam = mesh.split_foam(frame["colour"], frame["alive"])
    assert water.sum() > 0 and foam.sum() > 0
    for name, mask in (("water_0004.ply", water), ("foam_0004.ply", foam)):
        ply = plyfile.PlyData.read(str(tmp_path / name))
        assert not ply.text and ply.byte_order == "<"
        vertex = ply["vertex"]
        names = [p.name for p in vertex.properties]
        assert names == ["x", "y", "z", "vx", "vy", "vz", "red", "green", "blue", "pscale", "id"]
        assert vertex["red"].dtype == np.uint8 and vertex["x"].dtype == np.float32
        assert vertex.count == mask.sum()
        np.testing.assert_array_equal(vertex["id"], np.flatnonzero(mask))
        xyz = np.stack([vertex[a] for a in "xyz"], axis=1)
        np.testing.assert_allclose(xyz, frame["x"][mask], rtol=1e-6)
        velocity = np.stack([vertex["v" + a] for a in "xyz"], axis=1)
        np.testing.assert_allclose(velocity, frame["v"][mask], rtol=1e-6, atol=1e-7)
        rgb = np.stack([vertex[c] for c in ("red", "green", "blue")], axis=1)
        np.testing.assert_array_equal(rgb, np.round(frame["colour"][mask] * 255))
        assert np.all(vertex["pscale"] > 0)


@pytest.mark.parametrize("fmt", ["obj", "ply"])
def test_3d_surfaces_read_back_as_closed_meshes(tmp_path, runs, fmt):
    result = export.export_file(runs[3], tmp_path, fmt=fmt, frames=[0], particles=False)
    (path,) = result.paths[0]
    assert path.endswith(f"water_surface_0001.{fmt}")
    loaded = trimesh.load(path, process=False, force="mesh")
    frame = next(io.iter_frames(runs[3], [0]))
    water, _ = mesh.split_foam(frame["colour"], frame["alive"])
    ours = mesh.surface(frame["x"][water], mesh.Grid.of(io.describe(runs[3]).config))
    assert len(loaded.faces) == len(ours.faces)
    assert loaded.is_watertight
    np.testing.assert_allclose(loaded.volume, mesh.enclosed_volume(ours), rtol=1e-4)
    # The water column (0.4 x 0.48 x 0.4 m below the foam line) is what got meshed.
    assert 0.3 * 0.48 * 0.4 * 0.4 < loaded.volume < 1.3 * 0.48 * 0.4 * 0.4


def test_2d_surfaces_are_polylines(tmp_path, runs):
    export.export_file(runs[2], tmp_path, fmt="ply", frames=[0], particles=False)
    ply = plyfile.PlyData.read(str(tmp_path / "water_surface_0001.ply"))
    assert ply["vertex"].count == ply["edge"].count > 10  # one closed loop
    assert np.all(ply["vertex"]["z"] == 0)
    export.export_file(runs[2], tmp_path, fmt="obj", frames=[0], particles=False)
    lines = (tmp_path / "water_surface_0001.obj").read_text().splitlines()
    polylines = [ln.split()[1:] for ln in lines if ln.startswith("l ")]
    assert len(polylines) == 1 and polylines[0][0] == polylines[0][-1]
    assert sum(ln.startswith("v ") for ln in lines) == len(polylines[0]) - 1


def test_frame_selection_and_names():
    assert export.parse_frames(None, 5) == [0, 1, 2, 3, 4]
    assert export.parse_frames("1:4", 5) == [1, 2, 3]
    assert export.parse_frames("::2", 5) == [0, 2, 4]
    assert export.parse_frames("0,-1", 5) == [0, 4]
    with pytest.raises(ValueError, match="frame 9 is outside"):
        export.parse_frames("9", 5)
    with pytest.raises(ValueError, match="frames must look like"):
        export.parse_frames("a-b", 5)
    assert export.frame_name("foam", 0, "ply", 10) == "foam_0001.ply"
    assert export.frame_name("water", 12344, "ply", 20000) == "water_12345.ply"
