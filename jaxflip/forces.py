"""Body forces: gravity plus a per-colour-group acceleration.

The thesis' SOP solver compares a particle's colour with a threshold and switches between two
acceleration vectors. Here the switch is soft: each particle belongs to group g with weight

    w_g(c) = softmax_g(-sharpness * |c - c_g|^2),

where c is the particle's RGB colour and c_g the group's reference colour. With a large
sharpness this is the thesis' hard assignment; because it is smooth, gradients reach the
group accelerations, the reference colours and the particle colours alike (jax-md's
per-species parameters, made differentiable).

The thesis' optional "liveliness" (an Attribute VOP adding Perlin noise to the surface and a
Python SOP adding a sum of sine waves, after Max 1981) becomes a vertical body force on the
particles at the free surface (`liveliness`): amplitude, frequency, phase and the noise share
are `Params` leaves, so they are differentiable too. It is off by default (amplitude 0).
"""

from __future__ import annotations

import functools
import itertools
import math

import jax
import jax.numpy as jnp
from jax import lax

from jaxflip import grid, native
from jaxflip.config import Config
from jaxflip.state import Params

UP = 1


def _group_weight_columns(colour: jnp.ndarray, group_colour, sharpness) -> list:
    """The G columns [N] of `group_weights` (the `Params` leaves `group_colour` [G, 3] and
    `group_sharpness` []), as a softmax written out group by group.

    The [N, G, 3] distance tensor and the reductions over its short axes of the textbook
    form become YNNPACK calls on XLA:CPU that do not fuse (8 ms of a 125 ms step at 201k
    particles); per-group columns keep the whole softmax in one elementwise loop. The
    shift by the largest logit is the usual overflow guard; the result does not depend on
    it, so it carries no gradient (as in `jax.nn.softmax`).
    """
    n_groups, n_channels = group_colour.shape
    logits = [
        -sharpness
        * functools.reduce(
            jnp.add,
            [(colour[:, c] - group_colour[g, c]) ** 2 for c in range(n_channels)],
        )
        for g in range(n_groups)
    ]
    if n_groups == 2:
        return _two_group_weights(logits[0] - logits[1])
    largest = lax.stop_gradient(functools.reduce(jnp.maximum, logits))
    exps = [jnp.exp(logit - largest) for logit in logits]
    total = functools.reduce(jnp.add, exps)
    return [e / total for e in exps]


def _two_group_weights(gap: jnp.ndarray) -> list:
    """[w_0, w_1] of two groups from the logit difference gap = l_0 - l_1 [N]: the softmax
    with one exponential instead of two, e = exp(-|gap|) <= 1, so that neither overflows.

    (Two groups, water and foam, is the thesis' set-up; the per-particle exponentials were
    half of the accelerations' cost, ~1 ms per step at 201k particles.) |gap| is written as
    a select, so the derivative at gap = 0 is the softmax's, 1/4, and not abs's 0.
    """
    ahead = gap >= 0
    e = jnp.exp(jnp.where(ahead, -gap, gap))
    larger = 1.0 / (1.0 + e)
    smaller = e * larger
    return [jnp.where(ahead, larger, smaller), jnp.where(ahead, smaller, larger)]


def group_weights(colour: jnp.ndarray, params: Params) -> jnp.ndarray:
    """[N, G] soft membership of each particle in each colour group (rows sum to one).

    Args:
      colour: [N, 3] RGB in [0, 1].
    """
    columns = _group_weight_columns(colour, params.group_colour, params.group_sharpness)
    return jnp.stack(columns, axis=1)


def accelerations(colour: jnp.ndarray, params: Params, kernels: str = "xla") -> jnp.ndarray:
    """[N, d] acceleration of each particle [m/s^2]: gravity + sum_g w_g a_g.

    The G groups are summed one by one rather than as a [N, G] @ [G, d] product: with G
    and d this small the fused elementwise form is faster on XLA:CPU (6.4 vs 9.5 ms for
    201k particles, experiments/results/performance.md).

    Args:
      colour: [N, 3] RGB in [0, 1].
      kernels: `Config.transfer_kernels`; "native" computes the values with the compiled
        kernel (`native.accelerations`, equal to float rounding; XLA split these few
        operations per particle between its two threads at a cost above their own),
        with this expression's derivative.
    """

    def expression(colour, group_colour, group_accel, gravity, sharpness):
        # Column by column: reverse mode transposes weight[:, None] * a_g into a sum over
        # the short minor axis, a library call that does not fuse (`rows`).
        weights = _group_weight_columns(colour, group_colour, sharpness)
        columns = []
        for k in range(gravity.shape[0]):
            total = gravity[k]
            for g, weight in enumerate(weights):
                total = total + weight * group_accel[g, k]
            columns.append(total)
        return jnp.stack(columns, axis=1)

    operands = (
        colour,
        params.group_colour,
        params.group_accel,
        params.gravity,
        params.group_sharpness,
    )
    with jax.named_scope("forces"):
        if kernels == "native":
            return native.accelerations(*operands, expression)
        return expression(*operands)


