"""Surfaces from particles: a ball of fluid meshes to one closed sphere-like surface, a 2D
disc to one closed contour, liquid on walls closes along them, foam splits by colour."""

import numpy as np
import pytest
import trimesh

import jaxflip
from jaxflip import mesh
from jaxflip.state import FOAM_RED_THRESHOLD


@pytest.fixture(scope="module")
def ball():
    scene = jaxflip.scenes.blob(dim=3, resolution=16, radius=0.3)
    return scene, np.asarray(scene.state.x)[np.asarray(scene.state.alive)]


def test_a_ball_of_fluid_meshes_to_a_closed_surface_with_euler_characteristic_2(ball):
    scene, x = ball
    surface = mesh.surface(x, scene.config)
    counts = mesh.topology(surface)
    assert counts["euler"] == 2
    assert counts["boundary_edges"] == 0 and counts["nonmanifold_edges"] == 0
    assert counts["faces"] > 1000
    # An independent check of the same mesh.
    independent = trimesh.Trimesh(surface.vertices, surface.faces, process=False)
    assert independent.is_watertight and independent.euler_number == 2
    # The right size and place: the seeded ball has radius 0.3 about (0.5, 0.5, 0.5).
    volume = mesh.enclosed_volume(surface)
    assert volume == pytest.approx(4 / 3 * np.pi * 0.3**3, rel=0.05)  # > 0: faces wind out
    radius = np.linalg.norm(surface.vertices - 0.5, axis=1)
    assert np.all(np.abs(radius - 0.3) < 0.1 * 0.3)
    outward = np.sum(surface.normals * (surface.vertices - 0.5), axis=1) / radius
    assert np.mean(outward) > 0.95


def test_refinement_and_smoothing_keep_the_topology(ball):
    scene, x = ball
    fine = mesh.surface(x, scene.config, refine=3)
    smooth = mesh.surface(x, scene.config, smoothing=10)
    rough = mesh.surface(x, scene.config)
    assert mesh.topology(fine)["euler"] == 2 and len(fine.faces) > 1.8 * len(rough.faces)
    assert mesh.topology(smooth)["euler"] == 2
    spread = [np.std(np.linalg.norm(m.vertices - 0.5, axis=1)) for m in (rough, smooth)]
    assert spread[1] < spread[0]  # smoother
    assert mesh.enclosed_volume(smooth) == pytest.approx(mesh.enclosed_volume(rough), rel=0.02)


def test_two_separate_balls_are_two_components():
    scene = jaxflip.scenes.blob(dim=3, resolution=16, radius=0.12, centre=(0.25, 0.5, 0.5))
    x = np.asarray(scene.state.x)
    both = np.concatenate([x, x + np.array([0.5, 0.0, 0.0])])
    assert mesh.topology(mesh.surface(both, scene.config))["euler"] == 4


def test_liquid_on_the_walls_gets_a_closed_surface_inside_the_domain():
    scene = jaxflip.scenes.tank(dim=3, resolution=12, fill_height=0.4)
    surface = mesh.surface(np.asarray(scene.state.x), scene.config)
    assert mesh.topology(surface)["euler"] == 2 and mesh.topology(surface)["boundary_edges"] == 0
    assert surface.vertices.min() >= -1e-9 and surface.vertices.max() <= 1.0 + 1e-9
    assert mesh.enclosed_volume(surface) == pytest.approx(0.4, rel=0.05)  # 1 x 0.4 x 1 m


def test_a_2d_disc_gives_one_closed_contour_of_the_right_area():
    scene = jaxflip.scenes.blob(dim=2, resolution=32, radius=0.25)
    contours = mesh.surface(np.asarray(scene.state.x), scene.config)
    assert isinstance(contours, mesh.Contours) and len(contours.polylines) == 1
    line = contours.polylines[0]
    np.testing.assert_allclose(line[0], line[-1])  # closed
    area = 0.5 * abs(np.sum(line[:-1, 0] * line[1:, 1] - line[1:, 0] * line[:-1, 1]))
    assert area == pytest.approx(np.pi * 0.25**2, rel=0.05)


def test_no_particles_give_an_empty_surface(ball):
    scene, _ = ball
    empty = mesh.surface(np.zeros((0, 3)), scene.config)
    assert len(empty.faces) == 0 and len(empty.vertices) == 0


def test_foam_is_split_by_the_red_channel():
    colour = np.array([[0.3, 0.3, 1.0], [1.0, 1.0, 1.0], [FOAM_RED_THRESHOLD, 0, 0], [1, 1, 1]])
    alive = np.array([True, True, True, False])
    water, foam = mesh.split_foam(colour, alive)
    assert water.tolist() == [True, False, False, False]
    assert foam.tolist() == [False, True, True, False]


def test_bad_field_options_are_rejected(ball):
    scene, x = ball
    with pytest.raises(ValueError, match="radius, kernel_radius must be > 0"):
        mesh.surface(x, scene.config, radius=-1.0)
