"""Art direction by gradient descent: two targets on a 2D dam break.

    python experiments/art_direction.py                   # resolution 48, 50 iterations
    python experiments/art_direction.py --resolution 24 --iterations 10   # quick

(1) Foam centroid: move the foam group's centroid to a target point at t = T by optimising
    the group accelerations. Reports the loss reduction after the iterations.
(2) Silhouette: match a target silhouette at t = T. The target is the silhouette of the
    same scene run with hidden group accelerations (so it is reachable), written to a PNG
    and read back from it; we start from zero accelerations. Reports IoU before and after.

Writes loss curves and before/after frames (PNG) and a table to experiments/results/
(art_direction.md, art_direction_*.png).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

import jaxflip  # noqa: E402
from jaxflip import optimize, render  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def final_state(scene, params, seconds):
    step = jaxflip.make_step(scene.config)
    n = max(1, round(seconds / scene.config.dt))
    final, _ = jaxflip.rollout(step, scene.state, params, n_steps=n, every=n)
    return final


def draw_pair(path, scene, before, after, title_before, title_after, marker=None, mask=None):
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.6))
    for ax, state, title in ((axes[0], before, title_before), (axes[1], after, title_after)):
        render.draw_particles(
            ax, state.x, state.colour, state.alive, scene.config.domain_size, title=title
        )
        if mask is not None:
            size = scene.config.domain_size
            ax.contour(
                np.linspace(0, size[0], mask.shape[1]),
                np.linspace(size[1], 0, mask.shape[0]),
                mask,
                levels=[0.5],
                colors="orange",
                linewidths=1.5,
            )
        if marker is not None:
            ax.plot(*marker, marker="x", color="red", markersize=12, mew=3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def centroid_experiment(args, out):
    scene = jaxflip.scenes.dam_break(dim=2, resolution=args.resolution, max_substeps=1)
    target = optimize.centroid(scene, "foam", point=tuple(args.point), time=args.time)
    started = time.perf_counter()
    result = optimize.optimise(
        scene,
        [target],
        leaves=["group_accel"],
        optimizer=optax.adam(args.learning_rate),
        iterations=args.iterations,
    )
    seconds = time.perf_counter() - started
    before = final_state(scene, scene.params, args.time)
    after = final_state(scene, result.params, args.time)
    foam = np.asarray(scene.state.colour)[:, 0] >= 0.35
    draw_pair(
        os.path.join(out, "art_direction_centroid_frames.png"),
        scene,
        before,
        after,
        f"before: foam centroid {np.asarray(before.x)[foam].mean(0).round(3)}",
        f"after: foam centroid {np.asarray(after.x)[foam].mean(0).round(3)}",
        marker=args.point,
    )
    return scene, result, seconds


def silhouette_experiment(args, out):
    scene = jaxflip.scenes.dam_break(dim=2, resolution=args.resolution, max_substeps=1)
    hidden = scene.params.replace(
        group_accel=scene.params.group_accel.at[0, 0].set(3.0).at[1, 1].set(4.0)
    )
    truth = final_state(scene, hidden, args.time)
    # The target mask: the hidden run's silhouette, through a PNG file as an artist would.
    probe = optimize.silhouette(scene, lambda x, y: x >= 0, time=args.time)
    mask_png = os.path.join(out, "art_direction_target_mask.png")
    plt.imsave(mask_png, (np.asarray(probe.image(truth, hidden)) > 0.5).astype(float), cmap="gray")
    target = optimize.silhouette(scene, mask_png, time=args.time)
    before_state = final_state(scene, scene.params, args.time)
    iou_before = target.iou(before_state, scene.params)
    started = time.perf_counter()
    result = optimize.optimise(
        scene,
        [target],
        leaves=["group_accel"],
        optimizer=optax.adam(args.learning_rate),
        iterations=args.iterations,
    )
    seconds = time.perf_counter() - started
    after_state = final_state(scene, result.params, args.time)
    iou_after = target.iou(after_state, result.params)
    draw_pair(
        os.path.join(out, "art_direction_silhouette_frames.png"),
        scene,
        before_state,
        after_state,
        f"before: IoU {iou_before:.3f}",
        f"after: IoU {iou_after:.3f}",
        mask=target.mask,
    )
    return scene, result, seconds, iou_before, iou_after, hidden


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution", type=int, default=48)
    parser.add_argument("--iterations", type=int, default=50)
    parser.add_argument("--time", type=float, default=0.5, help="target time T [s]")
    parser.add_argument(
        "--point", type=float, nargs=2, default=(0.3, 0.35), help="foam centroid target [m]"
    )
    parser.add_argument("--learning-rate", type=float, default=1.0, dest="learning_rate")
    parser.add_argument("--out", default=os.path.join(HERE, "results"))
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)

    scene, centroid, c_seconds = centroid_experiment(args, args.out)
    _, silhouette, s_seconds, iou_before, iou_after, hidden = silhouette_experiment(args, args.out)
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].semilogy(centroid.losses / centroid.losses[0])
    ax[0].set_title("foam centroid: loss / initial loss")
    ax[1].plot(silhouette.losses)
    ax[1].set_title("silhouette: 1 - soft IoU")
    for a in ax:
        a.set_xlabel("iteration")
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "art_direction_losses.png"), dpi=90)
    plt.close(fig)

    n_steps = round(args.time / scene.config.dt)
    reduction_50 = 1 - centroid.losses[: min(50, args.iterations) + 1].min() / centroid.losses[0]
    rows = [
        (
            "foam centroid -> " + str(tuple(args.point)),
            f"{centroid.losses[0]:.3e}",
            f"{centroid.losses[centroid.best_iteration]:.3e}",
            f"{100 * reduction_50:.1f} %",
            f"{c_seconds:.0f}",
            str(np.asarray(centroid.params.group_accel, np.float64).round(2).tolist()),
        ),
        (
            "silhouette (1 - soft IoU)",
            f"{silhouette.losses[0]:.3f}",
            f"{silhouette.losses[silhouette.best_iteration]:.3f}",
            f"IoU {iou_before:.3f} -> {iou_after:.3f}",
            f"{s_seconds:.0f}",
            str(np.asarray(silhouette.params.group_accel, np.float64).round(2).tolist()),
        ),
    ]
    text = (
        "# Art direction by gradient descent\n\n"
        f"`python experiments/art_direction.py {' '.join(sys.argv[1:])}`  \n"
        f"2D dam break {scene.config.shape[0]}x{scene.config.shape[1]}, "
        f"{scene.n_particles} particles, T = {args.time} s ({n_steps} steps of "
        f"{scene.config.dt:.4f} s, fixed schedule), optax.adam({args.learning_rate}), "
        f"{args.iterations} iterations, optimising `group_accel` (water, foam) [m/s^2].\n\n"
        "| target | loss before | best loss | result | seconds | group_accel found |\n"
        "|---|---|---|---|---|---|\n"
        + "".join("| " + " | ".join(r) + " |\n" for r in rows)
        + f"\nThe silhouette target is the silhouette of a hidden run with group_accel = "
        f"{np.asarray(hidden.group_accel).round(2).tolist()} (saved as "
        "`art_direction_target_mask.png` and read back from it).\n\n"
        "![losses](art_direction_losses.png)\n\n"
        "![centroid](art_direction_centroid_frames.png)\n\n"
        "![silhouette](art_direction_silhouette_frames.png)\n"
    )
    with open(os.path.join(args.out, "art_direction.md"), "w") as f:
        f.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
