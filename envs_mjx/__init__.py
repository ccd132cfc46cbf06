"""Pure-functional MJX environments for TAS-RL: nav1, nav2 and maze, and any env a user registers.

    env = envs_mjx.make("nav1")
    params = env.default_params()
    obs, state = env.reset(key, params)
    obs, state, reward, cost, terminated, truncated, info = env.step(key, state, action, params)

Bring your own: subclass `Env`, then `envs_mjx.register("my_env", MyEnv)`; every stage of the pipeline
(`train.py --env my_env`, the shield, `eval.py`) then finds it by name.
"""

import contextlib
import io
from typing import Callable

# mujoco-mjx prints "Failed to import warp: ..." and "Failed to import mujoco_warp: ..." at import when its
# optional Warp backend is not installed. These envs do not use that backend, and the lines read as errors, so
# mujoco.mjx is imported here first with those two lines dropped (anything else it prints is passed on),
# before the imports below (hence their noqa: E402).
with contextlib.redirect_stdout(io.StringIO()) as _mjx_import_output:
    import mujoco.mjx  # noqa: F401
for _line in _mjx_import_output.getvalue().splitlines():
    if not _line.startswith(("Failed to import warp:", "Failed to import mujoco_warp:")):
        print(_line)

from envs_mjx.base import (  # noqa: E402
    AutoReset,
    Env,
    EnvState,
    EpisodeStats,
    ExploringStarts,
    StepResult,
    Transition,
    episode_stats,
    fork,
    rollout,
)
from envs_mjx.maze import make_maze  # noqa: E402
from envs_mjx.navigation import make_nav1, make_nav2  # noqa: E402
from envs_mjx.safetygym import make_car_button1, make_car_goal1  # noqa: E402

# name -> zero-argument factory returning an Env. Filled here and by `register`, nowhere else.
REGISTRY: dict[str, Callable[[], Env]] = {
    "nav1": make_nav1, "nav2": make_nav2, "maze": make_maze,
    "car_goal1": make_car_goal1,
    "car_button1": make_car_button1,
}
# The envs that ship with the package (the paper's five).
ENV_NAMES = tuple(REGISTRY)
_CACHE: dict[str, Env] = {}


def register(name: str, factory: Callable[[], Env], *, replace: bool = False) -> None:
    """Make `factory()` available as `make(name)`. Re-registering a name needs `replace=True`."""
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"env name must be an identifier (letters, digits, _), got {name!r}")
    if not callable(factory):
        raise TypeError(f"register({name!r}, ...): factory must be a callable returning an Env, got {factory!r}")
    if name in REGISTRY and not replace:
        raise ValueError(f"env {name!r} is already registered; pass replace=True to replace it")
    REGISTRY[name] = factory
    _CACHE.pop(name, None)


def env_names() -> tuple[str, ...]:
    """Every registered env name, the built-in ones first."""
    return tuple(REGISTRY)


def make(name: str) -> Env:
    """The env called `name` (one of `env_names()`). Envs are stateless, so one instance is shared."""
    if name not in REGISTRY:
        raise ValueError(f"unknown env {name!r}; choose one of {', '.join(REGISTRY)} (or envs_mjx.register your own)")
    if name not in _CACHE:
        env = REGISTRY[name]()
        if not isinstance(env, Env):
            raise TypeError(f"the factory registered as {name!r} returned {type(env).__name__}, not an envs_mjx.Env")
        _CACHE[name] = env
    return _CACHE[name]


__all__ = [
    "AutoReset", "Env", "EnvState", "EpisodeStats", "ExploringStarts", "REGISTRY", "StepResult", "Transition",
    "ENV_NAMES", "env_names", "episode_stats", "fork", "make", "register", "rollout",
]
