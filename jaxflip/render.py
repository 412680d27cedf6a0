"""Previews with matplotlib: particles coloured by their colour attribute.

2D scenes are drawn as a scatter in the x-y plane; 3D scenes as a scatter seen from a chosen
camera (elevation / azimuth). Animations are written as GIF with pillow. Files are drawn on
bare `Figure`s, never through pyplot, so no display is needed and a notebook's backend is
left alone; `draw_particles` draws on any axes the caller gives it.

Colliders (`Config.colliders`) are drawn in sandstone when given: filled in 2D, as points on
their surface in 3D (`collider_outline` samples them once, so animations stay cheap).
"""

from __future__ import annotations

import numpy as np
from matplotlib.animation import FuncAnimation, PillowWriter
from matplotlib.figure import Figure


def _live(x, colour, alive):
    alive = np.asarray(alive, bool)
    return np.asarray(x)[alive], np.clip(np.asarray(colour)[alive], 0.0, 1.0)


SOLID_COLOUR = (0.85, 0.6, 0.35)  # sandstone: stands out from water and foam


def collider_outline(colliders, domain_size, *, cells: int = 160):
    """Drawable samples of `colliders` inside the domain [0, domain_size].

    Returns: in 2D a tuple (X, Y, phi) of [cells, m] grids for a filled contour; in 3D the
    [M, 3] points of a grid (spacing max(domain_size) / cells * 2) within half a spacing of
    a collider's surface.
    """
    from jaxflip import colliders as collider_sdf

    colliders = tuple(colliders)
    if not colliders:
        return None
    dim = len(domain_size)
    spacing = max(domain_size) / cells * (1 if dim == 2 else 2)
    axes = [np.arange(0.5 * spacing, size, spacing) for size in domain_size]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    phi = collider_sdf.evaluate(colliders, nodes)
    if dim == 2:
        return nodes[..., 0], nodes[..., 1], phi
    return nodes[np.abs(phi) < 0.5 * spacing]


def _as_outline(colliders, domain_size):
    """None, a ready outline (2D: (X, Y, phi); 3D: [M, 3] points), or colliders to sample."""
    if colliders is None or isinstance(colliders, np.ndarray):
        return colliders
    colliders = tuple(colliders)
    if len(colliders) == 3 and isinstance(colliders[0], np.ndarray):
        return colliders
    return collider_outline(colliders, domain_size)


def _draw_outline(ax, outline, dim):
    if outline is None:
        return
    if dim == 2:
        X, Y, phi = outline
        ax.contourf(X, Y, phi, levels=[phi.min() - 1.0, 0.0], colors=[SOLID_COLOUR])
    else:
        ax.scatter(
            outline[:, 0], outline[:, 2], outline[:, 1], c=[SOLID_COLOUR], s=3.0,
            linewidths=0, alpha=0.6, depthshade=True,
        )  # fmt: skip


def draw_particles(
    ax,
    x,
    colour,
    alive,
    domain_size,
    *,
    point_size=None,
    elev=20.0,
    azim=-60.0,
    title=None,
    colliders=None,
):
    """Draw one frame of particles on `ax` (a 3D axes for 3D data). Returns the artist.

    `colliders`: a tuple of colliders or a ready `collider_outline`, drawn in grey.
    """
    x, colour = _live(x, colour, alive)
    dim = len(domain_size)
    if point_size is None:
        point_size = 4.0 if dim == 2 else 1.0
    colliders = _as_outline(colliders, domain_size)
    ax.clear()
    if dim == 2:
        _draw_outline(ax, colliders, dim)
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
        _draw_outline(ax, colliders, dim)
        ax.set_xlabel("x")
        ax.set_ylabel("z")
        ax.set_zlabel("y")
        for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
            axis.set_pane_color((0.08, 0.08, 0.1, 1.0))
        ax.grid(False)
    ax.set_facecolor("black")
    if title:
        ax.set_title(title)
    return artist


def _figure(dim: int, size=5.0):
    # A bare Figure (no pyplot): file output needs no GUI backend and leaves the user's
    # pyplot state (and a notebook's inline backend) alone.
    fig = Figure(figsize=(size, size) if np.isscalar(size) else tuple(size), dpi=80)
    ax = fig.add_subplot(projection="3d" if dim == 3 else None)
    return fig, ax


def save_frame_png(
    path, x, colour, alive, domain_size, *, title=None, colliders=None, size=5.0, **view
) -> None:
    """Write one frame of particles (and optional colliders) to a PNG file; `size` is the
    figure size in inches (a number, or (width, height))."""
    fig, ax = _figure(len(domain_size), size)
    draw_particles(ax, x, colour, alive, domain_size, title=title, colliders=colliders, **view)
    fig.savefig(path, facecolor="white")


def save_animation(
    path,
    xs,
    colours,
    alives,
    times,
    domain_size,
    *,
    fps: int = 20,
    colliders=None,
    size=5.0,
    **view,
) -> None:
    """Write frames ([F, N, d] positions, [F, N, 3] colours, [F, N] alive, [F] times) as GIF,
    with `colliders` (optional) drawn on every frame; `size` as in `save_frame_png`."""
    fig, ax = _figure(len(domain_size), size)
    colliders = _as_outline(colliders, domain_size)

    def draw(k):
        return (
            draw_particles(
                ax,
                xs[k],
                colours[k],
                alives[k],
                domain_size,
                title=f"t = {float(times[k]):.2f} s",
                colliders=colliders,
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
