"""The .h5 frame file: round trip, refusal to overwrite, foreign files."""

import h5py
import numpy as np
import pytest

import jaxflip
from jaxflip import io


@pytest.fixture(scope="module")
def short_run():
    scene = jaxflip.scenes.dam_break(dim=2, resolution=16)
    step = jaxflip.make_step(scene.config)
    _, frames = jaxflip.rollout(step, scene.state, scene.params, n_steps=6, every=2)
    return scene, frames


def _frame(frames, k):
    import jax

    return jax.tree_util.tree_map(lambda a: a[k], frames)


def test_round_trip(tmp_path, short_run):
    scene, frames = short_run
    path = tmp_path / "run.h5"
    with io.FrameWriter(path, scene) as writer:
        for k in range(3):
            writer.append(_frame(frames, k))
    data = io.read_frames(path)
    np.testing.assert_array_equal(data["x"], np.asarray(frames.x))
    np.testing.assert_array_equal(data["alive"], np.asarray(frames.alive))
    np.testing.assert_allclose(data["t"], np.asarray(frames.t))
    assert data["config"]["shape"] == list(scene.config.shape)
    assert data["scene"] == "dam_break" and data["jaxflip_version"] == jaxflip.__version__
    assert data["params"]["flip_ratio"] == pytest.approx(0.95)
    sub = io.read_frames(path, max_frames=2)
    assert len(sub["t"]) == 2 and sub["t"][-1] == data["t"][-1]


def test_frames_are_on_disk_while_the_file_is_still_open(tmp_path, short_run):
    scene, frames = short_run
    path = tmp_path / "open.h5"
    writer = io.FrameWriter(path, scene)
    writer.append(_frame(frames, 0))
    writer.append(_frame(frames, 1))
    try:
        data = io.read_frames(path)  # a second reader, as after a crash
        assert len(data["t"]) == 2
    finally:
        writer.close()


def test_refuses_to_overwrite(tmp_path, short_run):
    scene, _ = short_run
    path = tmp_path / "run.h5"
    path.write_bytes(b"precious")
    with pytest.raises(FileExistsError, match="exists"):
        io.FrameWriter(path, scene)
    assert path.read_bytes() == b"precious"


def test_foreign_or_corrupt_files_give_a_clear_error(tmp_path):
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5 at all")
    with pytest.raises(io.FileFormatError, match="not a readable HDF5 file"):
        io.read_frames(junk)
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["data"] = np.arange(3)
    with pytest.raises(io.FileFormatError, match="not a jaxflip simulation file"):
        io.read_frames(foreign)
