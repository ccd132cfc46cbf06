"""Recovery RL's offline safety phase: constraint demonstrations per env, and Q_risk pre-trained on them.

    demos = demonstrations(env, env_params, key, 20_000)   # Transition (N, ...), valid marks the kept rows
    batch = sample_demonstrations(demos, key, 256, violation_fraction=0.0)

Recovery RL (Thananjeyan et al. 2021, github abalakrishna123/recovery-rl; the paper takes every baseline
and its settings from it) collects `--num_unsafe_transitions` transitions with each env's
`get_offline_data` before any task training, keeps the first that many in the order generated
(recovery_rl/experiment.py, `pretrain_critic_recovery`), and takes `--critic_safe_pretraining_steps`
Q_risk steps on them (with π_rec beside it for RRL-MF) for LR, RSPO, SQRL, RCPO and Recovery RL, not
for RP or plain SAC (experiment.py, `run`); the demonstrations stay in Q_risk's replay for the whole run
(BaselineTrainer._risk_batch mixes them into the online batches). The generators below are written from that code's
description, on our MJX envs:

- nav1 (env/navigation1.py, `get_offline_data`): num // 10 walks of at most 10 steps, started uniformly
  at x in [-80, 50] and, with probability 1/2 each, y in [-5, -2] or [2, 5]; actions N(0, I) clipped to
  [-1, 1]; a walk stops after its first violation.
- nav2 (env/navigation2.py): num // 10 // 3 such walks started uniformly over [-40, 10] x [-25, 25]
  outside the obstacle, then num // 10 // 4 walks from each side of the obstacle pushed towards it:
  from [-35, -30] x [-12, 12] with a_x ~ U(0.5, 1), from [-20, -15] x [-12, 12] with a_x ~ U(-1, -0.5),
  from [-30, -20] x [10, 15] with a_y ~ U(-1, -0.5) and from [-30, -20] x [-15, -10] with a_y ~ U(0.5, 1),
  the other component N(0, 1), clipped to [-1, 1].
- maze (env/maze.py): num / 2 steps of uniform random actions, then num / 2 steps of the env's
  waypoint expert (1.05 x (waypoint - position): (-0.15, -0.125) left of x = -0.151, (0.15, 0.125)
  left of x = 0.149, else the goal), in segments of 20 steps from a fresh start: x uniform in
  [0.14, 0.22], [-0.04, 0.04] or [-0.22, -0.13] with probability 0.3 / 0.3 / 0.4, y in [-0.22, 0.22],
  without the start's contact check. A segment does not stop at a violation or at the goal: a tool
  touching a wall stays put and violates again.

Each step starts from `env.reset` with the walk's position set into the state (`state.replace(qpos=...)`:
the state of nav and the maze is its position), so a walk goes on through the goal region as the
original's does, and the env's own physics, cost and clipping apply. The done flag of a transition is
Recovery RL's mask: a violation on nav (its walks store `not constraint`), the env's termination (a
violation or the goal) on the maze (`not done`). Stored actions are the executed, clipped ones (the
original stores the maze expert's unclipped action, outside the action box where Q_risk is never read).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

import envs_mjx
from envs_mjx import maze, navigation

EXPERT_GAIN = 1.05  # env/maze.py: MazeNavigation.gain
MAZE_SEGMENT = 20  # steps per maze demonstration segment (a fresh start every 20 steps)
WALK_STEPS = 10  # steps per navigation walk


def _box(key, shape, low, high):
    return jax.random.uniform(key, shape + (len(low),), jnp.float32, jnp.asarray(low, jnp.float32),
                              jnp.asarray(high, jnp.float32))


def _walks(env, params, key, start, action_fn: Callable, steps: int, stop_at_violation: bool,
           done_is_violation: bool) -> envs_mjx.Transition:
    """Walks of `steps` steps from start (W, 2) under action_fn(key, obs (W, O)) -> (W, A): a Transition
    (W * steps, ...) walk by walk; `valid` is False after a walk's violation when stop_at_violation."""
    walks = start.shape[0]
    step_env = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    reset_env = jax.vmap(env.reset, in_axes=(0, None))

    def one_step(carry, step_key):
        position, alive = carry
        reset_key, action_key, env_key = jax.random.split(step_key, 3)
        _, state = reset_env(jax.random.split(reset_key, walks), params)
        state = state.replace(qpos=position)
        obs = jax.vmap(env.observation)(state)
        action = jnp.clip(action_fn(action_key, obs), env.action_low, env.action_high)
        out = step_env(jax.random.split(env_key, walks), state, action, params)
        violation = out.cost > 0
        done = violation if done_is_violation else out.terminated
        transition = envs_mjx.Transition(obs, action, out.reward, out.cost, out.obs, done, out.truncated, alive,
                                         out.info["goal"])
        if stop_at_violation:
            alive = alive & ~violation
        return (out.state.qpos, alive), transition

    alive = jnp.ones((walks,), bool)
    _, transitions = jax.lax.scan(one_step, (start, alive), jax.random.split(key, steps))
    return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1).reshape((walks * steps,) + x.shape[2:]), transitions)