def apply_acceleration(
    v: jnp.ndarray, acceleration: jnp.ndarray, alive: jnp.ndarray, dt
) -> jnp.ndarray:
    """v += a dt for live particles, with a from `accelerations` (computed once per step:
    colours do not change between substeps).

    Args:
      v: [N, d] m/s; acceleration: [N, d] m/s^2; alive: [N] bool; dt: [] s.
    """
    with jax.named_scope("forces"):
        return jnp.where(alive[:, None], v + dt * acceleration, v)


def apply_forces(
    v: jnp.ndarray, colour: jnp.ndarray, alive: jnp.ndarray, params: Params, dt
) -> jnp.ndarray:
    """v += a dt for live particles (the thesis' Gas Linear Combination on v and accel).

    Args:
      v: [N, d] m/s; colour: [N, 3]; alive: [N] bool; dt: [] s.
    """
    return apply_acceleration(v, accelerations(colour, params), alive, dt)


def surface_particles(
    x: jnp.ndarray, alive: jnp.ndarray, fluid: jnp.ndarray, solid: jnp.ndarray, config: Config
) -> jnp.ndarray:
    """[N] bool: live particles in a fluid cell whose upper neighbour (along y) is air.

    Args:
      x: [N, d] positions [m]; alive: [N] bool; fluid, solid: [*shape] bool cells.
    """
    pad = [(0, 0)] * config.dim
    pad[UP] = (0, 1)
    above = tuple(slice(1, None) if k == UP else slice(None) for k in range(config.dim))
    # The cell above the top row is the domain wall: not air.
    air_above = jnp.pad(~fluid & ~solid, pad)[above]
    surface = (fluid & air_above).reshape(-1)
    return alive & surface[grid.cell_index(x, config)]


_HASH = (127.1, 311.7, 74.7, 269.5)


def _safe_sqrt(q):
    ok = q > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, q, 1.0)), 0.0)


def value_noise(q: jnp.ndarray) -> jnp.ndarray:
    """Smooth value noise in [-1, 1] at points q [N, m] (lattice units): a pseudo-random value
    per integer lattice node, blended with smoothstep weights (C^1, differentiable in q)."""
    # Column by column ([N] arrays): on the [N, m] array XLA:CPU ran the 2^m corners' sines
    # at ~3x the time (3.5 against 1.1 ms at 25k points in 3D), with the same values.
    m = q.shape[1]
    base = [jnp.floor(q[:, k]) for k in range(m)]
    f = [q[:, k] - base[k] for k in range(m)]
    w = [fk * fk * (3.0 - 2.0 * fk) for fk in f]
    total = 0.0
    for corner in itertools.product((0.0, 1.0), repeat=m):
        seed = sum((base[k] + corner[k]) * _HASH[k] for k in range(m))
        value = 2.0 * jnp.mod(jnp.sin(seed) * 43758.5453, 1.0) - 1.0
        weight = math.prod(w[k] if c else 1.0 - w[k] for k, c in enumerate(corner))
        total = total + weight * jax.lax.stop_gradient(value)
    return total


def liveliness(x: jnp.ndarray, t, params: Params) -> jnp.ndarray:
    """[N] the liveliness pattern in [-1, 1] at positions x [N, d] and time t [s]:

        s = (1 - noise) * mean_h sin(2 pi f h + phase - omega t)
            + noise * value_noise(f h, (omega t + phase) / 2 pi),

    h the horizontal coordinates, f = `liveliness_frequency` [1/m], omega = sqrt(|g| 2 pi f)
    (deep-water waves travel at their own speed), noise = `liveliness_noise` in [0, 1].
    """
    dim = x.shape[1]
    horizontal = [k for k in range(dim) if k != UP]
    f = params.liveliness_frequency
    phase = params.liveliness_phase
    g = _safe_sqrt(jnp.sum(params.gravity * params.gravity))
    omega = _safe_sqrt(g * 2 * jnp.pi * f)
    waves = sum(jnp.sin(2 * jnp.pi * f * x[:, k] + phase - omega * t) for k in horizontal)
    waves = waves / len(horizontal)
    clock = jnp.broadcast_to((omega * t + phase) / (2 * jnp.pi), x[:, :1].shape)
    lattice = jnp.concatenate([f * x[:, horizontal], clock], axis=1)
    noise = params.liveliness_noise
    return (1.0 - noise) * waves + noise * value_noise(lattice)


