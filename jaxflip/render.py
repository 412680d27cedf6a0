"""Previews with matplotlib: particles coloured by their colour attribute.

2D scenes are drawn as a scatter in the x-y plane; 3D scenes as a scatter seen from a chosen
camera (elevation / azimuth). Animations are written as GIF with pillow. Files are drawn on
bare `Figure`s, never through pyplot, so no display is needed and a notebook's backend is
left alone; `draw_particles` draws on any axes the caller gives it.
"""

from __future__ import annotations

import numpy as np
from matplotlib.animation import FuncAnimation, PillowWriter
from matplotlib.figure import Figure


def _live(x, colour, alive):
    alive = np.asarray(alive, bool)
    return np.asarray(x)[alive], np.clip(np.asarray(colour)[alive], 0.0, 1.0)


def draw_particles(
    ax, x, colour, alive, domain_size, *, point_size=None, elev=20.0, azim=-60.0, title=None
):
    """Draw one frame of particles on `ax` (a 3D axes for 3D data). Returns the artist."""
    x, colour = _live(x, colour, alive)
    dim = len(domain_size)
    if point_size is None:
        point_size = 4.0 if dim == 2 else 1.0
    ax.clear()
    if dim == 2:
        artist = ax.scatter(x[:, 0], x[:, 1], c=colour, s=point_size, linewidths=0)
        ax.set_xlim(0, domain_size[0])
        ax.set_ylim(0, domain_size[1])
        ax.set_aspect("equal")
    else:
        # World y is up; matplotlib's 3D z is up: show (x, z, y).
        artist = ax.scatter(
            x[:, 0], x[:, 2], x[:, 1], c=colour, s=point_size, linewidths=0, depthshade=True
        )
        ax.set_xlim(0, domain_size[0])
        ax.set_ylim(0, domain_size[2])
        ax.set_zlim(0, domain_size[1])
        ax.set_box_aspect((domain_size[0], domain_size[2], domain_size[1]))
        ax.view_init(elev=elev, azim=azim)
        ax.set_xlabel("x")
        ax.set_ylabel("z")
        ax.set_zlabel("y")
    ax.set_facecolor("black")
    if title:
        ax.set_title(title)
    return artist


def _figure(dim: int, size: float = 5.0):
    # A bare Figure (no pyplot): file output needs no GUI backend and leaves the user's
    # pyplot state (and a notebook's inline backend) alone.
    fig = Figure(figsize=(size, size), dpi=80)
    ax = fig.add_subplot(projection="3d" if dim == 3 else None)
    return fig, ax


def save_frame_png(path, x, colour, alive, domain_size, *, title=None, **view) -> None:
    """Write one frame of particles to a PNG file."""
    fig, ax = _figure(len(domain_size))
    draw_particles(ax, x, colour, alive, domain_size, title=title, **view)
    fig.savefig(path, facecolor="white")


def save_animation(path, xs, colours, alives, times, domain_size, *, fps: int = 20, **view) -> None:
    """Write frames ([F, N, d] positions, [F, N, 3] colours, [F, N] alive, [F] times) as GIF."""
    fig, ax = _figure(len(domain_size))

    def draw(k):
        return (
            draw_particles(
                ax,
                xs[k],
                colours[k],
                alives[k],
                domain_size,
                title=f"t = {float(times[k]):.2f} s",
                **view,
            ),
        )

    animation = FuncAnimation(fig, draw, frames=len(xs), blit=False)
    animation.save(path, writer=PillowWriter(fps=fps))


def preview_file(h5_path, out_path, *, max_frames: int = 120, fps: int = 20, **view) -> None:
    """Render a GIF (or, for a `.png` path, the last frame) from a jaxflip `.h5` file,
    reading at most `max_frames` evenly spaced frames."""
    from jaxflip import io

    data = io.read_frames(h5_path, max_frames=max_frames)
    domain_size = tuple(n * data["config"]["dx"] for n in data["config"]["shape"])
    if str(out_path).endswith(".png"):
        save_frame_png(
            out_path,
            data["x"][-1],
            data["colour"][-1],
            data["alive"][-1],
            domain_size,
            title=f"t = {float(data['t'][-1]):.2f} s",
            **view,
        )
    else:
        save_animation(
            out_path,
            data["x"],
            data["colour"],
            data["alive"],
            data["t"],
            domain_size,
            fps=fps,
            **view,
        )
