"""envs_mjx: batched MuJoCo MJX tabletop manipulation tasks with a pure-JAX RGB-D camera.

    import envs_mjx
    env = envs_mjx.make("point_reach")              # any name in envs_mjx.ALL_TASKS
    state = env.reset(jax.random.key(0))
    state = env.step(state, action)                 # action: f32 [env.action_size]

The API (`State`, `Env`, `MjxEnv`) is in `envs_mjx.env`, wrappers in `envs_mjx.wrappers`.
Importing this package registers every environment.
"""

from envs_mjx import (
    tasks,  # noqa: F401  (registers the scene task suites, e.g. calvin/<task>)
    trivial,  # noqa: F401  (registers point_reach, point_reach_pixels, mjx_boxes)
)
from envs_mjx.env import Env, MjxEnv, MjxEnvConfig, State
from envs_mjx.registry import ALL_TASKS, UnknownEnvError, make, register

__all__ = [
    "ALL_TASKS",
    "Env",
    "MjxEnv",
    "MjxEnvConfig",
    "State",
    "UnknownEnvError",
    "make",
    "register",
]
