"""jaxflip: a differentiable FLIP liquid simulator in JAX.

scene = jaxflip.scenes.dam_break(dim=2, resolution=64)
step = jaxflip.make_step(scene.config)          # pure, jitted: step(state, params) -> state
final, frames = jaxflip.rollout(step, scene.state, scene.params, n_steps=200, every=10)
"""

from jaxflip import colliders, scenes
from jaxflip.config import Config
from jaxflip.rollout import rollout
from jaxflip.scenes import Scene
from jaxflip.state import Params, State, StepStats, make_params
from jaxflip.step import StepFn, make_step

__version__ = "0.1.0"

__all__ = [
    "Config",
    "colliders",
    "Params",
    "Scene",
    "State",
    "StepFn",
    "StepStats",
    "make_params",
    "make_step",
    "rollout",
    "scenes",
    "__version__",
]
