"""Simulation files (HDF5): frames that survive an interrupted run.

One `.h5` file per run:

    /frames/x        [F, N, d] float   particle positions [m]
    /frames/v        [F, N, d] float   particle velocities [m/s]
    /frames/colour   [F, N, 3] float   RGB in [0, 1]
    /frames/alive    [F, N]    bool
    /frames/t        [F]       float   simulated time [s]
    /frames/cg_iterations, /frames/divergence   [F]   per-frame solver diagnostics
    attrs: format, jaxflip_version, scene, config, params, settings (JSON strings)

Datasets are chunked one frame per chunk, gzip-compressed, and grow frame by frame. The file
is written in HDF5's single-writer/multiple-reader (SWMR) mode and flushed after each frame,
so a run stopped at any moment leaves a file that opens and holds every finished frame.
"""

from __future__ import annotations

import dataclasses
import json
import os

import h5py
import numpy as np

FORMAT = "jaxflip-frames-1"
_PER_PARTICLE = ("x", "v", "colour", "alive")
_PER_FRAME = ("t", "cg_iterations", "divergence")


class FileFormatError(ValueError):
    """The file is not a jaxflip simulation file (or is damaged)."""


def _json(obj) -> str:
    return json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))


class FrameWriter:
    """Append simulation frames to a new `.h5` file, flushing each one.

    Usage:
        with FrameWriter(path, scene) as writer:
            writer.append(state)
    """

    def __init__(self, path, scene, *, overwrite: bool = False):
        path = os.fspath(path)
        if os.path.exists(path) and not overwrite:
            raise FileExistsError(f"{path} exists; pass overwrite=True (--force) to replace it")
        from jaxflip import __version__

        self.path = path
        self._file = h5py.File(path, "w", libver="latest")
        f = self._file
        f.attrs["format"] = FORMAT
        f.attrs["jaxflip_version"] = __version__
        f.attrs["scene"] = scene.name
        f.attrs["config"] = _json(dataclasses.asdict(scene.config))
        f.attrs["params"] = _json(
            {
                k.name: np.asarray(getattr(scene.params, k.name))
                for k in dataclasses.fields(scene.params)
            }
        )
        f.attrs["settings"] = _json(scene.settings)
        group = f.create_group("frames")
        n, dim = scene.state.x.shape
        dtype = np.dtype(scene.state.x.dtype)
        layouts = {
            "x": ((n, dim), dtype),
            "v": ((n, dim), dtype),
            "colour": ((n, 3), dtype),
            "alive": ((n,), np.bool_),
        }
        for name, (shape, dt) in layouts.items():
            group.create_dataset(
                name,
                shape=(0, *shape),
                maxshape=(None, *shape),
                dtype=dt,
                chunks=(1, *shape),
                compression="gzip",
                compression_opts=4,
                shuffle=True,
            )
        for name, dt in (
            ("t", np.float64),
            ("cg_iterations", np.int32),
            ("divergence", np.float64),
        ):
            group.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dt, chunks=(1024,))
        f.swmr_mode = True  # from here on the file on disk is always consistent
        self.n_frames = 0

    def append(self, state) -> None:
        """Write one `State` as the next frame and flush it to disk."""
        group = self._file["frames"]
        k = self.n_frames
        values = {
            "x": np.asarray(state.x),
            "v": np.asarray(state.v),
            "colour": np.asarray(state.colour),
            "alive": np.asarray(state.alive),
            "t": np.asarray(state.t),
            "cg_iterations": np.asarray(state.stats.cg_iterations),
            "divergence": np.asarray(state.stats.divergence),
        }
        for name, value in values.items():
            ds = group[name]
            ds.resize(k + 1, axis=0)
            ds[k] = value
            ds.flush()
        self.n_frames = k + 1

    def close(self) -> None:
        if self._file.id.valid:
            self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_frames(path, *, max_frames: int | None = None) -> dict:
    """Read a jaxflip `.h5` file into numpy arrays.

    Args:
      max_frames: read at most this many evenly spaced frames (always the first and last).

    Returns: dict with the datasets of `/frames` ("x", "v", "colour", "alive", "t", ...) and
      "config", "params", "settings" (decoded JSON), "scene", "jaxflip_version".
    Raises: FileFormatError when the file is not a readable jaxflip file.
    """
    path = os.fspath(path)
    try:
        f = h5py.File(path, "r", libver="latest", swmr=True)
    except OSError as error:
        raise FileFormatError(f"{path} is not a readable HDF5 file ({error})") from None
    with f:
        if f.attrs.get("format") != FORMAT or "frames" not in f:
            raise FileFormatError(f"{path} is not a jaxflip simulation file")
        n_frames = f["frames"]["t"].shape[0]
        keep = np.arange(n_frames)
        if max_frames is not None and n_frames > max_frames:
            keep = np.unique(np.linspace(0, n_frames - 1, max_frames).round().astype(int))
        out = {name: f["frames"][name][keep] for name in _PER_PARTICLE + _PER_FRAME}
        for key in ("config", "params", "settings"):
            out[key] = json.loads(f.attrs[key])
        out["scene"] = str(f.attrs["scene"])
        out["jaxflip_version"] = str(f.attrs["jaxflip_version"])
    return out
