"""Particle <-> grid velocity transfers with the (bi/tri)linear hat kernel.

`p2g` is the thesis' Gas Particle to Field: for each velocity component, the particles splat
`w * v` and `w` onto that component's face lattice and the face velocity is the weighted mean.
`g2p` is Gas Field to Particle in both its modes, blended (Zhu & Bridson 2005):

    v_p <- beta * (v_p + (u_new - u_old)(x_p)) + (1 - beta) * u_new(x_p),

beta the FLIP ratio (1 = FLIP "add", 0 = PIC "copy").

APIC (Jiang, Schroeder, Selle, Teran & Stomakhin 2015) keeps an affine velocity matrix C_p
per particle (row a: the gradient of velocity component a). P2G splats the affine velocity
v_p + C_p (x_i - x_p) instead of v_p, and `g2p_apic` takes v_p = u(x_p) and
C_p[a] = sum_i u_a,i grad w_ip: as little dissipation of rotation as FLIP, none of its noise.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxflip import grid, native, rows
from jaxflip.config import Config

MACVelocity = tuple[jnp.ndarray, ...]


def p2g(
    x: jnp.ndarray,
    v: jnp.ndarray,
    alive: jnp.ndarray,
    config: Config,
    affine: jnp.ndarray | None = None,
) -> tuple[MACVelocity, tuple[jnp.ndarray, ...]]:
    """Particles to MAC face velocities.

    Args:
      x: [N, d] positions [m]; v: [N, d] velocities [m/s]; alive: [N] bool. Dead
        particles, and live ones with a non-finite x or v, add nothing.
      affine: optional [N, d, d] APIC matrices [1/s]; node i then receives
        v_a + affine[a] . (x_i - x_p) for component a.

    Returns:
      u: tuple of d face arrays [m/s] (see `grid`), the hat-weighted mean particle velocity,
        0 where no particle reaches.
      valid: tuple of d bool face arrays, True where the particle weight is positive.
    """
    with jax.named_scope("p2g"):
        # Only live particles with a finite x and v splat: a dismissed particle keeps its
        # last values, which may be the NaN it was dismissed for (and 0 * NaN is NaN).
        if affine is None:
            # All d face lattices in one pass over the particles: per axis a, the momentum
            # v_a and the weight 1 of each such particle.
            splats = native.splat_face_velocity(x, v, alive, config)
        else:
            keep = native.contributes(x, v, alive)
            mass = keep.astype(x.dtype)
            x_kept = jnp.where(keep[:, None], x, jnp.asarray(config.origin, x.dtype))
            v_kept = jnp.where(keep[:, None], v, 0.0)
            affine_kept = jnp.where(keep[:, None, None], affine, 0.0)
        u, valid = [], []
        for axis in range(config.dim):
            lattice = grid.face_shape(config.shape, axis)
            if affine is None:
                splat = splats[axis]
            else:
                stencil = grid.face_stencil(x_kept, config, axis)
                contributions = tuple(
                    (w * mass)[:, None]
                    * jnp.stack(
                        [
                            v_kept[:, axis] + rows.row_dot(affine_kept[:, axis, :], offset),
                            jnp.ones_like(mass),
                        ],
                        axis=1,
                    )
                    for w, offset in zip(
                        stencil.weight, grid.node_offsets(stencil, config.dx), strict=True
                    )
                )
                splat = grid.scatter_corners(contributions, stencil)
            momentum, weight_sum = splat[:, 0], splat[:, 1]
            has_weight = weight_sum > 0
            safe_sum = jnp.where(has_weight, weight_sum, 1.0)  # double where: no 0/0 gradient
            u.append(jnp.where(has_weight, momentum / safe_sum, 0.0).reshape(lattice))
            valid.append(has_weight.reshape(lattice))
        return tuple(u), tuple(valid)


def sample_velocity(u: MACVelocity, x: jnp.ndarray, config: Config) -> jnp.ndarray:
    """[N, d] velocity of the MAC field `u` interpolated at positions `x` [m]."""
    return native.interpolate_faces(x, [component.reshape(-1) for component in u], config)


def g2p(
    x: jnp.ndarray,
    v: jnp.ndarray,
    alive: jnp.ndarray,
    u_old: MACVelocity,
    u_new: MACVelocity,
    flip_ratio,
    config: Config,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Grid to particles with the FLIP/PIC blend.

    Args:
      x, v: [N, d] particle positions [m] and velocities [m/s] (the ones splatted by `p2g`).
      u_old: MAC velocity before projection; u_new: after projection.
      flip_ratio: [] beta in [0, 1].

    Returns:
      v_new: [N, d] blended particle velocities (dead particles unchanged).
      u_pic: [N, d] the projected grid velocity at the particles, u_new(x_p).
    """
    with jax.named_scope("g2p"):
        if config.transfer_kernels == "native":
            # One pass over the points for all axes: the new velocity and its change as the
            # two channels of each face field (for XLA's gather two 1D fields measured faster).
            sampled = native.interpolate_faces(x, native.flip_fields(u_old, u_new), config)
            u_pic, v_flip = sampled[:, 0, :], v + sampled[:, 1, :]
        else:
            pic, change = [], []
            for axis in range(config.dim):
                stencil = grid.face_stencil(x, config, axis)
                pic.append(grid.gather(u_new[axis].reshape(-1), stencil))
                change.append(grid.gather((u_new[axis] - u_old[axis]).reshape(-1), stencil))
            u_pic = jnp.stack(pic, axis=1)
            v_flip = v + jnp.stack(change, axis=1)
        v_new = flip_ratio * v_flip + (1.0 - flip_ratio) * u_pic
        return jnp.where(alive[:, None], v_new, v), u_pic


def g2p_apic(
    x: jnp.ndarray,
    v: jnp.ndarray,
    affine: jnp.ndarray,
    alive: jnp.ndarray,
    u_new: MACVelocity,
    config: Config,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """APIC grid to particles: v_p = u(x_p), affine_p[a] = grad u_a (x_p).

    Args:
      x: [N, d] positions [m]; v: [N, d] and affine: [N, d, d] current values (kept for dead
        particles); alive: [N] bool; u_new: projected MAC velocity [m/s].

    Returns: (v [N, d] m/s, affine [N, d, d] 1/s).
    """
    with jax.named_scope("g2p_apic"):
        values, gradients = [], []
        for axis in range(config.dim):
            stencil = grid.face_stencil(x, config, axis)
            flat = u_new[axis].reshape(-1)
            values.append(grid.gather(flat, stencil))
            gradients.append(grid.gather_gradient(flat, stencil, config.dx))
        v_new = jnp.stack(values, axis=1)
        c_new = jnp.stack(gradients, axis=1)
        return (jnp.where(alive[:, None], v_new, v), jnp.where(alive[:, None, None], c_new, affine))
