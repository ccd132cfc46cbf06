"""Where a car env step spends its time: the env step, its physics pieces and model variants, timed on
whatever device JAX has (the GPU is the point), each vmapped over one batch of envs.

    python bench/car_step.py --env car_goal1 --batch 4096 --out car_step_goal1.json
    python bench/car_step.py --env car_button1 --batch 1024 --gremlins kinematic   # beside the welded default
    XLA_FLAGS=--xla_gpu_triton_gemm_any=true python bench/car_step.py --env car_goal1 --batch 4096

An env step is 10 MJX substeps (`mjx.step`) plus one `mjx.forward` for the observation; under
`AutoReset` it also computes a reset (kept only where an episode ended). Rows:

* `env.step`, `AutoReset.step`, `env.reset`: per call of the whole thing.
* `mjx.step`, `mjx.forward` and the pieces of a forward pass in MJX's order (`smooth` = kinematics,
  com_pos, crb, factor_m; `collision`; `make_constraint`; `velocity + actuation + acceleration`;
  `solver.solve`), each applied `--repeats-inner` times to its own output so the device runs them back
  to back.
* model variants of `mjx.step`: solver 1 / 1 iterations (what the solver costs), contacts off (what
  collision plus the contact constraints cost together), the chassis–floor pairs excluded (boxes that
  do not touch the floor while the car is upright), condim 3 for every geom (4 pyramid rows a contact
  instead of 10).

`--env-rows` adds the whole env step, its AutoReset form and the reset (slow to compile on a GPU).

Each row is compiled first (compile seconds reported), run once, then timed `--repeats` times; the
median over the batch gives µs per env per call. The envs are first driven 20 steps with random
actions so that the contacts are those of a moving car.
"""

from __future__ import annotations

import argparse
import copy
import functools
import json
import statistics
import sys
import time
from pathlib import Path

import jax
import mujoco
from mujoco import mjx
from mujoco.mjx._src import collision_driver, constraint, forward, smooth, solver

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from anywhere without installing

import envs_mjx  # noqa: E402
from envs_mjx.base import AutoReset  # noqa: E402
from envs_mjx.safetygym import car, make_car_button1  # noqa: E402


def timed(fn, args, repeats: int) -> tuple[float, float]:
    """(compile s, median run s) of jit(fn)(*args)."""
    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - start
    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - start)
    return compile_s, statistics.median(times)


def repeated(f, k: int):
    """d -> f applied k times in a row, vmapped over the batch."""
    return jax.vmap(lambda d: jax.lax.fori_loop(0, k, lambda _, x: f(x), d))


def variant(mj_model: mujoco.MjModel, change=None, xml: str | None = None) -> mjx.Model:
    """The env's model changed by `change(mj_model)` or rebuilt from an edited scene `xml`."""
    mj = mujoco.MjModel.from_xml_string(xml) if xml else copy.deepcopy(mj_model)
    if change:
        change(mj)
    with car.c_plane_cylinder():
        return mjx.put_model(mj)


