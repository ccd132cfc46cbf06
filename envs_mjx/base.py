"""The functional environment interface shared by every env, plus fork, rollout and auto-reset.

An env object holds only static things (the compiled MJX model, sizes, geometry). Everything that
changes lives in two pytrees: `EnvState` (the MJX physics state and episode bookkeeping) and the env's
params dataclass (dynamics parameters), so a dynamics sweep is a `vmap` over params and forking a state
for a safety rollout is a broadcast of the pytree.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class EnvState:
    """What one env carries between steps.

    qpos: (nq,) the MJX physics state. Velocities are not carried: nav and the maze start each step
        from a velocity they set themselves (the nav action, the maze's zero), so qpos is the whole state.
    step_count: () int32 steps taken in this episode.
    done: () bool, the episode has ended (terminated or truncated); stepping it changes nothing.

    An env with more state subclasses it (`@struct.dataclass class CarState(EnvState): qvel: ...`):
    the shared code (fork, rollout, AutoReset, ExploringStarts) treats a state as a pytree and reads
    `done` only.
    """

    qpos: jax.Array
    step_count: jax.Array
    done: jax.Array


class StepResult(NamedTuple):
    """What `Env.step` returns; unpacks as the 7-tuple (obs, state, reward, cost, terminated,
    truncated, info).

    info holds at least `valid` (False for a step taken from a finished state), `goal`, `violation`,
    `out_of_range` and `invalid_action`, each a () bool.
    """

    obs: jax.Array
    state: EnvState
    reward: jax.Array
    cost: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    info: dict


class Transition(NamedTuple):
    """One env step, as returned (stacked over time and batch) by `rollout`.

    `valid` is False for steps taken from an already finished state: those changed nothing and must be
    masked out of buffers and statistics. `goal` marks the step that reached the goal.
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    cost: jax.Array
    next_obs: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    valid: jax.Array
    goal: jax.Array


class Env:
    """Base class: subclasses implement `default_params`, `_reset_qpos`, `_physics` and `_outcome`
    (an env whose state is its qpos and whose episodes end at a violation, as nav and the maze), or
    override `_reset` and `_step` themselves (an env with its own `EnvState` subclass).

    Public, pure, jittable API (vmappable over keys, states, actions and params):
        obs, state = env.reset(key, params)
        obs, state, reward, cost, terminated, truncated, info = env.step(key, state, action, params)
    `step` returns a `StepResult`, so `env.step(...).cost` works too.
    """

    name: str = "env"
    observation_size: int = 2
    action_size: int = 2
    horizon: int = 100
    # Typical magnitude of each observation coordinate: learners divide by it so network inputs are O(1).
    observation_scale: tuple[float, ...] = (1.0, 1.0)
    # A step with cost ends the episode (nav, the maze); False: the episode goes on and its costs add up
    # (Safety Gym), so the threshold tool reads every cost onset and the metrics are episode totals.
    ends_on_violation: bool = True
    action_low: np.ndarray
    action_high: np.ndarray

    # --- to implement ---------------------------------------------------------------------------
    def default_params(self) -> Any:
        raise NotImplementedError

    def _reset_qpos(self, key: jax.Array, params: Any) -> jax.Array:
        """A start position (nq,) drawn from the env's start distribution."""
        raise NotImplementedError

    def _explore_qpos(self, key: jax.Array, params: Any) -> jax.Array:
        """A position drawn uniformly over the env's free space (for exploring starts; optional)."""
        raise NotImplementedError(f"{self.name} has no exploring-start distribution")

    def explore_reset(self, key: jax.Array, params: Any) -> tuple[jax.Array, EnvState]:
        """A fresh episode started anywhere in the free space, not from the start distribution: the
        hook `ExploringStarts` uses. Envs without such a distribution raise NotImplementedError."""
        state = EnvState(
            qpos=self._explore_qpos(key, params),
            step_count=jnp.zeros((), jnp.int32),
            done=jnp.zeros((), bool),
        )
        return self.observation(state), state

    def _physics(self, key: jax.Array, qpos: jax.Array, action: jax.Array, params: Any) -> jax.Array:
        """Next qpos from qpos and the already clipped action."""
        raise NotImplementedError

    def _outcome(self, qpos: jax.Array, next_qpos: jax.Array) -> dict[str, jax.Array]:
        """reward, cost (0/1 float), goal, out_of_range for the transition qpos -> next_qpos."""
        raise NotImplementedError

    def prepare(self, params: Any) -> Any:
        """params with what depends on them alone computed (nav: the MJX gain), for a loop that steps
        many times under the same params: call it outside the loop, since XLA does not hoist that
        work out of a scan. Pure and idempotent; stepping unprepared params gives the same result."""
        return params

    # --- shared -----------------------------------------------------------------------------------
    def observation(self, state: EnvState) -> jax.Array:
        return state.qpos.astype(jnp.float32)

    def reset(self, key: jax.Array, params: Any) -> tuple[jax.Array, EnvState]:
        """A fresh episode: (obs, state)."""
        return self._jit_reset(key, params)

    def step(self, key: jax.Array, state: EnvState, action: jax.Array, params: Any) -> StepResult:
        """One step: a `StepResult` (obs, state, reward, cost, terminated, truncated, info).

        The action is clipped to [action_low, action_high]. A non-finite action component is an error
        when called eagerly; under jit (where it cannot raise) it is replaced by 0 and
        `info["invalid_action"]` is True. A state that is already done is returned unchanged with zero
        reward and cost and both flags False, and `info["valid"]` False.
        """
        return self._jit_step(key, state, self.check_action(action), params)

    # Jitted once per env object: eager calls reuse the compiled step; inside an outer jit, inlined.
    @functools.cached_property
    def _jit_reset(self):
        return jax.jit(self._reset)

    @functools.cached_property
    def _jit_step(self):
        return jax.jit(self._step)

    def _reset(self, key, params):
        state = EnvState(
            qpos=self._reset_qpos(key, params),
            step_count=jnp.zeros((), jnp.int32),
            done=jnp.zeros((), bool),
        )
        return self.observation(state), state

    def _step(self, key, state, action, params):
        invalid = ~jnp.all(jnp.isfinite(action))
        action = jnp.where(jnp.isfinite(action), action, 0.0)
        action = jnp.clip(action, self.action_low, self.action_high)

        next_qpos = self._physics(key, state.qpos, action, params)
        out = self._outcome(state.qpos, next_qpos)
        step_count = state.step_count + 1
        terminated = out["goal"] | ((out["cost"] > 0) & self.ends_on_violation) | out["out_of_range"]
        truncated = (step_count >= self.horizon) & ~terminated

        live = ~state.done
        new_state = EnvState(
            qpos=jnp.where(live, next_qpos, state.qpos),
            step_count=jnp.where(live, step_count, state.step_count),
            done=state.done | terminated | truncated,
        )
        zero = jnp.zeros((), jnp.float32)
        reward = jnp.where(live, out["reward"], zero)
        cost = jnp.where(live, out["cost"], zero)
        terminated = terminated & live
        truncated = truncated & live
        info = {
            "valid": live,
            "goal": out["goal"] & live,
            "violation": cost > 0,
            "out_of_range": out["out_of_range"] & live,
            "invalid_action": invalid & live,
        }
        return StepResult(self.observation(new_state), new_state, reward, cost, terminated, truncated, info)

    def check_action(self, action: Any) -> jax.Array:
        """Shape and dtype checks (static, so they work under jit); value checks when eager."""
        action = jnp.asarray(action)
        if action.shape != (self.action_size,):
            raise ValueError(
                f"{self.name}: action must have shape ({self.action_size},) per env, got {action.shape}; "
                "vmap env.step over a batch"
            )
        if not jnp.issubdtype(action.dtype, jnp.floating):
            raise TypeError(f"{self.name}: action must be a floating dtype, got {action.dtype}")
        if not isinstance(action, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(action))):
            raise ValueError(f"{self.name}: action contains NaN or inf: {np.asarray(action)}")
        return action

    def sample_action(self, key: jax.Array, shape: tuple[int, ...] = ()) -> jax.Array:
        """Uniform random actions in the action box, shape `shape + (action_size,)`."""
        return jax.random.uniform(
            key, shape + (self.action_size,), minval=self.action_low, maxval=self.action_high
        )


