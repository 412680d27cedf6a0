"""The thesis' collision scenes: liquid flows around the objects and never through them."""

import jax
import numpy as np
import pytest

import jaxflip
from jaxflip import colliders, mesh_sdf
from jaxflip.collider_scenes import COLLIDER_SCENES
from jaxflip.state import FOAM_RED_THRESHOLD

SECONDS = 1.5  # the wave reaches the objects (x = 1.2 m) after ~0.4 s and passes them
CELL = {2: 1 / 24, 3: 1 / 16}  # cell size [m] of the runs: resolution = domain length / CELL


def _exact_colliders(scene):
    """The exact shape of each scene's object (the meshes are only approximations of it)."""
    s = scene.settings
    if scene.name == "lighthouse" and scene.config.dim == 3:
        x, z = s["tower_position"]
        return (
            mesh_sdf.lighthouse_collider(s["tower_radius"] / mesh_sdf.LIGHTHOUSE_RADIUS, (x, 0, z)),
        )
    if scene.name == "bridge" and scene.config.dim == 3:
        x, z = s["bridge_position"]
        return (mesh_sdf.bridge_collider(s["bridge_scale"], (x, 0.0, z)),)
    if scene.name == "farm_house" and scene.config.dim == 3:
        x, z = s["house_position"]
        return (mesh_sdf.house_collider(s["house_scale"], (x, 0.0, z)),)
    return scene.config.colliders


@pytest.fixture(scope="module")
def runs():
    """Every scene in 2D and 3D, run for SECONDS with a frame after every step (cached)."""
    cache = {}

    def get(name, dim):
        if (name, dim) not in cache:
            length = 1.0 if name == "dam_break_plane" else 2.0  # the default domain lengths
            scene = COLLIDER_SCENES[name](dim=dim, resolution=round(length / CELL[dim]))
            step = jaxflip.make_step(scene.config)
            n_steps = round(SECONDS / scene.config.dt)
            _, frames = jaxflip.rollout(step, scene.state, scene.params, n_steps, every=1)
            cache[name, dim] = scene, jax.tree_util.tree_map(np.asarray, frames)
        return cache[name, dim]

    return get


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("name", sorted(COLLIDER_SCENES))
def test_no_particle_gets_deeper_than_half_a_cell_into_a_collider(runs, name, dim):
    scene, frames = runs(name, dim)
    dx = scene.config.dx
    alive = frames.alive
    assert alive[-1].sum() >= 0.99 * scene.n_particles  # nobody was lost on the way
    for shapes in {scene.config.colliders, _exact_colliders(scene)}:
        phi = colliders.evaluate(shapes, frames.x)
        deepest = float(np.min(np.where(alive, phi, np.inf)))
        assert deepest > -0.5 * dx, f"{name} {dim}D: a particle {-deepest / dx:.2f} dx deep"
    assert np.all(np.isfinite(frames.x[alive]))
    # The water reached the object: some particle came within two cells of it.
    phi = colliders.evaluate(scene.config.colliders, frames.x)
    assert float(np.min(np.where(alive, phi, np.inf))) < 2 * dx
    # Foam and water colours are carried.
    foam = scene.state.colour[:, 0] >= FOAM_RED_THRESHOLD
    assert 0.05 < float(np.mean(foam)) < 0.5


def _crossings(frames, plane_x):
    """Where each particle first crosses the plane x = plane_x (linear between frames).

    Returns: (index [M] of the particles that crossed, their crossing points [M, d]).
    """
    x = frames.x
    beyond = x[:, :, 0] > plane_x
    first = np.argmax(beyond, axis=0)
    crossed = np.nonzero(beyond.any(axis=0) & (first > 0))[0]
    a, b = x[first[crossed] - 1, crossed], x[first[crossed], crossed]
    f = (plane_x - a[:, 0]) / (b[:, 0] - a[:, 0])
    return crossed, a + f[:, None] * (b - a)


def test_lighthouse_flow_splits_and_passes_on_both_sides_of_the_tower(runs):
    scene, frames = runs("lighthouse", 3)
    x0, z0 = scene.settings["tower_position"]
    radius = scene.settings["tower_radius"]
    dx = scene.config.dx
    crossed, points = _crossings(frames, x0)
    # The particles released straight at the tower ...
    aimed = np.abs(scene.state.x[crossed, 2] - z0) < radius / 2
    assert aimed.sum() > 100
    dz = points[aimed, 2] - z0
    # ... pass its axis plane outside the tower (radius r(y) tapers from 0.12 at the foot),
    tower = mesh_sdf.lighthouse_collider(radius / mesh_sdf.LIGHTHOUSE_RADIUS, (x0, 0.0, z0))
    assert np.all(colliders.evaluate((tower,), points[aimed]) > -0.5 * dx)
    assert np.min(np.abs(dz)) > 0.8 * radius
    # ... and split to both sides, about evenly (the scene is mirror-symmetric in z).
    left, right = int(np.sum(dz < 0)), int(np.sum(dz > 0))
    assert min(left, right) > 0.3 * (left + right)
    # Behind the tower there is liquid on both sides at the end.
    final = frames.x[-1][frames.alive[-1]]
    behind = final[:, 0] > x0 + radius
    assert np.sum(behind & (final[:, 2] < z0 - radius)) > 50
    assert np.sum(behind & (final[:, 2] > z0 + radius)) > 50


