"""The end of a substep: the particles take their velocity from the projected grid and move.

In the thesis' network this is Gas Field to Particle, Gas Linear Combination P += v dt, POP
Collision Detect with its wrangle, and the removepoint wrangle (ch. 4); here:

 8. g2p       v <- beta (v + du) + (1 - beta) u_new (FLIP), or APIC's u(x), grad u(x)
 9. advect    x through u_new (`advect.velocity`: RK2 by default)
10. collide   the domain walls, then the colliders and the domain clamp
11. dismiss   escaped / too fast / non-finite -> not alive

and the largest squared displacement of a live particle, for the step's CFL number.

Without colliders and with the FLIP transfer, the compiled kernels do all of it in one pass
over the particles (`native.advance_particles`): the step had made three kernel calls (the
G2P gather, the RK2 sample, the move) and XLA's passes between them, the blend, the midpoint,
the dismissal and the displacement (experiments/results/performance.md, section 41). The
derivative is always the composition's.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxflip import advect as advection
from jaxflip import collide, dismiss, native, rows, transfer
from jaxflip.config import Config
from jaxflip.state import Params
from jaxflip.transfer import MACVelocity


def advance(
    x: jnp.ndarray,
    v: jnp.ndarray,
    affine: jnp.ndarray,
    alive: jnp.ndarray,
    u_old: MACVelocity,
    u_new: MACVelocity,
    params: Params,
    dt,
    config: Config,
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Steps 8-11 of a substep (module docstring).

    Args:
      x, v: [N, d] positions [m] and velocities [m/s], as splatted by P2G; affine: [N, d, d]
        APIC matrices [1/s] (APIC) or [N, 0, 0]; alive: [N] bool.
      u_old: the MAC velocity before the projection (FLIP's reference) [m/s]; u_new: after
        it, extrapolated, with the solid faces enforced.
      params: the `Params` (flip ratio, collision damping, friction); dt: [] substep [s].

    Returns: (x, v, affine, alive) after the substep and the largest |x_new - x|^2 [m^2]
      over the particles live at its start whose move is not NaN (0 when none).
    """
    scalars = (params.flip_ratio, dt, params.collision_damping, params.friction)
    if config.transfer == "flip" and not config.colliders:

        def reference(x, v, alive, u_old, u_new, flip_ratio, dt, damping, friction):
            x, v, _, alive, moved2 = _composed(
                x, v, affine, alive, u_old, u_new, flip_ratio, dt, damping, friction, config
            )
            return x, v, alive, moved2

        x, v, alive, moved2 = native.advance_particles(
            x, v, alive, u_old, u_new, scalars, config, reference
        )
        return x, v, affine, alive, moved2
    return _composed(x, v, affine, alive, u_old, u_new, *scalars, config)


def _composed(x, v, affine, alive, u_old, u_new, flip_ratio, dt, damping, friction, config):
    """`advance` operator by operator (the XLA expression, and every derivative)."""
    if config.transfer == "apic":
        v_new, affine = transfer.g2p_apic(x, v, affine, alive, u_new, config)
        u_at_x = v_new
    else:
        v_new, u_at_x = transfer.g2p(x, v, alive, u_old, u_new, flip_ratio, config)
    u_advect = advection.velocity(x, u_new, u_at_x, v_new, dt, config)
    x_new, v_new = collide.advance_and_collide_walls(
        x, u_advect, v_new, alive, dt, damping, friction, config
    )
    if config.colliders:
        x_new, v_new = collide.collide_colliders(x_new, v_new, alive, damping, friction, config)
        x_new = collide.clamp_to_domain(x_new, alive, config)
    alive_new = dismiss.dismiss(x_new, v_new, alive, config, x_start=x)
    moved2 = rows.row_norm2(x_new - x)
    # A particle whose move is NaN is left out (this substep dismisses it): XLA's max of an
    # array holding a NaN is NaN or not depending on the order it reduces in.
    moved2 = jnp.max(jnp.where(alive & ~jnp.isnan(moved2), moved2, 0.0), initial=0.0)
    return x_new, v_new, affine, alive_new, moved2