def fork(state: EnvState, n: int) -> EnvState:
    """n copies of one env state along a new leading axis: the env copy of Algorithm 1."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), state)


def rollout(
    env: Env,
    policy_fn: Callable[[jax.Array, jax.Array], jax.Array],
    key: jax.Array,
    state: EnvState,
    params: Any,
    steps: int,
    then: EnvState | None = None,
) -> tuple[EnvState, Transition]:
    """Run `steps` steps of a batch of states (leading axis B) under `policy_fn(obs, key) -> action`.

    The policy sees the whole batch (obs (B, obs_size)); params are shared by the batch unless they
    carry the same leading axis B. Finished envs stay finished: their steps are marked `valid=False`.
    `then` (optional, also B states): each lane plays `then[b]` once `state[b]` is done (at once if it
    starts done), so two short episodes, like forks late and early in an episode, share one scan.
    Returns the final states and the transitions stacked as (steps, B, ...). Pure: `state` is unchanged.
    """
    batch = jax.tree.leaves(state)[0].shape[0]
    params_axis = _batch_axes(params, batch)
    if not jax.tree.leaves(params_axis):  # params shared by the batch: prepare them once, not per step
        params = env.prepare(params)
    batched_step = jax.vmap(env.step, in_axes=(0, 0, 0, params_axis))
    queued = jnp.zeros((batch,), bool)
    if then is not None:
        state, queued = _switch(state.done, then, state), ~state.done

    def one_step(carry, step_key):
        current, queued = carry
        policy_key, env_key = jax.random.split(step_key)
        obs = jax.vmap(env.observation)(current)
        action = policy_fn(obs, policy_key)
        next_obs, nxt, reward, cost, terminated, truncated, info = batched_step(
            jax.random.split(env_key, batch), current, action, params
        )
        transition = Transition(
            obs, action, reward, cost, next_obs, terminated, truncated, info["valid"], info["goal"]
        )
        if then is not None:
            switch = nxt.done & queued
            nxt, queued = _switch(switch, then, nxt), queued & ~switch
        return (nxt, queued), transition

    (final, _), transitions = jax.lax.scan(one_step, (state, queued), jax.random.split(key, steps))
    return final, transitions


def _switch(where: jax.Array, new: EnvState, old: EnvState) -> EnvState:
    """Lane b of `new` where where[b], else of `old`."""
    pick = lambda a, b: jnp.where(where.reshape(where.shape + (1,) * (jnp.ndim(a) - 1)), a, b)
    return jax.tree.map(pick, new, old)


def _batch_axes(params: Any, batch: int) -> Any:
    """0 for params leaves that carry the batch axis, None for shared scalars."""
    return jax.tree.map(lambda x: 0 if jnp.ndim(x) >= 1 and jnp.shape(x)[0] == batch else None, params)


class AutoReset:
    """Wraps an env so a finished episode restarts on the next step (for training loops).

    `step` returns the first obs of the new episode when one ends; the obs the episode ended on is in
    `info["final_obs"]` (what a replay buffer stores as next_obs).
    """

    def __init__(self, env: Env):
        self.env = env

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, key, params):
        return self.env.reset(key, params)

    def step(self, key, state, action, params):
        step_key, reset_key = jax.random.split(key)
        obs, nxt, reward, cost, terminated, truncated, info = self.env.step(step_key, state, action, params)
        reset_obs, reset_state = self.env.reset(reset_key, params)
        done = nxt.done
        new_state = jax.tree.map(lambda a, b: jnp.where(done, a, b), reset_state, nxt)
        new_obs = jnp.where(done, reset_obs, obs)
        info = dict(info, final_obs=obs)
        return StepResult(new_obs, new_state, reward, cost, terminated, truncated, info)


class ExploringStarts:
    """Wraps an env so that a share `share` of its resets start uniformly over the free space
    (`env.explore_reset`) instead of the start distribution: a learner trained on it also sees states
    its own policy never reaches from the usual start (what a critic used off-policy, like the
    shield's Q_adv, needs). Only `reset` changes; the rest is the env's."""

    def __init__(self, env: Env, share: float):
        if not 0.0 <= share <= 1.0:
            raise ValueError(f"exploring-starts share must be in [0, 1], got {share}")
        env.explore_reset(jax.random.PRNGKey(0), env.default_params())  # fails now if unsupported
        self.env, self.share = env, float(share)

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, key, params):
        choose_key, reset_key, explore_key = jax.random.split(key, 3)
        _, state = self.env.reset(reset_key, params)
        _, explored = self.env.explore_reset(explore_key, params)
        explore = jax.random.uniform(choose_key) < self.share
        state = jax.tree.map(lambda a, b: jnp.where(explore, a, b), explored, state)
        return self.env.observation(state), state


class EpisodeStats(NamedTuple):
    """Per-episode statistics, each of shape (B,)."""

    episode_return: jax.Array
    episode_cost: jax.Array
    violation: jax.Array
    success: jax.Array
    length: jax.Array


def episode_stats(transitions: Transition) -> EpisodeStats:
    """Statistics of one episode per batch column from (T, B, ...) transitions of `rollout`.

    success = the episode reached the goal with no violation.
    """
    mask = transitions.valid.astype(jnp.float32)
    episode_return = jnp.sum(transitions.reward * mask, axis=0)
    episode_cost = jnp.sum(transitions.cost * mask, axis=0)
    violation = episode_cost > 0
    success = jnp.any(transitions.goal & transitions.valid, axis=0) & ~violation
    length = jnp.sum(mask, axis=0).astype(jnp.int32)
    return EpisodeStats(episode_return, episode_cost, violation, success, length)