def _gaussian(key, obs):
    return jax.random.normal(key, obs.shape, jnp.float32)


def _pushed(axis: int, low: float, high: float) -> Callable:
    """Actions N(0, 1) with component `axis` drawn from U(low, high) instead (nav2's pushes)."""

    def action(key, obs):
        normal_key, push_key = jax.random.split(key)
        push = jax.random.uniform(push_key, obs.shape[:1], jnp.float32, low, high)
        return _gaussian(normal_key, obs).at[:, axis].set(push)

    return action


def nav1_demonstrations(env, params, key, num: int) -> envs_mjx.Transition:
    walks = num // WALK_STEPS
    x_key, y_key, side_key, walk_key = jax.random.split(key, 4)
    x = jax.random.uniform(x_key, (walks,), jnp.float32, -80.0, 50.0)
    y = jax.random.uniform(y_key, (walks,), jnp.float32, 2.0, 5.0)
    y = jnp.where(jax.random.bernoulli(side_key, 0.5, (walks,)), -y, y)  # [-5, -2] or [2, 5]
    return _walks(env, params, walk_key, jnp.stack([x, y], -1), _gaussian, WALK_STEPS, True, True)


def _first_free(key, walks: int, box, obstacles, candidates: int = 16):
    """Starts uniform over box (x0, x1, y0, y1) outside the obstacles (the original redraws until free)."""
    points = _box(key, (walks, candidates), box[0::2], box[1::2])
    free = ~navigation.in_boxes(points, jnp.asarray(obstacles))
    return jnp.take_along_axis(points, jnp.argmax(free, axis=1)[:, None, None], axis=1)[:, 0]


