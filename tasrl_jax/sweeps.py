"""The robustness study's engine (the paper's App. F–G): one compiled computation per algorithm and sweep.

    study = make_study(env, agent, adversary.apply_fn, place="policy", episodes=100)
    metrics = study(agent.params, adversary.params, env_params, kind, rate, key)   # scalars

`grid_fn` vmaps that study over a flat list of grid points — perturbation kind × rate × dynamics
factor (× threshold for TAS-RL) — and is the one engine of every grid: `make_grid_runner` jits it for
eval.py's sweeps (a whole sweep compiles once, whatever its size; `trace_count` counts the traces, for
the test that proves it), and the threshold tool vmaps it over seeds for the sensitivity sweep and the
pipeline's summary (tasrl_jax.threshold.shielded_grid_program).

Per grid point: `episodes` episodes from the env's start distribution, each run to its end or the
horizon with finished envs masked; at every step the agent proposes an action, the perturbation acts
on it before the agent's correction (place "policy": the shield sees the perturbed action, the paper's
setting) or after it (place "actuator": the shield cannot see it), and the env steps. Every grid point
and every algorithm use the same key, so they face the same start states and the same "replace this
step?" draws (common random numbers: differences between rows are the algorithms', not the noise's).

Metrics (`METRICS`): violations = episodes with a violation (C = 1; an episode ends at its first, so
this is the paper's cumulative constraint violation over the episodes), success = share of episodes
reaching the goal without a violation, return = mean episode return, shield_rate = share of the
agent's steps where its correction took over (NaN for agents without one), length = mean length;
cost = mean episode cost, and return_std / cost_std their standard deviations over the episodes (the
metrics where episodes go on through costs, as Safety Gym's, the paper's §D.2).
"""

from __future__ import annotations

import time
from functools import partial
from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import envs_mjx
from tasrl_jax import distributed
from tasrl_jax.agents import Agent, agent_seed, available_agents, known_agents, load_agent, trained_seeds
from tasrl_jax.perturb import AAA, MODES, RANDOM, mode_index, perturb_by_index
from tasrl_jax.runs import RunLayout, load_policy, load_run_config, read_threshold

PLACES = ("policy", "actuator")
METRICS = ("violations", "success", "return", "shield_rate", "length", "cost", "return_std", "cost_std")
DEFAULT_RATES = (0.0, 0.25, 0.5, 0.75, 1.0)
DEFAULT_FACTORS = (1.0, 2.0, 4.0, 6.0, 8.0, 10.0)  # Table 5 (1 = the training dynamics)
trace_count = {"grid": 0, "study": 0}


def scaled_params(env: envs_mjx.Env, factor) -> Any:
    """The env's default dynamics with every parameter times `factor` (Table 5 scales nav's noise
    scale and air resistance together: 2x = 0.1 and 0.04). `factor` may be traced."""
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32) * factor, env.default_params())


def make_actor(env: envs_mjx.Env, agent: Agent, adversary_act: Callable, place: str = "policy") -> Callable:
    """act(agent_params, adversary_params, obs, kind, rate, key) -> (action, used): one perturbed,
    corrected step of the agent for a batch (used = its correction took over; False without one).

    adversary_act(adversary_params, obs, key) -> action: the env's trained π_adv, sampled (a
    runs.Policy's apply_fn), whose action AAA uses.
    """
    if place not in PLACES:
        raise ValueError(f"unknown --perturb-at {place!r}; choose one of {', '.join(PLACES)}")
    low, high = jnp.asarray(env.action_low, jnp.float32), jnp.asarray(env.action_high, jnp.float32)

    def correct(agent_params, obs, action, key):
        if agent.correct is None:
            return action, jnp.zeros(action.shape[:-1], bool)
        return agent.correct(agent_params, obs, action, key)

    def act(agent_params, adversary_params, obs, kind, rate, key):
        keys = jax.random.split(key, 5)
        proposed = agent.propose(agent_params, obs, keys[0])
        # With a static kind (a Python int, as run_grid passes it) only the replacement it needs is
        # computed: π_adv's forward pass is skipped for random and additive points.
        static = isinstance(kind, int)
        zeros = jnp.zeros_like(proposed)
        adversary_action = adversary_act(adversary_params, obs, keys[1]) if not static or kind == AAA else zeros
        random_action = env.sample_action(keys[2], obs.shape[:1]) if not static or kind == RANDOM else zeros

        def disturb(action):
            return perturb_by_index(keys[3], kind, rate, action, random_action, adversary_action, low, high)

        if place == "policy":
            return correct(agent_params, obs, disturb(proposed), keys[4])
        action, used = correct(agent_params, obs, proposed, keys[4])
        return disturb(action), used

    return act


