"""Rollouts: many steps in one compiled `lax.scan`, with frames and checkpointing.

`rollout(step, state, params, n_steps, every)` runs `n_steps` steps inside one jitted scan
and returns the final state and the states after every `every` steps, stacked along a
leading time axis.

Reverse-mode memory (what `jax.grad` of a rollout keeps alive) is set by `checkpoint`:

- "none": every intermediate of every step is stored — fastest backward, memory grows
  with steps x grid size.
- "step" (default): each step is a `jax.checkpoint` unit; reverse mode stores one state
  per step (plus the step's pressure field, so the recomputation skips the CG solve) and
  recomputes the step's interior while going backward.
- "sqrt": two nested levels (Griewank's revolve in its simplest form): segments of about
  sqrt(n) steps are checkpoint units whose interiors are checkpointed per step, so memory
  grows like sqrt(n) states at the price of one more forward recomputation.

With frames (`every < n_steps`) each frame chunk is a unit: the frame states are outputs
anyway, so memory is about one state per frame plus the within-chunk cost above.
"""

from __future__ import annotations

import math
from functools import partial

import jax
from jax import lax

from jaxflip.config import check_choice, check_int
from jaxflip.projection import PRESSURE_NAME
from jaxflip.state import Params, State, validate_params
from jaxflip.step import StepFn

CHECKPOINT_SCHEMES = ("none", "step", "sqrt")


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
      checkpoint: reverse-mode memory scheme, "step" (default), "sqrt" or "none" (see the
        module docstring).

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
    if checkpoint != "none":
        # Keep the solved pressure as a residual: recomputing a step for its gradient then
        # skips the forward CG solve (the adjoint solve runs anyway).
        policy = jax.checkpoint_policies.save_only_these_names(PRESSURE_NAME)
        step_fn = jax.checkpoint(step_fn, policy=policy)

    def steps(s, length):
        """`length` steps in a scan."""
        if length == 0:
            return s
        return lax.scan(lambda c, _: (step_fn(c, params), None), s, None, length=length)[0]

    advance = steps
    if checkpoint == "sqrt":

        def advance(s, length):
            """`length` steps as ~sqrt(length) checkpointed segments of ~sqrt(length) steps."""
            segment_length = max(1, math.isqrt(length - 1) + 1) if length > 1 else 1
            n_segments, remainder = divmod(length, segment_length)
            segment = jax.checkpoint(lambda c: steps(c, segment_length))
            s = lax.scan(lambda c, _: (segment(c), None), s, None, length=n_segments)[0]
            return steps(s, remainder)

    def chunk(s, _):
        s = advance(s, every)
        return s, s

    if checkpoint == "sqrt":
        chunk = jax.checkpoint(chunk)
    final, frames = lax.scan(chunk, state, None, length=n_steps // every)
    final = advance(final, n_steps % every)
    return final, frames
