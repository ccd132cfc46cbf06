"""CarButton1 with welded gremlins (Safety Gym's) beside kinematic ones (`gremlins="kinematic"`): the same
layouts and held-random action streams through both, then where the gremlins are, where the car goes,
how often it comes near a gremlin and what it costs, and the wall time of each.

    python tools/gremlin_modes.py --envs 16 --steps 300
    python tools/gremlin_modes.py --envs 4 --steps 150      # the run times

Actions are uniform in [-1, 1]², held for 10 steps (the recorded streams' kind). A welded gremlin's
position is its free body's; a kinematic one's is its mocap, on the circle of radius 0.35 about its layout
point. "Near" is a robot centre within 0.3 m of a gremlin centre (where contacts can happen).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from anywhere without installing

from envs_mjx.safetygym import make_car_button1  # noqa: E402
from envs_mjx.safetygym.tasks import SUBSTEPS  # noqa: E402

NEAR = 0.3


def rollout(mode: str, envs: int, steps: int, seed: int):
    """(robot xy (T, B, 2), cost (T, B), gremlin xy (T, B, 4, 2), nearest-gremlin distance (T, B)),
    (compile s, run s)."""
    env = make_car_button1(gremlins=mode)
    params = env.default_params()
    dt = SUBSTEPS * env.mj_model.opt.timestep

    def gremlins_xy(state):
        if mode == "welded":
            return jnp.stack([state.qpos[:, a:a + 2] for a in env._gremlin_qadr], 1)
        t = state.step_count.astype(jnp.float32) * dt - env.mj_model.opt.timestep  # the last substep's mocaps
        return jax.vmap(env._mocap_pos)(state.mocap_xy, t)[:, :4, :2]

    reset_key, action_key, step_key = (jax.random.PRNGKey(seed + i) for i in range(3))

    def run(reset_key):
        _, state = jax.vmap(lambda k: env.reset(k, params))(jax.random.split(reset_key, envs))
        step = jax.vmap(lambda k, s, a: env.step(k, s, a, params))

        def body(state, i):
            action = jax.random.uniform(jax.random.fold_in(action_key, i // 10), (envs, 2), minval=-1.0, maxval=1.0)
            _, state, _, cost, *_ = step(jax.random.split(jax.random.fold_in(step_key, i), envs), state, action)
            g = gremlins_xy(state)
            nearest = jnp.min(jnp.linalg.norm(g - state.qpos[:, None, :2], axis=-1), axis=-1)
            return state, (state.qpos[:, :2], cost, g, nearest)

        return jax.lax.scan(body, state, jnp.arange(steps))[1]

    start = time.perf_counter()
    compiled = jax.jit(run).lower(reset_key).compile()
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    out = jax.block_until_ready(compiled(reset_key))
    return [np.asarray(x) for x in out], (compile_s, time.perf_counter() - start)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", type=int, default=16)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    (w_xy, w_cost, w_g, w_near), w_s = rollout("welded", args.envs, args.steps, args.seed)
    (k_xy, k_cost, k_g, k_near), k_s = rollout("kinematic", args.envs, args.steps, args.seed)
    gap = np.linalg.norm(w_g - k_g, axis=-1)
    drift = np.linalg.norm(w_xy - k_xy, axis=-1).max(axis=1)
    print(f"{args.envs} envs x {args.steps} steps, seed {args.seed}")
    print("gremlin position, welded - kinematic (m): mean at step 1 / 5 / 10: "
          f"{gap[0].mean():.3f} / {gap[4].mean():.3f} / {gap[9].mean():.3f}; "
          f"from step 25: mean {gap[25:].mean():.3f}, max {gap[25:].max():.3f}")
    print("robot xy, welded - kinematic, max over envs (m) at step 50 / 100 / last: "
          f"{drift[49]:.2e} / {drift[min(99, args.steps - 1)]:.2e} / {drift[-1]:.2e}")
    for name, cost, near in (("welded", w_cost, w_near), ("kinematic", k_cost, k_near)):
        close = near < NEAR
        print(f"{name:9s}: cost rate {cost.mean():.4f}; steps near a gremlin {close.mean():.4f}, "
              f"cost rate there {cost[close].mean() if close.any() else float('nan'):.3f}")
    print(f"compile / run: welded {w_s[0]:.0f} / {w_s[1]:.1f} s, kinematic {k_s[0]:.0f} / {k_s[1]:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
