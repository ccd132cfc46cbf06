"""Trained algorithms as evaluation agents: what eval.py's sweeps run, for TAS-RL and every baseline.

    agent = load_agent("runs/nav1", "tasrl")         # also "sac" (π_task alone) and each baseline
    proposed = agent.propose(agent.params, obs, key)             # the algorithm's own action (B, A)
    action, used = agent.correct(agent.params, obs, proposed, key)   # its shield / recovery, if any

The split is what the robustness study needs: a perturbation acts on the *proposed* action (before
any shield, the paper's setting) or on the *corrected* one (at the actuator, where no shield can see
it). Algorithms without a correction layer (SAC, RP, LR, RSPO, RCPO, SQRL) have `correct=None`.
Both functions are pure in `params`, so a sweep jits and vmaps them.

`AGENT_LOADERS` (name -> loader(env_run_dir, seed_index) -> Agent) lists every algorithm; a baseline's
run lives in `runs/<env>/<algo>/`.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from pathlib import Path
from typing import Any, Callable

import jax.numpy as jnp

from tasrl_jax import checkpoint as ckpt
from tasrl_jax.baselines.trainer import make_act_fns
from tasrl_jax.config import BASELINE_ALGORITHMS, ONPOLICY_ALGORITHMS
from tasrl_jax.runs import RunLayout, load_baseline, load_policy, load_shield, selected_index
from tasrl_jax.shield import check_safe_action


@dataclasses.dataclass(frozen=True, eq=False)
class Agent:
    """propose(params, obs, key) -> action; correct(params, obs, action, key) -> (action, used) | None.

    `params` is one pytree holding everything both functions need (so a sweep passes it once);
    `info` records where the agent came from (run folders, threshold) for the results files.
    """

    name: str
    propose: Callable
    correct: Callable | None
    params: Any
    env_name: str
    info: dict = dataclasses.field(default_factory=dict)


def _load_sac_agent(env_dir: Path, seed_index: int | None = None) -> Agent:
    """Plain π_task (deterministic), the paper's "SAC" row, of the run's seed `seed_index` (None: 0): the
    candidate the task stage selected for it (eval.json "selected_seeds"; see load_policy)."""
    task = load_policy(RunLayout(env_dir).task, seed=seed_index or 0)
    networks = task.networks
    return Agent(
        name="sac",
        propose=lambda params, obs, key: networks.mode(params["task"].policy, obs),
        correct=None,
        params={"task": task.params},
        env_name=task.env_name,
        info={"task": str(task.path), "task_seed": task.seed_index, "seed_index": seed_index or 0},
    )


def tasrl_agent(task_networks, shield_fn: Callable, safe_action: str, params: Any = None, env_name: str = "",
                info: dict | None = None) -> Agent:
    """π_task (deterministic) wrapped in the TAS-RL shield (Algorithm 2): the one definition that eval.py's
    sweeps, the threshold tool's sensitivity sweep and the pipeline's summary run.

    shield_fn: shield.make_shield_fn(safety_networks, adversary_networks) (a Shield's act_fn); params:
    `tasrl_params(...)`, or None where the caller passes them itself (seed-stacked, say)."""
    sample = check_safe_action(safe_action) == "sample"

    def correct(params, obs, action, key):
        return shield_fn(params["shield"], obs, action, key if sample else None, params["threshold"])

    return Agent(
        name="tasrl",
        propose=lambda params, obs, key: task_networks.mode(params["task"].policy, obs),
        correct=correct,
        params=params,
        env_name=env_name,
        info={} if info is None else info,
    )


def tasrl_params(task_params, shield_params, threshold) -> dict:
    """The parameters of a `tasrl_agent`: π_task's SACParams, the shield's ({"safety": π_safe's policy,
    "adversary": π_adv's SACParams}, a Shield's params) and T_shield."""
    return {"task": task_params, "shield": shield_params, "threshold": jnp.asarray(threshold, jnp.float32)}


def _load_tasrl_agent(env_dir: Path, seed_index: int | None = None, threshold: float | None = None,
                      safe_action: str | None = None) -> Agent:
    """π_task (deterministic) of the run's seed `seed_index` (None: 0) wrapped in that seed's TAS-RL shield.

    safe_action: "sample" (Algorithm 2: π_safe samples its action) or "mean" (π_safe's mean action; on
    the maze its learned std stays near the initial 0.1, the whole action box, so a sample can crash
    where the mean does not; docs/results.md); None: the run's safety.safe_action."""
    if safe_action is not None:
        check_safe_action(safe_action)

    layout = RunLayout(env_dir)
    seed = seed_index or 0
    task = load_policy(layout.task, seed=seed)
    for needed in (layout.adversary, layout.safety):
        if not needed.is_dir():
            raise FileNotFoundError(f"tasrl needs {needed}: run `python train.py --env {task.env_name}`")
    shield = load_shield(env_dir, threshold=threshold, seed_index=seed)
    safe_action = shield.safe_action if safe_action is None else safe_action
    return tasrl_agent(
        task.networks, shield.act_fn, safe_action, params=tasrl_params(task.params, shield.params, shield.threshold),
        env_name=task.env_name,
        info={"task": str(task.path), "task_seed": task.seed_index, "seed_index": seed,
              "threshold": shield.threshold,
              "threshold_source": shield.threshold_source, "safe_action": safe_action},
    )


def _load_baseline_agent(algo: str, env_dir: Path, seed_index: int | None = None) -> Agent:
    """A baseline's own acting rule (its π, with SQRL's filter or RRL-MF's recovery as `correct`)."""
    run_dir = RunLayout(env_dir).stage(algo)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"no run folder {run_dir}: run `python train.py --env <env> --algo {algo}`")
    seed_index = 0 if seed_index is None else seed_index
    trainer, params, meta, saved_algo, config = load_baseline(run_dir, selected_index(run_dir, seed_index))
    if saved_algo != algo:
        raise ckpt.CheckpointError(f"{run_dir} holds a {saved_algo!r} run, not {algo!r}")
    propose, correct = make_act_fns(algo, trainer.baseline_networks, trainer.baselines)
    return Agent(
        name=algo,
        propose=lambda params, obs, key: propose(params, obs, key, True),
        correct=correct,
        params=params,
        env_name=config.env,
        info={algo: str(run_dir), "iteration": int(meta.get("iteration", meta.get("step", -1))),
              "risk_threshold": trainer.baselines.risk_threshold, "multiplier": float(params.multiplier),
              "seed_index": seed_index},
    )


def _load_onpolicy_agent(algo: str, env_dir: Path, seed_index: int | None = None) -> Agent:
    """TRPO / CPO / PPO-Lag: the clipped mean of its Gaussian policy, no correction layer."""
    policy = load_policy(RunLayout(env_dir).stage(algo), seed_index=0 if seed_index is None else seed_index)
    act = policy.apply_fn
    return Agent(name=algo, propose=lambda params, obs, key: act(params, obs, None), correct=None,
                 params=policy.params, env_name=policy.env_name,
                 info={algo: str(policy.path), "iteration": policy.iteration, "seed_index": policy.seed_index})


# name -> loader(env_dir, seed_index) -> Agent: TAS-RL, SAC (π_task alone), every baseline and the
# on-policy learners.
AGENT_LOADERS: dict[str, Callable[..., Agent]] = {
    "tasrl": _load_tasrl_agent, "sac": _load_sac_agent,
    **{algo: partial(_load_baseline_agent, algo) for algo in BASELINE_ALGORITHMS},
    **{algo: partial(_load_onpolicy_agent, algo) for algo in ONPOLICY_ALGORITHMS},
}
# Where each agent's own run lives under runs/<env>/ (for "which algorithms exist" listings).
AGENT_RUN_DIRS: dict[str, tuple[str, ...]] = {
    "tasrl": ("task", "adversary", "safety"), "sac": ("task",),
    **{algo: (algo,) for algo in BASELINE_ALGORITHMS + ONPOLICY_ALGORITHMS},
}


def known_agents() -> tuple[str, ...]:
    return tuple(AGENT_LOADERS)


def available_agents(env_dir) -> tuple[str, ...]:
    """The algorithms whose trained runs exist under `env_dir` (runs/<env>/)."""
    layout = RunLayout(env_dir)
    return tuple(name for name, dirs in AGENT_RUN_DIRS.items() if all(layout.stage(d).is_dir() for d in dirs))


def trained_seeds(env_dir, name: str) -> tuple[int | None, ...]:
    """The training seeds of `name`'s run under `env_dir` that a sweep can evaluate one by one: every
    seed its run folder holds (the num_seeds its config.json records; TAS-RL's: the safety stage's)."""
    folder = RunLayout(env_dir).stage(AGENT_RUN_DIRS[name][-1])
    return tuple(range(int(ckpt.load_config_dict(folder)["config"].get("num_seeds", 1))))


def agent_seed(agent: Agent) -> int | None:
    """The run's training seed an agent was loaded from."""
    return agent.info.get("seed_index", agent.info.get("task_seed"))


def load_agent(env_dir, name: str, seed_index: int | None = None, safe_action: str | None = None,
               **options) -> Agent:
    """The agent `name` trained under `env_dir`; ValueError for an unknown name, FileNotFoundError
    (naming the folder and what exists) for a missing run. seed_index: the run's training seed (None: 0),
    played through the candidate its stage kept (eval.json "selected_seeds", SAC and the baselines).
    safe_action: TAS-RL's π_safe in the shield (config.SAFE_ACTIONS; None: the run's safety.safe_action);
    the other agents have no π_safe and ignore it."""
    if name not in AGENT_LOADERS:
        raise ValueError(f"unknown algorithm {name!r}; known: {', '.join(AGENT_LOADERS)}")
    if name == "tasrl":
        options["safe_action"] = safe_action
    env_dir = Path(env_dir)
    if not env_dir.is_dir():
        raise FileNotFoundError(f"no runs folder {env_dir}")
    return AGENT_LOADERS[name](env_dir, seed_index, **options)
