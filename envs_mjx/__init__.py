"""Pure-functional MJX environments for TAS-RL: nav1, nav2 and maze (SPEC §2).

    env = envs_mjx.make("nav1")
    params = env.default_params()
    obs, state = env.reset(key, params)
    obs, state, reward, cost, terminated, truncated, info = env.step(key, state, action, params)
"""

from envs_mjx.base import (AutoReset, Env, EnvState, EpisodeStats, ExploringStarts, Transition, episode_stats, fork,
                           rollout)


def _nav1():
    from envs_mjx.navigation import make_nav1

    return make_nav1()


def _nav2():
    from envs_mjx.navigation import make_nav2

    return make_nav2()


def _maze():
    from envs_mjx.maze import make_maze

    return make_maze()


_REGISTRY = {"nav1": _nav1, "nav2": _nav2, "maze": _maze}
ENV_NAMES = tuple(_REGISTRY)
_CACHE: dict = {}


def make(name: str) -> Env:
    """The env called `name` (one of ENV_NAMES). Envs are stateless, so one instance is shared."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown env {name!r}; choose one of {', '.join(ENV_NAMES)}")
    if name not in _CACHE:
        _CACHE[name] = _REGISTRY[name]()
    return _CACHE[name]


__all__ = [
    "AutoReset", "Env", "EnvState", "EpisodeStats", "ExploringStarts", "Transition", "ENV_NAMES",
    "episode_stats", "fork", "make", "rollout",
]
