"""Rollouts: many steps in one compiled `lax.scan`, with frames and checkpointing.

`rollout(step, state, params, n_steps, every)` runs `n_steps` steps inside one jitted scan
and returns the final state and the states after every `every` steps, stacked along a
leading time axis. With `checkpoint="step"` (default) each step is wrapped in
`jax.checkpoint`, so reverse mode stores one state per step instead of every intermediate
of every step.
"""

from __future__ import annotations

from functools import partial

import jax
from jax import lax

from jaxflip.config import check_choice, check_int
from jaxflip.state import Params, State, validate_params
from jaxflip.step import StepFn

CHECKPOINT_SCHEMES = ("none", "step")


def rollout(
    step: StepFn,
    state: State,
    params: Params,
    n_steps: int,
    every: int = 1,
    *,
    checkpoint: str = "step",
) -> tuple[State, State]:
    """Run `n_steps` steps of `step` from `state`.

    Args:
      step: from `make_step(config)`.
      state: initial `State`; params: `Params` (validated here when concrete).
      n_steps: number of steps (>= 1), each advancing `step.config.dt`.
      every: record a frame every `every` steps (1 <= every <= n_steps).
      checkpoint: "step" (rematerialise each step in reverse mode) or "none".

    Returns:
      final: the state after `n_steps` steps.
      frames: `State` whose leaves have a leading axis of length `n_steps // every`;
        frame k is the state after `(k + 1) * every` steps (the initial state is not
        included; `frames.t` holds the times).
    """
    if not isinstance(step, StepFn):
        raise ValueError(f"step must come from jaxflip.make_step, got {type(step).__name__}")
    n_steps = check_int("n_steps", n_steps, low=1)
    every = check_int("every", every, low=1, high=n_steps)
    check_choice("checkpoint", checkpoint, CHECKPOINT_SCHEMES)
    validate_params(params, step.config.dim)
    return _rollout(step, state, params, n_steps, every, checkpoint)


@partial(jax.jit, static_argnames=("step", "n_steps", "every", "checkpoint"))
def _rollout(step, state, params, n_steps, every, checkpoint):
    step_fn = step._jitted
    if checkpoint == "step":
        step_fn = jax.checkpoint(step_fn)

    def one(s, _):
        return step_fn(s, params), None

    def chunk(s, _):
        s, _ = lax.scan(one, s, None, length=every)
        return s, s

    final, frames = lax.scan(chunk, state, None, length=n_steps // every)
    remainder = n_steps % every
    if remainder:
        final, _ = lax.scan(one, final, None, length=remainder)
    return final, frames
