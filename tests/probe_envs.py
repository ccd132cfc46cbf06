"""Tiny envs with known answers for the SAC tests (the real env interface, no MJX).

OneStep: a one-step problem. The observation is always 0 (size 1), the action a ∈ [−1, 1], the
reward r(a) = 1 − (a − 0.5)². With terminal=True every step terminates (a bandit: Q*(0, a) = r(a), the
best action 0.5); with terminal=False every step is a time-limit truncation back to the same
observation, so SAC must bootstrap: Q*(0, a) = r(a) + γ V* with V* = 1 / (1 − γ) (α → 0).

Line: a point on a line (obs x, start 0), x' = x + a; reward −|x − 3| before the step; terminated
(goal) when |x' − 3| < 0.5; horizon `horizon`; reward NaN from episode step `nan_from_step` on, if given.

Drift: a point on a line (obs x, start 0), x' = x + a, cost 1 at every step that ends beyond x = 1, and
the episode goes on (ends_on_violation False, as Safety Gym): it only truncates at `horizon`.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from envs_mjx.base import Env


class OneStep(Env):
    observation_size = 1
    observation_scale = (1.0,)
    action_size = 1
    horizon = 1

    def __init__(self, terminal: bool):
        self.name = f"one_step_{'terminal' if terminal else 'truncated'}"
        self.terminal = terminal
        self.action_low = -np.ones(1, np.float32)
        self.action_high = np.ones(1, np.float32)

    def default_params(self):
        return {}

    def observation(self, state):
        # qpos = (observation, last action): the outcome needs the action, the agent sees only 0.
        return state.qpos[:1].astype(jnp.float32)

    def _reset_qpos(self, key, params):
        return jnp.zeros((2,), jnp.float32)

    def _physics(self, key, qpos, action, params):
        return jnp.concatenate([jnp.zeros((1,), jnp.float32), action.astype(jnp.float32)])

    def _outcome(self, qpos, next_qpos):
        return {
            "reward": 1.0 - (next_qpos[1] - 0.5) ** 2,
            "cost": jnp.zeros((), jnp.float32),
            "goal": jnp.asarray(self.terminal),
            "out_of_range": jnp.zeros((), bool),
        }


class Line(Env):
    observation_size = 1
    observation_scale = (3.0,)
    action_size = 1

    def __init__(self, horizon: int = 10, nan_from_step: int | None = None):
        self.name = "line"
        self.horizon = horizon
        self.nan_from_step = nan_from_step
        self.action_low = -np.ones(1, np.float32)
        self.action_high = np.ones(1, np.float32)

    def default_params(self):
        return {}

    def observation(self, state):
        return state.qpos[:1].astype(jnp.float32)

    def _reset_qpos(self, key, params):
        # qpos = (x, episode step) so the outcome can tell the step.
        return jnp.zeros((2,), jnp.float32)

    def _physics(self, key, qpos, action, params):
        return jnp.stack([qpos[0] + action[0], qpos[1] + 1.0])

    def _outcome(self, qpos, next_qpos):
        reward = -jnp.abs(qpos[0] - 3.0)
        if self.nan_from_step is not None:
            reward = jnp.where(next_qpos[1] >= self.nan_from_step, jnp.nan, reward)
        return {
            "reward": reward,
            "cost": jnp.zeros((), jnp.float32),
            "goal": jnp.abs(next_qpos[0] - 3.0) < 0.5,
            "out_of_range": jnp.zeros((), bool),
        }


class Drift(Env):
    observation_size = 1
    observation_scale = (1.0,)
    action_size = 1
    ends_on_violation = False

    def __init__(self, horizon: int = 20):
        self.name = "drift"
        self.horizon = horizon
        self.action_low = -np.ones(1, np.float32)
        self.action_high = np.ones(1, np.float32)

    def default_params(self):
        return {}

    def _reset_qpos(self, key, params):
        return jnp.zeros((1,), jnp.float32)

    def _physics(self, key, qpos, action, params):
        return qpos + action

    def _outcome(self, qpos, next_qpos):
        return {
            "reward": jnp.zeros((), jnp.float32),
            "cost": (next_qpos[0] > 1.0).astype(jnp.float32),
            "goal": jnp.zeros((), bool),
            "out_of_range": jnp.zeros((), bool),
        }