def batch_data(m: mjx.Model, template: mjx.Data) -> mjx.Data:
    """The model's own data (its constraint sizes) at the positions and velocities of `template`."""
    with car.c_plane_cylinder():
        d0 = mjx.make_data(m)
    return jax.vmap(lambda q, v, mp, mq, c, w: d0.replace(qpos=q, qvel=v, mocap_pos=mp, mocap_quat=mq, ctrl=c,
                                                          qacc_warmstart=w))(
        template.qpos, template.qvel, template.mocap_pos, template.mocap_quat, template.ctrl,
        template.qacc_warmstart)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="car_goal1", choices=("car_goal1", "car_button1"))
    parser.add_argument("--batch", type=int, default=4096)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--repeats-inner", type=int, default=10, help="back-to-back calls in one timed program")
    parser.add_argument("--gremlins", default="welded", choices=("welded", "kinematic"), help="car_button1's gremlins")
    parser.add_argument("--env-rows", action="store_true", help="also time env.step, AutoReset.step, env.reset")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    device = jax.devices()[0]
    if args.gremlins != "welded" and args.env != "car_button1":
        parser.error(f"--gremlins {args.gremlins} needs --env car_button1")
    print(f"device: {device.platform}: {device.device_kind}; jax {jax.__version__}; {args.env} ({args.gremlins} "
          f"gremlins), batch {args.batch}", flush=True)

    env = envs_mjx.make(args.env) if args.gremlins == "welded" else make_car_button1(gremlins=args.gremlins)
    params = env.default_params()
    reset = jax.jit(jax.vmap(lambda k: env.reset(k, params)))
    keys = jax.random.split(jax.random.PRNGKey(0), args.batch)
    _, state = reset(keys)

    def drive(state, key):
        action = jax.random.uniform(key, (args.batch, 2), minval=-1.0, maxval=1.0)
        step = jax.vmap(lambda k, s, a: env.step(k, s, a, params))
        _, state, *_ = step(jax.random.split(key, args.batch), state, action)
        return state, action

    state, actions = jax.jit(lambda s: jax.lax.scan(drive, s, jax.random.split(jax.random.PRNGKey(1), 20)))(state)
    action = actions[-1]
    m = env.mjx_model
    with car.c_plane_cylinder():
        data = jax.jit(jax.vmap(lambda s, a: mjx.forward(m, env._data(s).replace(ctrl=a))))(state, action)

    rows = []

    def row(name, fn, fn_args, calls: int):
        with car.c_plane_cylinder():
            compile_s, run_s = timed(fn, fn_args, args.repeats)
        per_env_us = run_s / calls / args.batch * 1e6
        rows.append({"name": name, "compile_s": compile_s, "run_s": run_s, "calls": calls,
                     "ms_per_call": run_s / calls * 1e3, "us_per_env_call": per_env_us})
        print(f"| {name} | {run_s / calls * 1e3:.3f} | {per_env_us:.3f} | {compile_s:.1f} |", flush=True)

    print("| what | ms per batched call | µs per env per call | compile s |\n|---|---:|---:|---:|")
    k = args.repeats_inner
    step_keys = jax.random.split(jax.random.PRNGKey(2), args.batch)
    row("mjx.step", repeated(lambda d: mjx.step(m, d), k), (data,), k)

    def chain(*parts):
        """d -> parts applied in order, each as part(m, d)."""
        return lambda d: functools.reduce(lambda x, part: part(m, x), parts, d)

    row("  smooth (kinematics, com_pos, crb, factor_m)",
        repeated(chain(smooth.kinematics, smooth.com_pos, smooth.crb, smooth.factor_m), k), (data,), k)
    row("  collision", repeated(lambda d: collision_driver.collision(m, d), k), (data,), k)
    row("  make_constraint", repeated(lambda d: constraint.make_constraint(m, d), k), (data,), k)
    row("  velocity + actuation + acceleration",
        repeated(chain(forward.fwd_velocity, forward.fwd_actuation, forward.fwd_acceleration), k), (data,), k)
    row("  solver.solve", repeated(lambda d: solver.solve(m, d), k), (data,), k)
    row("mjx.forward", repeated(lambda d: mjx.forward(m, d), k), (data,), k)

    def set_iterations(mj):
        mj.opt.iterations, mj.opt.ls_iterations = 1, 1

    def no_contacts(mj):
        mj.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT

    scene = car.scene_xml(env.task, env.gremlins == "kinematic")
    no_chassis_floor = scene.replace("<contact>", '<contact><exclude body1="world" body2="agent"/>')
    for name, mv in (("contacts off", variant(env.mj_model, no_contacts)),
                     ("solver 1 / 1 iterations", variant(env.mj_model, set_iterations)),
                     ("chassis-floor excluded", variant(env.mj_model, xml=no_chassis_floor)),
                     ("condim 3", variant(env.mj_model, xml=scene.replace('condim="6"', 'condim="3"')))):
        row(f"mjx.step, {name}", repeated(lambda d, mv=mv: mjx.step(mv, d), k), (batch_data(mv, data),), k)

    if args.env_rows:
        row("env.step (10 substeps + forward)",
            jax.vmap(lambda key, s, a: jax.lax.fori_loop(
                0, k, lambda i, s: env.step(jax.random.fold_in(key, i), s, a, params)[1], s)),
            (step_keys, state, action), k)
        auto = AutoReset(env)
        row("AutoReset.step",
            jax.vmap(lambda key, s, a: jax.lax.fori_loop(
                0, k, lambda i, s: auto.step(jax.random.fold_in(key, i), s, a, params)[1], s)),
            (step_keys, state, action), k)
        row("env.reset", jax.vmap(lambda key: env.reset(key, params)[1].qpos), (step_keys,), 1)

    if args.out:
        args.out.write_text(json.dumps({"env": args.env, "batch": args.batch, "device": device.device_kind,
                                        "jax": jax.__version__, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