def _liveliness_kick(params: Params, x, surface, t, dt) -> jnp.ndarray:
    """[N] the vertical velocity change amplitude * s(x, t) * dt on surface particles."""
    kick = params.liveliness_amplitude * liveliness(x, t, params) * dt
    return jnp.where(surface, kick, 0.0)


def _kicked(params: Params, v, x, surface, t, dt) -> jnp.ndarray:
    """[N, d] v with the liveliness kick added to its vertical component."""
    kick = _liveliness_kick(params, x, surface, t, dt)
    # Columns joined, not `v.at[:, UP].add`: reverse mode transposes that scatter into a
    # dynamic-update-slice over all of v, ~0.2 us a particle in a rollout's gradient.
    return jnp.concatenate([v[:, :UP], v[:, UP : UP + 1] + kick[:, None], v[:, UP + 1 :]], axis=1)


def _kicked_at_surface(config: Config, params: Params, v, x, alive, fluid, solid, t, dt):
    """`_kicked` on the particles that `surface_particles` finds."""
    return _kicked(params, v, x, surface_particles(x, alive, fluid, solid, config), t, dt)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _when_lively(kicked, params: Params, v, *args) -> jnp.ndarray:
    # At the default amplitude 0 neither the pattern (ten sines per particle in 3D: 34 ms
    # at 201k particles) nor the surface particles nor the update of v are evaluated; v is
    # returned as it is.
    return lax.cond(
        params.liveliness_amplitude != 0,
        kicked,
        lambda params, v, *args: v,
        params,
        v,
        *args,
    )


@_when_lively.defjvp
def _when_lively_jvp(kicked, primals, tangents):
    # Differentiated, the kick is always evaluated: d kick / d amplitude = s(x, t) dt is
    # not zero at amplitude 0, so an optimisation may switch the force on from "off".
    # There, the kick's other derivatives (by x, frequency, phase, noise, gravity) enter
    # multiplied by the amplitude, so they are exactly 0 and only the tangents of the
    # amplitude and of v are carried: the pattern's own derivative was ~13 % of a 3D
    # rollout's gradient with the force off.
    params, v, *args = primals
    d_params, dv, *_ = tangents

    def every_input():
        return jax.jvp(kicked, primals, tangents)

    def amplitude_and_v():
        # The kick is linear in the amplitude: the kick at amplitude 1 to a v of 0 is its
        # derivative (zero but for the surface particles' vertical component).
        unit = jnp.ones_like(params.liveliness_amplitude)
        unit_kick = kicked(params.replace(liveliness_amplitude=unit), jnp.zeros_like(v), *args)
        return v, dv + d_params.liveliness_amplitude * unit_kick

    return lax.cond(params.liveliness_amplitude != 0, every_input, amplitude_and_v)


def apply_liveliness(
    v: jnp.ndarray, x: jnp.ndarray, surface: jnp.ndarray, t, params: Params, dt
) -> jnp.ndarray:
    """v_y += amplitude * s(x, t) * dt on surface particles (`liveliness`); at the default
    amplitude 0 a no-op that skips evaluating the pattern, while its gradient with respect
    to the amplitude stays exact (s(x, t) dt).

    Args:
      v, x: [N, d]; surface: [N] bool from `surface_particles`; t: [] s; dt: [] s.
    """
    with jax.named_scope("liveliness"):
        t = jnp.asarray(t, x.dtype)
        dt = jnp.asarray(dt, x.dtype)
        return _when_lively(_kicked, params, v, x, surface, t, dt)


def apply_surface_liveliness(
    v: jnp.ndarray,
    x: jnp.ndarray,
    alive: jnp.ndarray,
    fluid: jnp.ndarray,
    solid: jnp.ndarray,
    t,
    params: Params,
    dt,
    config: Config,
) -> jnp.ndarray:
    """`apply_liveliness` on the `surface_particles`, which are only found when the force is
    on: at 201k particles in 3D finding them cost ~1 ms of a step with the force off.

    Args:
      v, x: [N, d]; alive: [N] bool; fluid, solid: [*shape] bool cells; t, dt: [] s.
    """
    with jax.named_scope("liveliness"):
        t = jnp.asarray(t, x.dtype)
        dt = jnp.asarray(dt, x.dtype)
        kicked = functools.partial(_kicked_at_surface, config)
        return _when_lively(kicked, params, v, x, alive, fluid, solid, t, dt)