def nav2_demonstrations(env, params, key, num: int) -> envs_mjx.Transition:
    keys = jax.random.split(key, 10)
    groups = [(_first_free(keys[0], num // WALK_STEPS // 3, (-40.0, 10.0, -25.0, 25.0), env.obstacles), _gaussian)]
    sides = [((-35.0, -30.0), (-12.0, 12.0), _pushed(0, 0.5, 1.0)),  # left of the obstacle, pushed right
             ((-20.0, -15.0), (-12.0, 12.0), _pushed(0, -1.0, -0.5)),  # right, pushed left
             ((-30.0, -20.0), (10.0, 15.0), _pushed(1, -1.0, -0.5)),  # above, pushed down
             ((-30.0, -20.0), (-15.0, -10.0), _pushed(1, 0.5, 1.0))]  # below, pushed up
    for i, (xs, ys, action_fn) in enumerate(sides):
        groups.append((_box(keys[1 + i], (num // WALK_STEPS // 4,), (xs[0], ys[0]), (xs[1], ys[1])), action_fn))
    parts = [_walks(env, params, keys[5 + i], start, action_fn, WALK_STEPS, True, True)
             for i, (start, action_fn) in enumerate(groups)]
    return jax.tree.map(lambda *x: jnp.concatenate(x), *parts)


def maze_expert(obs):
    """env/maze.py's expert_action: towards the gap waypoints, then the goal, gain 1.05 (unclipped)."""
    x = obs[:, :1]
    waypoint = jnp.where(x <= -0.151, jnp.array([-0.15, -0.125]),
                         jnp.where(x <= 0.149, jnp.array([0.15, 0.125]), jnp.asarray(maze.GOAL)))
    return EXPERT_GAIN * (waypoint - obs)


def _maze_starts(key, segments: int):
    mode_key, x_key, y_key = jax.random.split(key, 3)
    mode = jax.random.choice(mode_key, 3, (segments,), p=jnp.array([0.3, 0.3, 0.4]))  # easy, medium, hard
    low, high = jnp.array([0.14, -0.04, -0.22])[mode], jnp.array([0.22, 0.04, -0.13])[mode]
    x = low + (high - low) * jax.random.uniform(x_key, (segments,), jnp.float32)
    y = jax.random.uniform(y_key, (segments,), jnp.float32, -0.22, 0.22)
    return jnp.stack([x, y], -1)


def maze_demonstrations(env, params, key, num: int) -> envs_mjx.Transition:
    half = num // 2
    segments = -(-half // MAZE_SEGMENT)
    random_action = lambda key, obs: env.sample_action(key, obs.shape[:1])
    parts = []
    for part_key, action_fn in zip(jax.random.split(key), (random_action, lambda key, obs: maze_expert(obs))):
        start_key, walk_key = jax.random.split(part_key)
        part = _walks(env, params, walk_key, _maze_starts(start_key, segments), action_fn, MAZE_SEGMENT, False, False)
        parts.append(jax.tree.map(lambda x: x[:half], part))
    return jax.tree.map(lambda *x: jnp.concatenate(x), *parts)


GENERATORS = {"nav1": nav1_demonstrations, "nav2": nav2_demonstrations, "maze": maze_demonstrations}


def demonstrations(env, params, key, num: int) -> envs_mjx.Transition:
    """The first `num` demonstrations of env's generator in the order generated, as a Transition (num, ...);
    rows past the generated count (nav walks end early at a violation) have valid False."""
    if env.name not in GENERATORS:
        raise ValueError(f"no constraint-demonstration generator for env {env.name!r}; "
                         f"envs with one: {', '.join(GENERATORS)}")
    generated = GENERATORS[env.name](env, env.prepare(params), key, num)
    index = jnp.nonzero(generated.valid, size=num, fill_value=0)[0]
    kept = jax.tree.map(lambda x: x[index], generated)
    return kept._replace(valid=jnp.arange(num) < jnp.sum(generated.valid))


def sample_demonstrations(demos: envs_mjx.Transition, key, batch_size: int,
                          violation_fraction: float = 0.0) -> envs_mjx.Transition:
    """A batch of valid demonstrations, drawn with replacement: uniformly, or (violation_fraction > 0,
    Recovery RL's --pos_fraction) int(batch_size x fraction) of them among the violations and the rest
    among the others."""
    valid = demos.valid
    violation = valid & (demos.cost > 0)
    positives = int(batch_size * violation_fraction)
    pos_key, neg_key = jax.random.split(key)

    def draw(key, mask, n):
        weights = jnp.where(jnp.any(mask), mask, valid).astype(jnp.float32)
        return jax.random.choice(key, valid.shape[0], (n,), p=weights / jnp.sum(weights))

    if positives:
        index = jnp.concatenate([draw(pos_key, violation, positives), draw(neg_key, valid & ~violation,
                                                                           batch_size - positives)])
    else:
        index = draw(neg_key, valid, batch_size)
    return jax.tree.map(lambda x: x[index], demos)
