"""The command line, end to end, in fresh processes (float32, as users run it)."""

import os
import subprocess
import sys

import pytest

from jaxflip import io


def _jaxflip(*args, cwd):
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    return subprocess.run(
        [sys.executable, "-m", "jaxflip.cli", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.mark.slow
def test_run_with_no_arguments_writes_the_default_dam_break(tmp_path):
    result = _jaxflip("run", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "dam_break.gif").stat().st_size > 10_000
    data = io.read_frames(tmp_path / "dam_break.h5")
    assert data["t"][-1] >= 2.9 and len(data["t"]) >= 60
    assert data["x"].shape[2] == 2 and data["alive"][-1].sum() == data["alive"][0].sum()
    assert "frame" in result.stderr and "ms/step" in result.stderr  # progress was shown
    again = _jaxflip("run", cwd=tmp_path)
    assert again.returncode == 2 and "exists; pass --force" in again.stderr


def test_run_options_and_force(tmp_path):
    args = ("run", "tank", "--dim", "3", "--resolution", "8", "--seconds", "0.1", "--out", "t.h5")
    assert _jaxflip(*args, cwd=tmp_path).returncode == 0
    result = _jaxflip(*args, "--force", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    data = io.read_frames(tmp_path / "t.h5")
    assert data["x"].shape[2] == 3 and data["scene"] == "tank"
    assert (tmp_path / "t.gif").exists()


def test_bad_scene_arguments_are_reported_without_a_traceback(tmp_path):
    result = _jaxflip("run", "--resolution", "2", cwd=tmp_path)
    assert result.returncode == 2
    assert "resolution must be >= 4, got 2" in result.stderr
    assert "Traceback" not in result.stderr


def test_scenes_lists_the_scenes(tmp_path):
    result = _jaxflip("scenes", cwd=tmp_path)
    assert result.returncode == 0
    for name in ("dam_break", "tank", "blob"):
        assert name in result.stdout
    assert "column_size" in result.stdout
