"""Triangle meshes: files, generated models, winding numbers, and the grid SDF."""

import numpy as np
import pytest

from jaxflip import colliders as C
from jaxflip import mesh_sdf


def _compare(grid_sdf, exact, rng, n=4000):
    x = rng.uniform(grid_sdf.origin, grid_sdf.upper, size=(n, 3))
    return np.abs(C.evaluate((grid_sdf,), x) - C.evaluate((exact,), x))


def test_mesh_sdf_of_a_cube_matches_the_analytic_sdf_within_dx(rng):
    dx = 0.05
    cube = mesh_sdf.box_mesh((0.2, 0.3, 0.25), (0.7, 0.6, 0.8))
    field = mesh_sdf.mesh_sdf(cube, dx)
    error = _compare(field, C.Box((0.2, 0.3, 0.25), (0.7, 0.6, 0.8)), rng)
    assert error.max() < dx
    assert error.mean() < 0.1 * dx
    # The nodes themselves carry the exact distance (the cube has no facet error).
    nodes = np.stack(
        np.meshgrid(
            *[o + dx * np.arange(n) for o, n in zip(field.origin, field.values.shape)],
            indexing="ij",
        ),
        axis=-1,
    )
    exact = C.evaluate((C.Box((0.2, 0.3, 0.25), (0.7, 0.6, 0.8)),), nodes)
    np.testing.assert_allclose(field.values, exact, atol=1e-6)


def test_mesh_sdf_of_a_sphere_matches_the_analytic_sdf_within_dx(rng):
    dx = 0.05
    ball = mesh_sdf.sphere_mesh((0.5, 0.5, 0.5), 0.3, segments=32)
    field = mesh_sdf.mesh_sdf(ball, dx)
    error = _compare(field, C.Sphere((0.5, 0.5, 0.5), 0.3), rng)
    assert error.max() < dx
    assert error.mean() < 0.1 * dx


@pytest.mark.parametrize("name", sorted(mesh_sdf.MODELS))
def test_shipped_models_are_the_generated_ones_and_match_their_analytic_shapes(name, rng):
    shipped = mesh_sdf.load_model(name)
    generated = mesh_sdf.MODELS[name]()
    np.testing.assert_array_equal(shipped.faces, generated.faces)
    np.testing.assert_allclose(shipped.vertices, generated.vertices, atol=1e-6)
    assert len(shipped.faces) < 1000  # small files
    exact = {
        "lighthouse": mesh_sdf.lighthouse_collider(1.0, (0.0, 0.0, 0.0)),
        "bridge": mesh_sdf.bridge_collider(1.0, (0.0, 0.0, 0.0)),
        "farm_house": mesh_sdf.house_collider(1.0, (0.0, 0.0, 0.0)),
    }[name]
    dx = 0.04
    error = _compare(mesh_sdf.mesh_sdf(shipped, dx), exact, rng)
    assert error.max() < dx
    # Closed and outward: the winding number is 1 inside and 0 outside.
    x = rng.uniform(shipped.vertices.min(0) - 0.1, shipped.vertices.max(0) + 0.1, (2000, 3))
    phi = C.evaluate((exact,), x)
    clear = np.abs(phi) > 0.01
    w = mesh_sdf.winding_number(shipped, x[clear])
    np.testing.assert_allclose(w, (phi[clear] < 0).astype(float), atol=1e-6)
    assert mesh_sdf.signed_volume(shipped) > 0


def test_winding_number_sign_survives_holes_and_flipped_faces(rng):
    ball = mesh_sdf.sphere_mesh((0.0, 0.0, 0.0), 1.0, segments=24)
    inside, outside = np.array([[0.1, 0.2, -0.1]]), np.array([[1.5, 0.0, 0.3]])
    flipped = mesh_sdf.Mesh(ball.vertices, ball.faces[:, ::-1])
    assert mesh_sdf.winding_number(flipped, inside)[0] == pytest.approx(-1.0)
    holed = mesh_sdf.Mesh(ball.vertices, ball.faces[5:])  # five triangles missing
    assert mesh_sdf.winding_number(holed, inside)[0] > 0.9
    assert abs(mesh_sdf.winding_number(holed, outside)[0]) < 0.1
    field = mesh_sdf.mesh_sdf(holed, 0.1)
    assert C.evaluate((field,), inside)[0] < 0 < C.evaluate((field,), outside)[0]


def test_unsigned_distance_is_exact_for_faces_edges_and_vertices():
    triangle = mesh_sdf.Mesh(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
    points = np.array([[0.2, 0.2, 0.5], [0.5, -1.0, 0.0], [-1.0, -1.0, 1.0], [1.0, 1.0, 0.0]])
    expected = [0.5, 1.0, np.sqrt(3.0), np.sqrt(0.5)]
    np.testing.assert_allclose(mesh_sdf.unsigned_distance(triangle, points), expected, atol=1e-6)


def test_obj_and_ply_round_trip(tmp_path):
    model = mesh_sdf.house_mesh()
    path = tmp_path / "house.obj"
    mesh_sdf.save_obj(path, model, "a comment")
    back = mesh_sdf.load_mesh(path)
    np.testing.assert_array_equal(back.faces, model.faces)
    np.testing.assert_allclose(back.vertices, model.vertices, atol=1e-6)
    # Quads, i/t/n tokens and negative indices in an .obj.
    quad = tmp_path / "quad.obj"
    quad.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvn 0 0 1\nf -4//1 -3//1 -2//1 -1//1\n")
    assert mesh_sdf.load_obj(quad).faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    header = (
        "ply\nformat {fmt} 1.0\ncomment made by a test\nelement vertex {nv}\n"
        "property float x\nproperty float y\nproperty float z\nelement face {nf}\n"
        "property list uchar int vertex_indices\nend_header\n"
    )
    nv, nf = len(model.vertices), len(model.faces)
    ascii_path = tmp_path / "house_ascii.ply"
    body = "".join("{} {} {}\n".format(*v) for v in model.vertices)
    body += "".join("3 {} {} {}\n".format(*f) for f in model.faces)
    ascii_path.write_text(header.format(fmt="ascii", nv=nv, nf=nf) + body)
    binary_path = tmp_path / "house_binary.ply"
    faces = np.zeros(nf, dtype=[("n", "u1"), ("i", "<i4", 3)])
    faces["n"], faces["i"] = 3, model.faces
    binary_path.write_bytes(
        header.format(fmt="binary_little_endian", nv=nv, nf=nf).encode()
        + model.vertices.astype("<f4").tobytes()
        + faces.tobytes()
    )
    for path in (ascii_path, binary_path):
        back = mesh_sdf.load_mesh(path)
        np.testing.assert_array_equal(back.faces, model.faces)
        np.testing.assert_allclose(back.vertices, model.vertices, atol=1e-6)


def test_bad_mesh_input(tmp_path):
    with pytest.raises(ValueError, match=r"must end in .obj or .ply, got 'model.stl'"):
        mesh_sdf.load_mesh("model.stl")
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n")
    with pytest.raises(ValueError, match=r"mesh faces index vertices 0..2, got indices 0..6"):
        mesh_sdf.load_obj(bad)
    empty = tmp_path / "empty.obj"
    empty.write_text("v 0 0 0\n")
    with pytest.raises(ValueError, match=r"holds no faces"):
        mesh_sdf.load_obj(empty)
    with pytest.raises(ValueError, match=r"spacing must be > 0, got 0.0"):
        mesh_sdf.mesh_sdf(mesh_sdf.house_mesh(), 0.0)
    with pytest.raises(ValueError, match=r"model must be one of"):
        mesh_sdf.load_model("castle")
