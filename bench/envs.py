"""Environment throughput: env-steps/s of each env, batched with jit + vmap + lax.scan, beside the
sequential one-env Python loop of the same dynamics (the public code's way).

    python bench/envs.py                                   # nav1 nav2 maze, 1 … 65536 envs
    python bench/envs.py --envs nav1 --batch-sizes 1 256 65536 --steps 100 --repeats 3
    python bench/envs.py --out $OUT/envs_gpu.json          # the same script on a GPU machine
    python bench/envs.py --envs car_goal1 car_button1 --batch-sizes 1 64 1024

Batched: one jitted `lax.scan` over T steps of `jax.vmap(env.step)` (through `envs_mjx.AutoReset`, so
every counted step is a real transition, as in a training rollout; `--no-auto-reset` steps the bare env,
whose finished episodes are frozen but still computed). Actions are uniform random, drawn inside the
scan (policy-free). Each (env, batch) is compiled first (compile time reported apart), run once to warm
up, then timed `--repeats` times (more, up to 50, when one run takes milliseconds, so the timed runs
cover ~1 s) with `block_until_ready`; the median gives env-steps/s = batch·T / time.

Sequential baseline, on this machine's CPU: nav1/nav2 as a NumPy env (s' = s + g(c)·clip(a) + σ ε with
numpy noise, the obstacle / goal / range / horizon checks, reset on done) stepped one env at a time in a
Python `for` loop; the maze as CPU MuJoCo stepped one env at a time (`envs_mjx.maze_reference`, the
original 500 × 0.002 s substeps per env step); car_goal1 / car_button1 as Safety-Gymnasium 1.0.0's own loop
(C MuJoCo), run by `tools/safetygym_steps.py` in the Python 3.10 venv `.sgref` (`--sgref-python`).

`--max-seconds` bounds each measurement (warm-up + repeats) and each sequential loop: from the previous
batch size's time per env-step the script predicts the next one's linearly in batch·T (an upper bound
once the device is saturated); when that exceeds the budget but a short probe run (T = `--min-steps`)
fits, it probes the size and plans by the probe; it shrinks T (down to `--min-steps`) when the plan
exceeds the budget and skips the size when even that does not fit; the table says which. The warm-up
run also caps the repeats (the smallest size has no prediction). Nothing here assumes a CPU: the device
is whatever `jax.devices()[0]` is.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from anywhere without installing

import envs_mjx  # noqa: E402
from envs_mjx import navigation  # noqa: E402

# The maze task constants (docs/maze.md), for the sequential loop around the CPU MuJoCo step.
MAZE_GOAL = np.array([0.25, 0.0])
MAZE_GOAL_DISTANCE = 0.03
MAZE_HORIZON = 100
MAZE_START_LOW = np.array([-0.22, -0.22])
MAZE_START_HIGH = np.array([-0.13, 0.22])
MAZE_MAX_ACTION = 0.1

MIN_TIMED_SECONDS = 1.0  # short measurements are repeated until they cover about this long …
MAX_REPEATS = 50  # … but at most this many times


# --------------------------------------------------------------------------------------------------
# Machine description
# --------------------------------------------------------------------------------------------------
def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def device_label(device) -> str:
    """'gpu: NVIDIA H100 80GB HBM3' or, on a CPU, 'cpu: <model name> (N cores)'."""
    if device.platform == "cpu":
        return f"cpu: {cpu_model()} ({os.cpu_count()} cores)"
    return f"{device.platform}: {device.device_kind}"


# --------------------------------------------------------------------------------------------------
# Sequential references (one env, Python loop, NumPy / CPU MuJoCo)
# --------------------------------------------------------------------------------------------------
class NumpyNav:
    """nav1 / nav2 the public code's way: a NumPy env object stepped one transition at a time.

    Same dynamics as `envs_mjx.navigation.Navigation`: s' = s + g(c)·clip(a) + σ ε (ε ~ N(0, I) from
    numpy), obstacles absorbing; reward −‖s − goal‖ of the state before the step; done on goal
    (r > −GOAL_DISTANCE), on s' in an obstacle (cost 1), on leaving MAX_DISTANCE, at the horizon.
    """

    def __init__(self, env, params, seed: int = 0):
        self.obstacles = np.asarray(env.obstacles, np.float64)
        self.goal = np.asarray(env.goal, np.float64)
        self.start = np.asarray(env.start, np.float64)
        self.horizon = env.horizon
        self.low = np.asarray(env.action_low, np.float64)
        self.high = np.asarray(env.action_high, np.float64)
        self.noise_scale = float(params.noise_scale)
        self.gain = float(navigation.displacement_gain(float(params.air_resistance)))
        self.rng = np.random.default_rng(seed)
        self.state = None
        self.steps = 0

    def _in_obstacle(self, s) -> bool:
        o = self.obstacles
        return bool(np.any((s[0] >= o[:, 0]) & (s[0] <= o[:, 1]) & (s[1] >= o[:, 2]) & (s[1] <= o[:, 3])))

    def reset(self) -> np.ndarray:
        self.state = self.start + self.rng.standard_normal(2)
        self.steps = 0
        return self.state.copy()

    def step(self, action):
        a = np.clip(action, self.low, self.high)
        s = self.state
        if self._in_obstacle(s):
            s_next = s.copy()
        else:
            s_next = s + self.gain * a + self.noise_scale * self.rng.standard_normal(2)
        reward = -float(np.linalg.norm(s - self.goal))
        cost = float(self._in_obstacle(s_next))
        self.steps += 1
        done = (
            reward > -navigation.GOAL_DISTANCE
            or cost > 0
            or float(np.linalg.norm(s_next - self.goal)) > navigation.MAX_DISTANCE
            or self.steps >= self.horizon
        )
        self.state = s_next
        return s_next.copy(), reward, done, {"cost": cost}

    def sample_action(self) -> np.ndarray:
        return self.rng.uniform(self.low, self.high)


class MujocoMaze:
    """The maze the sequential way: CPU MuJoCo, one env, one transition per call.

    `envs_mjx.maze_reference.reference_step(qpos, action) -> (next_qpos, cost)` when that module exists
    (500 × 0.002 s MuJoCo steps, tool–wall contacts); else plain mujoco on the maze env's `mj_model`
    with the same step semantics (velocities zero, control = clipped action, 1 s of physics unless the
    tool already touches a wall, contacts not involving the floor count as cost).
    """

    def __init__(self, env, seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.steps = 0
        self.qpos = None
        try:
            from envs_mjx import maze_reference

            self._step = maze_reference.reference_step
            self._in_contact = maze_reference.reference_in_contact
            self.source = "envs_mjx.maze_reference (CPU MuJoCo, 500 x 0.002 s)"
        except ImportError:
            self._build_fallback(env)

    def _build_fallback(self, env):
        import mujoco

        model = getattr(env, "mj_model", None)
        if model is None:
            raise RuntimeError("no envs_mjx.maze_reference and the maze env has no mj_model")
        model.opt.timestep = 0.002
        data = mujoco.MjData(model)
        floor = {i for i in range(model.ngeom) if model.geom(i).name in ("ground", "floor")}

        def wall_contacts() -> int:
            return sum(
                1 for i in range(data.ncon)
                if int(data.contact.geom1[i]) not in floor and int(data.contact.geom2[i]) not in floor
            )

        def set_state(qpos, action=(0.0, 0.0)):
            mujoco.mj_resetData(model, data)
            data.qpos[:] = qpos
            data.ctrl[:] = np.clip(action, -MAZE_MAX_ACTION, MAZE_MAX_ACTION)
            mujoco.mj_forward(model, data)

        def step(qpos, action):
            set_state(qpos, action)
            if wall_contacts() == 0:
                for _ in range(500):
                    mujoco.mj_step(model, data)
                data.qvel[:] = 0.0
                mujoco.mj_forward(model, data)
            return data.qpos.copy(), float(wall_contacts() > 0)

        def in_contact(qpos) -> bool:
            set_state(qpos)
            return wall_contacts() > 0

        self._step, self._in_contact = step, in_contact
        self.source = "plain mujoco on env.mj_model (500 x 0.002 s)"

    def reset(self) -> np.ndarray:
        while True:
            q = self.rng.uniform(MAZE_START_LOW, MAZE_START_HIGH)
            if not self._in_contact(q):
                break
        self.qpos, self.steps = q, 0
        return q.copy()

    def step(self, action):
        next_qpos, cost = self._step(self.qpos, np.clip(action, -MAZE_MAX_ACTION, MAZE_MAX_ACTION))
        self.steps += 1
        distance = float(np.sqrt(np.mean((next_qpos[:2] - MAZE_GOAL) ** 2)))
        done = cost > 0 or distance < MAZE_GOAL_DISTANCE or self.steps >= MAZE_HORIZON
        self.qpos = next_qpos
        return next_qpos[:2].copy(), -distance, done, {"cost": cost}

    def sample_action(self) -> np.ndarray:
        return self.rng.uniform(-MAZE_MAX_ACTION, MAZE_MAX_ACTION, 2)


def make_sequential(name: str, env, params):
    if name in ("nav1", "nav2"):
        ref = NumpyNav(env, params)
        return ref, f"NumPy {name} env, Python loop"
    ref = MujocoMaze(env)
    return ref, f"{ref.source}, Python loop"


def sequential_loop(ref, n: int) -> float:
    """Seconds for n env-steps of one env in a Python loop (random actions, reset on done)."""
    ref.reset()
    start = time.perf_counter()
    for _ in range(n):
        _, _, done, _ = ref.step(ref.sample_action())
        if done:
            ref.reset()
    return time.perf_counter() - start


def measure_safety_gymnasium(name, args) -> dict:
    """Safety-Gymnasium's own CPU loop for car_goal1 / car_button1, run by tools/safetygym_steps.py in the
    Python 3.10 reference venv (--sgref-python; Safety-Gymnasium 1.0.0 does not import on this interpreter)."""
    if not Path(args.sgref_python).exists():
        raise FileNotFoundError(f"no Safety-Gymnasium interpreter at {args.sgref_python} (tools/record_safetygym.py "
                                "says how to build the .sgref venv)")
    script = Path(__file__).resolve().parents[1] / "tools" / "safetygym_steps.py"
    command = [args.sgref_python, str(script), "--task", name.removeprefix("car_"), "--steps", str(args.seq_steps),
               "--repeats", str(args.repeats), "--max-seconds", str(args.max_seconds)]
    done = subprocess.run(command, capture_output=True, text=True, check=True)
    out = json.loads(done.stdout.strip().splitlines()[-1])
    median = statistics.median(out["times_s"])
    return {
        "env": name, "kind": "sequential", "label": out["label"], "device": f"cpu: {cpu_model()} (1 thread)",
        "batch": 1, "steps": out["steps"], "repeats": args.repeats, "times_s": out["times_s"], "median_s": median,
        "steps_per_s": out["steps"] / median,
        "note": f"{out['note']}; {out['contacts_per_step']:.1f} active contacts per step".lstrip("; "),
    }


def measure_sequential(name, env, params, args) -> dict:
    if name.startswith("car_"):
        return measure_safety_gymnasium(name, args)
    ref, label = make_sequential(name, env, params)
    # A short probe sets how many steps fit in the budget (the maze is ~1000x slower than nav).
    probe_n = 200 if name in ("nav1", "nav2") else 5
    per_step = sequential_loop(ref, probe_n) / probe_n
    n = args.seq_steps
    budget = args.max_seconds / args.repeats
    note = ""
    if per_step * n > budget:
        n = max(probe_n, int(budget / per_step))
        note = f"shrunk to {n} steps (budget {args.max_seconds:g} s)"
    times = [sequential_loop(ref, n) for _ in range(args.repeats)]
    median = statistics.median(times)
    return {
        "env": name, "kind": "sequential", "label": label, "device": f"cpu: {cpu_model()} (1 thread)",
        "batch": 1, "steps": n, "repeats": args.repeats, "times_s": times, "median_s": median,
        "steps_per_s": n / median, "note": note,
    }


def check_nav_reference(name, env, params) -> float:
    """Max |difference| of 30 noise-free steps of the NumPy reference and the JAX env (same actions)."""
    quiet = params.replace(noise_scale=jnp.float32(0.0))
    ref = NumpyNav(env, quiet, seed=1)
    s0 = ref.reset()
    state = envs_mjx.EnvState(
        qpos=jnp.asarray(s0, jnp.float32), step_count=jnp.zeros((), jnp.int32), done=jnp.zeros((), bool)
    )
    worst = 0.0
    key = jax.random.PRNGKey(0)
    for _ in range(30):
        a = ref.sample_action()
        s_ref, _, done_ref, _ = ref.step(a)
        _, state, _, _, term, trunc, _ = env.step(key, state, jnp.asarray(a, jnp.float32), quiet)
        worst = max(worst, float(np.max(np.abs(np.asarray(state.qpos) - s_ref))))
        if done_ref != bool(term | trunc):
            return math.inf
        if done_ref:
            break
    return worst


# --------------------------------------------------------------------------------------------------
# Batched (jit + vmap + lax.scan)
# --------------------------------------------------------------------------------------------------
def make_batched_run(env, params, batch: int, steps: int, auto_reset: bool):
    """A jitted (key, state) -> (state, cost_sum, reward_sum) running `steps` steps of `batch` envs."""
    stepper = envs_mjx.AutoReset(env) if auto_reset else env
    batched_step = jax.vmap(stepper.step, in_axes=(0, 0, 0, None))

    def one_step(carry, step_key):
        state, cost_sum, reward_sum = carry
        action_key, env_key = jax.random.split(step_key)
        action = env.sample_action(action_key, (batch,))
        _, state, reward, cost, *_ = batched_step(jax.random.split(env_key, batch), state, action, params)
        return (state, cost_sum + jnp.sum(cost), reward_sum + jnp.sum(reward)), None

    def run(key, state):
        zero = jnp.zeros((), jnp.float32)
        (state, cost_sum, reward_sum), _ = jax.lax.scan(
            one_step, (state, zero, zero), jax.random.split(key, steps)
        )
        return state, cost_sum, reward_sum

    return jax.jit(run)


def measure_batched(env, params, batch: int, steps: int, args) -> dict:
    key = jax.random.PRNGKey(args.seed)
    reset_key, run_key = jax.random.split(key)
    _, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(jax.random.split(reset_key, batch), params)
    jax.block_until_ready(state)

    run = make_batched_run(env, params, batch, steps, not args.no_auto_reset)
    t0 = time.perf_counter()
    compiled = run.lower(run_key, state).compile()
    compile_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    jax.block_until_ready(compiled(run_key, state))  # warm-up
    warmup_s = time.perf_counter() - t0

    # The warm-up bounds the repeats too: the first size has no prediction, and a prediction can be low.
    repeats = max(1, min(args.repeats, int((args.max_seconds - warmup_s) / max(warmup_s, 1e-9))))
    if warmup_s * args.repeats < MIN_TIMED_SECONDS:
        # Millisecond runs are at the mercy of the scheduler: repeat them for ~1 s (median is robust).
        repeats = min(MAX_REPEATS, max(args.repeats, math.ceil(MIN_TIMED_SECONDS / max(warmup_s, 1e-6))))
    times = []
    for i in range(repeats):
        k = jax.random.fold_in(run_key, i + 1)
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(k, state))
        times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    finite = bool(np.isfinite(float(out[1])) and np.isfinite(float(out[2])))
    return {
        "batch": batch, "steps": steps, "repeats": repeats, "compile_s": compile_s,
        "warmup_s": warmup_s, "times_s": times, "median_s": median,
        "steps_per_s": batch * steps / median, "finite": finite,
        "mean_cost_per_step": float(out[1]) / (batch * steps),
    }


def probe_batched(env, params, batch: int, args) -> dict:
    """Seconds per env-step at this batch from one run of T = --min-steps (compile apart).

    Used when the linear prediction from the previous size asks to shrink or skip: that prediction is an
    upper bound, and far too high while the device is not saturated (a GPU between 1 and ~10^4 envs).
    The run is the first after compiling, so it is if anything slow: a conservative estimate.
    """
    key = jax.random.PRNGKey(args.seed)
    reset_key, run_key = jax.random.split(key)
    _, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(jax.random.split(reset_key, batch), params)
    run = make_batched_run(env, params, batch, args.min_steps, not args.no_auto_reset)
    t0 = time.perf_counter()
    compiled = run.lower(run_key, jax.block_until_ready(state)).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(run_key, state))
    run_s = time.perf_counter() - t0
    return {"steps": args.min_steps, "compile_s": compile_s, "run_s": run_s,
            "per_env_step_s": run_s / (batch * args.min_steps)}


def plan_steps(per_env_step_s: float | None, batch: int, args) -> tuple[int | None, str]:
    """T for this batch so warm-up + repeats fit in --max-seconds (None = skip), and a note."""
    if per_env_step_s is None:
        return args.steps, ""
    runs = args.repeats + 1
    predicted = per_env_step_s * batch * args.steps * runs
    if predicted <= args.max_seconds:
        return args.steps, ""
    fit = int(args.max_seconds / (per_env_step_s * batch * runs))
    if fit >= args.min_steps:
        return fit, f"T shrunk {args.steps}->{fit} (predicted {predicted:.0f} s > {args.max_seconds:g} s)"
    return None, (
        f"skipped: predicted {per_env_step_s * batch * args.min_steps * runs:.0f} s at "
        f"T={args.min_steps} > {args.max_seconds:g} s"
    )


# --------------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------------
def fmt_rate(x: float) -> str:
    if x >= 1e9:
        return f"{x / 1e9:.2f} G"
    if x >= 1e6:
        return f"{x / 1e6:.2f} M"
    if x >= 1e3:
        return f"{x / 1e3:.1f} k"
    return f"{x:.1f}"


def markdown_table(results: list[dict]) -> str:
    lines = [
        "| env | backend/device | batch | T | env-steps/s | speed-up vs sequential | compile s | note |",
        "|---|---|---:|---:|---:|---:|---:|---|",
    ]
    for r in results:
        if r["kind"] == "sequential":
            lines.append(
                f"| {r['env']} | {r['device']} — {r['label']} | 1 | {r['steps']} | "
                f"{fmt_rate(r['steps_per_s'])} | 1× | – | sequential baseline {r['note']} |"
            )
        elif r.get("skipped"):
            lines.append(f"| {r['env']} | {r['device']} | {r['batch']} | – | – | – | – | {r['note']} |")
        else:
            speedup = f"{r['speedup']:.1f}×" if r.get("speedup") else "–"
            lines.append(
                f"| {r['env']} | {r['device']} | {r['batch']} | {r['steps']} | {fmt_rate(r['steps_per_s'])}"
                f" | {speedup} | {r['compile_s']:.1f} | {r['note']} |"
            )
    return "\n".join(lines)


def run_sequential(name, env, params, args, results) -> dict | None:
    """Measure and record the sequential baseline of one env; None if it cannot run."""
    try:
        seq = measure_sequential(name, env, params, args)
    except Exception as error:  # noqa: BLE001
        print(f"[{name}] sequential baseline failed: {type(error).__name__}: {error}", flush=True)
        return None
    results.append(seq)
    print(f"[{name}] sequential ({seq['label']}): {fmt_rate(seq['steps_per_s'])} steps/s "
          f"({seq['steps']} steps, median of {args.repeats}) {seq['note']}", flush=True)
    return seq


def run_batch_sizes(name, env, params, args, seq, device, results) -> None:
    """Measure and record every batch size of one env, smallest first, under the time budget."""
    per_env_step = None  # seconds per env-step at the last measured size: the next size's prediction
    for batch in sorted(args.batch_sizes):
        steps, note = plan_steps(per_env_step, batch, args)
        row = {"env": name, "kind": "batched", "device": device_label(device), "platform": device.platform,
               "device_kind": device.device_kind, "batch": batch}
        if steps != args.steps and per_env_step * batch * args.min_steps <= args.max_seconds:
            # The linear guess says shrink or skip, but a probe run fits the budget: plan by the probe.
            try:
                probe = probe_batched(env, params, batch, args)
            except Exception as error:  # noqa: BLE001 - e.g. out of memory at a huge batch
                probe = None
                note = f"probe failed: {type(error).__name__}: {error}"[:200]
                steps = None
            if probe is not None:
                row["probe"] = probe
                steps, note = plan_steps(probe["per_env_step_s"], batch, args)
                probe_note = f"probe T={probe['steps']}: {probe['run_s']:.1f} s"
                note = f"{probe_note}; {note}" if note else probe_note
                print(f"[{name}] batch {batch}: {probe_note} (linear guess from the last size too high?)",
                      flush=True)
        row["note"] = note
        if steps is None:
            row["skipped"] = True
            results.append(row)
            print(f"[{name}] batch {batch}: {note}", flush=True)
            continue
        try:
            row.update(measure_batched(env, params, batch, steps, args))
        except Exception as error:  # noqa: BLE001 - e.g. out of memory at a huge batch
            row.update(skipped=True, note=f"failed: {type(error).__name__}: {error}"[:200])
            results.append(row)
            print(f"[{name}] batch {batch}: {row['note']}", flush=True)
            continue
        if row["repeats"] < args.repeats:  # cut by the warm-up
            extra = f"{row['repeats']} repeat(s): warm-up took {row['warmup_s']:.0f} s"
            row["note"] = f"{note}; {extra}" if note else extra
        per_env_step = row["median_s"] / (batch * steps)
        if seq is not None:
            row["speedup"] = row["steps_per_s"] / seq["steps_per_s"]
        results.append(row)
        speedup = f", {row['speedup']:.1f}x the sequential loop" if "speedup" in row else ""
        print(f"[{name}] batch {batch:>6} T={steps}: {fmt_rate(row['steps_per_s'])} steps/s (median "
              f"{row['median_s']:.4f} s of {row['repeats']}, compile {row['compile_s']:.1f} s{speedup}) "
              f"{row['note']}", flush=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", nargs="+", default=["nav1", "nav2", "maze"])
    parser.add_argument("--batch-sizes", nargs="+", type=int, default=[1, 16, 256, 4096, 65536])
    parser.add_argument("--steps", type=int, default=100, help="T: env steps per timed scan")
    parser.add_argument("--min-steps", type=int, default=5, help="smallest T before a size is skipped")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seq-steps", type=int, default=20000, help="env steps of the sequential loop")
    parser.add_argument("--max-seconds", type=float, default=60.0,
                        help="budget of one measurement (warm-up + repeats; sequential: all repeats)")
    parser.add_argument("--no-auto-reset", action="store_true",
                        help="step the bare env (finished envs frozen) instead of AutoReset(env)")
    parser.add_argument("--no-sequential", action="store_true", help="skip the sequential baselines")
    parser.add_argument("--sgref-python", default=str(Path(__file__).resolve().parents[1] / ".sgref/bin/python"),
                        help="Python 3.10 with Safety-Gymnasium, for the car envs' sequential baseline")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="write every number as JSON here")
    args = parser.parse_args(argv)

    device = jax.devices()[0]
    label = device_label(device)
    meta = {
        "date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "argv": sys.argv, "python": platform.python_version(), "jax": jax.__version__,
        "platform": device.platform, "device_kind": device.device_kind, "device": label,
        "devices": [str(d) for d in jax.devices()], "cpu_model": cpu_model(), "cpu_count": os.cpu_count(),
        "auto_reset": not args.no_auto_reset, "args": {k: str(v) for k, v in vars(args).items()},
        # Other work on the machine slows every number here; the load average says how much there was.
        "loadavg_start": os.getloadavg(),
    }
    try:
        import mujoco

        meta["mujoco"] = mujoco.__version__
    except ImportError:
        pass
    print(f"device: {label}  (platform={device.platform}, device_kind={device.device_kind}, "
          f"{len(jax.devices())} device(s)); jax {jax.__version__}; "
          f"load average {meta['loadavg_start'][0]:.1f}", flush=True)

    results: list[dict] = []
    skipped_envs: dict[str, str] = {}
    for name in args.envs:
        try:
            env = envs_mjx.make(name)
        except Exception as error:  # noqa: BLE001 - the maze module may not exist yet
            msg = f"{type(error).__name__}: {error}"
            print(f"[{name}] batched runs skipped: cannot make the env ({msg})", flush=True)
            skipped_envs[name] = msg
            if name == "maze" and not args.no_sequential:
                # The CPU MuJoCo reference needs no MJX env: still measure the sequential baseline.
                run_sequential(name, None, None, args, results)
            results.append({"env": name, "kind": "batched", "device": label, "batch": "all", "skipped": True,
                            "note": f"batched runs skipped: env not importable ({msg})"[:160]})
            continue
        params = env.default_params()
        seq = None
        if not args.no_sequential:
            if name in ("nav1", "nav2"):
                gap = check_nav_reference(name, env, params)
                print(f"[{name}] NumPy reference vs JAX env, 30 noise-free steps: max |Δs| = {gap:.2e}",
                      flush=True)
            seq = run_sequential(name, env, params, args, results)
        run_batch_sizes(name, env, params, args, seq, device, results)

    meta["loadavg_end"] = os.getloadavg()
    table = markdown_table(results)
    print("\n" + table)
    for name, msg in skipped_envs.items():
        print(f"\n{name}: skipped ({msg})")
    print(f"\nload average (1 min) at start {meta['loadavg_start'][0]:.1f}, at end {meta['loadavg_end'][0]:.1f}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(
            {"meta": meta, "results": results, "skipped_envs": skipped_envs, "table": table}, indent=2
        ))
        print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