def test_bridge_fluid_passes_between_the_pillars_and_under_the_deck(runs):
    scene, frames = runs("bridge", 3)
    x0, z0 = scene.settings["bridge_position"]
    s = scene.settings["bridge_scale"]
    dx = scene.config.dx
    crossed, points = _crossings(frames, x0)
    shape = mesh_sdf.bridge_collider(s, (x0, 0.0, z0))
    assert np.all(colliders.evaluate((shape,), points) > -0.5 * dx)
    inner = s * mesh_sdf.BRIDGE_PILLARS[1][0]  # half the gap between the pillars' inner faces
    between = np.abs(points[:, 2] - z0) < inner
    outside = np.abs(points[:, 2] - z0) > s * mesh_sdf.BRIDGE_PILLARS[1][1]
    assert between.sum() > 200 and outside.sum() > 200
    assert np.all(points[:, 1] < s * mesh_sdf.BRIDGE_DECK[0] + 0.5 * dx)  # under the deck
    final = frames.x[-1][frames.alive[-1]]
    downstream = final[:, 0] > x0 + s * mesh_sdf.BRIDGE_HALF_THICKNESS + dx
    assert np.sum(downstream & (np.abs(final[:, 2] - z0) < inner)) > 100


def test_2d_bridge_fluid_passes_under_the_deck(runs):
    scene, frames = runs("bridge", 2)
    x0 = scene.settings["bridge_position"][0]
    _, points = _crossings(frames, x0)
    assert len(points) > 100
    assert np.all(points[:, 1] < scene.settings["bridge_scale"] * mesh_sdf.BRIDGE_DECK[0] + 0.02)


def test_beach_water_runs_up_the_slope_and_the_plane_holds_the_dam_break(runs):
    scene, frames = runs("beach", 2)
    ground = scene.config.colliders[0]
    final = frames.x[-1][frames.alive[-1]]
    far = final[final[:, 0] > 1.2]
    assert len(far) > 20 and np.min(far[:, 1]) > ground.height + ground.slope[0] * 1.2 - 0.1
    scene, frames = runs("dam_break_plane", 2)
    h = scene.settings["plane_height"]
    alive = frames.alive
    assert np.min(np.where(alive, frames.x[:, :, 1], np.inf)) > h - 0.5 * scene.config.dx
    final = frames.x[-1][alive[-1]]
    assert np.max(final[:, 0]) > 0.9  # the column collapsed along the plane


def test_mesh_and_analytic_geometry_agree_and_2d_is_the_mid_slice():
    a = jaxflip.scenes.farm_house(dim=3, resolution=16, geometry="analytic")
    m = jaxflip.scenes.farm_house(dim=3, resolution=16)
    assert m.settings["geometry"] == "mesh" and isinstance(m.config.colliders[0], colliders.GridSDF)
    assert isinstance(a.config.colliders[0], colliders.Prism)
    assert abs(a.n_particles - m.n_particles) < 0.01 * a.n_particles
    flat = jaxflip.scenes.lighthouse(dim=2, resolution=16)
    deep = jaxflip.scenes.lighthouse(dim=3, resolution=16, geometry="analytic")
    rng = np.random.default_rng(0)
    xy = rng.uniform((0.8, 0.0), (1.6, 1.0), size=(500, 2))
    xyz = np.concatenate([xy, np.full((500, 1), 0.5)], axis=1)
    np.testing.assert_allclose(
        colliders.evaluate(flat.config.colliders, xy),
        colliders.evaluate(deep.config.colliders, xyz),
        atol=1e-6,
    )


def test_no_particle_is_seeded_inside_an_object_and_options_reach_the_config():
    scene = jaxflip.scenes.beach(dim=2, resolution=32, collider_response="slip", friction=0.2)
    phi = colliders.evaluate(scene.config.colliders, np.asarray(scene.state.x))
    assert np.all(phi > 0)
    assert scene.config.collider_response == "slip" and float(scene.params.friction) == 0.2
    extra = colliders.Sphere((1.0, 0.2), 0.1)
    scene = jaxflip.scenes.bridge(dim=2, resolution=32, colliders=(extra,))
    assert scene.config.colliders[1] == extra and len(scene.config.colliders) == 2


@pytest.mark.parametrize(
    "builder, kwargs, match",
    [
        ("lighthouse", {"tower_radius": 0.0}, r"tower_radius must be > 0.0, got 0.0"),
        ("lighthouse", {"tower_position": (3.0,)}, r"tower_position\[0\]=3.0 is outside"),
        ("lighthouse", {"geometry": "mesh"}, r"geometry='mesh' needs dim=3"),
        ("bridge", {"geometry": "voxels", "dim": 3}, r"geometry must be one of"),
        ("farm_house", {"house_scale": -1}, r"house_scale must be > 0.0, got -1"),
        ("beach", {"bump_wavelength": 0}, r"bump_wavelength must be > 0.0, got 0"),
        ("dam_break_plane", {"plane_height": 0.6}, r"plane_height=0.6 \+ column_size\[1\]"),
        ("dam_break_plane", {"collider_response": "bounce"}, r"collider_response must be one"),
    ],
)
def test_bad_scene_arguments(builder, kwargs, match):
    kwargs = {"dim": 2, "resolution": 16, **kwargs}
    with pytest.raises(ValueError, match=match):
        jaxflip.scenes.SCENES[builder](**kwargs)