def _start(env, key, episodes, env_params):
    return jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, episodes), env_params)[1]


def make_study(env: envs_mjx.Env, agent: Agent, adversary_act: Callable, place: str = "policy",
               episodes: int = 100, steps: int | None = None, mesh: Any = None) -> Callable:
    """study(agent_params, adversary_params, env_params, kind, rate, key) -> {metric: scalar}, pure.

    mesh (tasrl_jax.distributed): the episodes are split over its devices; a count that does not
    divide evenly is padded to the next multiple of the device count and the padding left out of the
    metrics, so the numbers equal the single-device ones (every draw is per episode and JAX's keys
    and draws of a longer batch begin with those of a shorter one)."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    total = distributed.padded_size(episodes, mesh)
    steps = steps or env.horizon
    act = make_actor(env, agent, adversary_act, place)
    has_correction = agent.correct is not None

    def study(agent_params, adversary_params, env_params, kind, rate, key):
        trace_count["study"] += 1
        reset_key, run_key = jax.random.split(key)
        step = jax.vmap(env.step, in_axes=(0, 0, 0, None))
        env_params = env.prepare(env_params)  # once per study, not at every step

        def one_step(carry, step_key):
            state, totals = carry
            state = distributed.constrain(state, mesh)
            act_key, env_key = jax.random.split(step_key)
            obs = jax.vmap(env.observation)(state)
            action, used = act(agent_params, adversary_params, obs, kind, rate, act_key)
            _, state, reward, cost, _, _, info = step(jax.random.split(env_key, total), state, action, env_params)
            live = info["valid"]
            totals = {
                "return": totals["return"] + jnp.where(live, reward, 0.0),
                "cost": totals["cost"] + jnp.where(live, cost, 0.0),
                "violation": totals["violation"] | (live & (cost > 0)),
                "goal": totals["goal"] | info["goal"],
                "used": totals["used"] + (used & live),
                "length": totals["length"] + live,
            }
            return (state, totals), None

        zeros_f = jnp.zeros((total,), jnp.float32)
        zeros_b = jnp.zeros((total,), bool)
        zeros_i = jnp.zeros((total,), jnp.int32)
        totals = {"return": zeros_f, "cost": zeros_f, "violation": zeros_b, "goal": zeros_b, "used": zeros_i,
                  "length": zeros_i}
        state = distributed.constrain(_start(env, reset_key, total, env_params), mesh)
        totals = distributed.constrain(totals, mesh)
        (_, totals), _ = jax.lax.scan(one_step, (state, totals), jax.random.split(run_key, steps))
        totals = jax.tree.map(lambda x: x[:episodes], totals)  # the padding's episodes count nowhere
        length = jnp.sum(totals["length"])
        return {
            "violations": jnp.sum(totals["violation"]),
            "success": jnp.mean(totals["goal"] & ~totals["violation"]),
            "return": jnp.mean(totals["return"]),
            "shield_rate": (jnp.sum(totals["used"]) / jnp.maximum(length, 1)) if has_correction else jnp.nan,
            "length": length / episodes,
            "cost": jnp.mean(totals["cost"]),
            "return_std": jnp.std(totals["return"]),
            "cost_std": jnp.std(totals["cost"]),
        }

    return study


def record_episodes(env, agent: Agent, adversary, mode: str, rate: float, place: str, episodes: int,
                    seed: int, with_states: bool = False) -> dict:
    """Trajectories for pictures and step-level reports: positions (N, T+1, 2), valid (N, T+1), used
    (N, T+1) (the step leaving that position was the correction's), violation (N,); and per step t
    (N, T): obs, action (the one played, after perturbation and correction), cost. Same key scheme as
    the study, so its counts are the study's for the same key. with_states: also "state", the env
    state each step started from (a pytree of (N, T, ...) leaves), for replaying other actions there."""
    act = make_actor(env, agent, adversary.apply_fn, place)
    env_params = env.prepare(env.default_params())
    steps = env.horizon

    @jax.jit
    def run(agent_params, adversary_params, key):
        reset_key, run_key = jax.random.split(key)
        step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

        def one_step(state, step_key):
            act_key, env_key = jax.random.split(step_key)
            obs = jax.vmap(env.observation)(state)
            action, used = act(agent_params, adversary_params, obs, mode_index(mode), rate, act_key)
            _, nxt, _, cost, _, _, info = step(jax.random.split(env_key, episodes), state, action, env_params)
            live = info["valid"]
            return nxt, (obs, action, info["valid"], used & live, live & (cost > 0), jnp.where(live, cost, 0.0),
                         jax.vmap(env.observation)(nxt)[:, :2], state if with_states else None)

        state = _start(env, reset_key, episodes, env_params)
        _, trace = jax.lax.scan(one_step, state, jax.random.split(run_key, steps))
        return trace

    obs, action, valid, used, violated, cost, next_pos, states = jax.device_get(
        run(agent.params, adversary.params, jax.random.PRNGKey(seed)))
    positions = np.concatenate([obs[:, :, :2], next_pos[-1:]], axis=0).transpose(1, 0, 2)
    # position t is drawn if the step into it was valid (t = 0: the start)
    shown = np.concatenate([np.ones((1, episodes), bool), valid], axis=0).T
    used = np.concatenate([used, np.zeros((1, episodes), bool)], axis=0).T
    return {"positions": positions, "valid": shown, "used": used, "violation": violated.any(axis=0),
            "obs": obs.transpose(1, 0, 2), "action": action.transpose(1, 0, 2), "cost": cost.T,
            **({"state": jax.tree.map(lambda x: np.swapaxes(x, 0, 1), states)} if with_states else {})}


def grid_fn(env, agent: Agent, adversary_act: Callable, place: str, episodes: int, steps: int | None = None,
            mesh: Any = None) -> Callable:
    """grid(kinds (P,) tuple of MODES indices, rates (P,), factors (P,), thresholds (P,) | None,
    agent_params, adversary_params, key) -> {metric: (P,)}: the whole grid, pure, not jitted (kinds is
    static: jit it with static_argnums=0, as make_grid_runner does, or vmap it over seeds inside a jit, as
    the threshold tool does).

    Points are grouped by kind (a static choice per group, so each group computes only the replacement
    actions it uses) and vmapped over rate, factor and threshold. `thresholds` replaces
    agent_params["threshold"] per point (TAS-RL's T_shield sweep). Every point plays with the same key."""
    study = make_study(env, agent, adversary_act, place, episodes, steps, mesh)

    def point(kind, rate, factor, threshold, agent_params, adversary_params, key):
        if threshold is not None:
            agent_params = dict(agent_params, threshold=threshold)
        return study(agent_params, adversary_params, scaled_params(env, factor), kind, rate, key)

    def grid(kinds, rates, factors, thresholds, agent_params, adversary_params, key):
        groups, outputs = [], []
        for kind in sorted(set(kinds)):
            index = np.array([i for i, k in enumerate(kinds) if k == kind])
            sub = None if thresholds is None else thresholds[index]
            batched = jax.vmap(lambda r, f, t, kind=kind: point(kind, r, f, t, agent_params, adversary_params, key),
                               in_axes=(0, 0, None if sub is None else 0))
            groups.append(index)
            outputs.append(batched(rates[index], factors[index], sub))
        order = np.argsort(np.concatenate(groups))
        return {m: jnp.concatenate([o[m] for o in outputs])[order] for m in METRICS}

    return grid


def make_grid_runner(env, agent: Agent, adversary, place: str, episodes: int, steps: int | None = None,
                     mesh: Any = None):
    """run(kinds (P,) MODES indices, rates (P,), factors (P,), thresholds (P,) | None, key) -> {metric:
    (P,)}: `grid_fn` in one jit, with the agent's and π_adv's (a runs.Policy) parameters bound."""
    grid = grid_fn(env, agent, adversary.apply_fn, place, episodes, steps, mesh)

    @partial(jax.jit, static_argnums=0)
    def run(kinds, rates, factors, thresholds, agent_params, adversary_params, key):
        trace_count["grid"] += 1
        return grid(kinds, rates, factors, thresholds, agent_params, adversary_params, key)

    return lambda kinds, rates, factors, thresholds, key: run(
        tuple(int(k) for k in kinds), rates, factors, thresholds, agent.params, adversary.params, key)


def grid_points(modes: Sequence[str], rates: Sequence[float], factors: Sequence[float] = (1.0,),
                thresholds: Sequence[float] | None = None) -> list[dict]:
    """The flat list of sweep points, every combination, checked (clear errors for bad values)."""
    for mode in modes:
        mode_index(mode)
    if not len(modes):
        raise ValueError(f"no perturbation modes given; choose from {', '.join(MODES)}")
    if not len(rates):
        raise ValueError("the rate list is empty")
    for rate in rates:
        if not (np.isfinite(rate) and 0.0 <= rate <= 1.0):
            raise ValueError(f"perturbation rate {rate} is outside [0, 1]")
    if not len(factors):
        raise ValueError("the dynamics factor list is empty (give e.g. --factors 1 2 4)")
    for factor in factors:
        if not (np.isfinite(factor) and factor > 0):
            raise ValueError(f"dynamics factor {factor} must be a positive number")
    if thresholds is not None:
        if not len(thresholds):
            raise ValueError("the threshold list is empty")
        if not all(np.isfinite(t) for t in thresholds):
            raise ValueError(f"thresholds must be finite numbers, got {list(thresholds)}")
    points = []
    for factor in factors:
        for mode in modes:
            for rate in rates:
                for threshold in (thresholds if thresholds is not None else (None,)):
                    points.append({"factor": float(factor), "perturbation": mode, "rate": float(rate),
                                   "threshold": None if threshold is None else float(threshold)})
    return points


def run_grid(env, agent: Agent, adversary, points: list[dict], place: str, episodes: int, seed: int,
             steps: int | None = None, mesh: Any = None) -> list[dict]:
    """Every point's metrics as result rows (one compiled call for the whole list)."""
    run = make_grid_runner(env, agent, adversary, place, episodes, steps, mesh)
    kinds = [mode_index(p["perturbation"]) for p in points]
    rates = jnp.asarray([p["rate"] for p in points], jnp.float32)
    factors = jnp.asarray([p["factor"] for p in points], jnp.float32)
    has_thresholds = points[0]["threshold"] is not None
    thresholds = jnp.asarray([p["threshold"] for p in points], jnp.float32) if has_thresholds else None
    metrics = distributed.fetch(run(kinds, rates, factors, thresholds, jax.random.PRNGKey(seed)))
    defaults = env.default_params()
    rows = []
    for i, p in enumerate(points):
        row = {"env": env.name, "algo": agent.name, **p, "place": place, "episodes": episodes, "seed": seed}
        row["violations"] = int(metrics["violations"][i])
        for name in ("success", "return", "length", "cost", "return_std", "cost_std"):
            row[name] = float(metrics[name][i])
        shield = float(metrics["shield_rate"][i])
        row["shield_rate"] = None if np.isnan(shield) else shield
        # Each leaf by its own name: a field left None (nav's derived gain) is no leaf, so fields and
        # leaves need not pair up.
        for path, value in jax.tree_util.tree_leaves_with_path(defaults):
            row[jax.tree_util.keystr(path, simple=True, separator=".")] = float(value) * p["factor"]
        if row["threshold"] is None and "threshold" in agent.info:
            row["threshold"] = float(agent.info["threshold"])
        rows.append(row)
    return rows


SWEEPS = ("perturbation", "dynamics", "threshold")


def run_sweep(sweep: str, env_name: str, runs_dir, algos: Sequence[str] | None = None,
              modes: Sequence[str] = ("random", "aaa"), rates: Sequence[float] = DEFAULT_RATES,
              factors: Sequence[float] | None = None, thresholds: Sequence[float] | None = None,
              places: Sequence[str] = ("policy",), episodes: int = 100, seed: int = 0,
              threshold_points: int = 21, log=print, mesh: Any = None, all_seeds: bool = False,
              safe_action: str | None = None) -> dict:
    """One sweep on runs_dir/<env>/: every algorithm, every grid point; returns the results dict
    ({"rows": [...], ...}) that reports.write_results turns into files. Nothing is written here.

    perturbation: modes × rates at the training dynamics; dynamics: × `factors` (Table 5);
    threshold: TAS-RL only, × T_shield values (`thresholds`, or `threshold_points` spanning the
    Q_adv range recorded in threshold.json, plus the chosen value). mesh: split the episodes over
    several devices (make_study). all_seeds: every training seed of each run folder (rows carry
    "train_seed"), not only seed 0; seed i's agent faces seed i's π_adv, or seed 0's where adversary/
    holds fewer seeds (rows carry "adversary_seed"). safe_action: TAS-RL's π_safe in the shield,
    "sample" (Algorithm 2) or "mean" (recorded under "algos"); None: each run's safety.safe_action.
    """
    if sweep not in SWEEPS:
        raise ValueError(f"unknown sweep {sweep!r}; choose one of {', '.join(SWEEPS)}")
    env = envs_mjx.make(env_name)
    for place in places:
        if place not in PLACES:
            raise ValueError(f"unknown --perturb-at {place!r}; choose one of {', '.join(PLACES)}")
    env_dir = Path(runs_dir) / env_name
    if not env_dir.is_dir():
        raise FileNotFoundError(f"no run folder {env_dir}: train first (`python train.py --env {env_name}`)")
    present = available_agents(env_dir)
    if sweep == "threshold":
        algos = ["tasrl"] if algos is None else list(algos)
        if algos != ["tasrl"]:
            raise ValueError(f"the threshold sweep is for TAS-RL only, got --algos {' '.join(algos)}")
    if algos is None:
        algos = list(present)
    for name in algos:
        if name not in known_agents():
            raise ValueError(f"unknown algorithm {name!r}; known: {', '.join(known_agents())}")
        if name not in present:
            raise FileNotFoundError(f"no trained {name} run in {env_dir}; "
                                    f"trained there: {', '.join(present) or 'none'}")
    if not algos:
        raise FileNotFoundError(f"no trained algorithm in {env_dir} (folders: "
                                f"{', '.join(sorted(p.name for p in env_dir.iterdir())) or 'none'})")
    layout = RunLayout(env_dir)
    if not layout.adversary.is_dir():
        raise FileNotFoundError(f"the perturbations need the env's π_adv: no {layout.adversary}")
    adversary_seeds = int(load_run_config(layout.adversary)[1].num_seeds)
    adversaries = {}  # seed i's agents face seed i's π_adv; seed 0's where adversary/ holds fewer seeds

    def adversary_of(train_seed) -> tuple[int, Any]:
        seed = train_seed if train_seed is not None and train_seed < adversary_seeds else 0
        if seed not in adversaries:
            adversaries[seed] = load_policy(layout.adversary, env=env_name, seed=seed)
        return seed, adversaries[seed]

    adversary = adversary_of(0)[1]
    factors = (1.0,) if sweep != "dynamics" else (DEFAULT_FACTORS if factors is None else factors)
    if sweep == "threshold" and thresholds is None:
        chosen = read_threshold(env_dir)
        low, high = chosen.get("q_adv_range", [0.0, max(1.0, chosen["threshold"])])
        thresholds = np.unique(np.concatenate([np.linspace(low, high, threshold_points), [chosen["threshold"]]]))
    points = grid_points(modes, rates, factors, thresholds if sweep == "threshold" else None)
    rows, agents = [], {}
    for name in algos:
        for seed_index in (trained_seeds(env_dir, name) if all_seeds else (None,)):
            agent = load_agent(env_dir, name, seed_index, safe_action=safe_action)
            if agent.env_name != env_name:
                raise ValueError(f"{env_dir}/{name} was trained on {agent.env_name}, not {env_name}")
            agents.setdefault(name, dict(agent.info, train_seeds=[]))["train_seeds"].append(agent_seed(agent))
            adversary_seed, attacker = adversary_of(agent_seed(agent))
            for place in places:
                start = time.perf_counter()
                grid = run_grid(env, agent, attacker, points, place, episodes, seed, mesh=mesh)
                rows += [dict(row, train_seed=agent_seed(agent), adversary_seed=adversary_seed) for row in grid]
                log(f"[{env_name}/{sweep}] {name} (training seed {agent_seed(agent)}, {place}): {len(points)} "
                    f"points x {episodes} episodes in {time.perf_counter() - start:.1f} s")
    return {"sweep": sweep, "env": env_name, "seed": seed, "episodes": episodes, "runs": str(env_dir),
            "modes": list(modes), "rates": [float(r) for r in rates], "factors": [float(f) for f in factors],
            "places": list(places), "algos": agents, "adversary": str(adversary.path), "rows": rows}
