"""The paper's safe-RL baselines on task SAC (SPEC §4): RP, LR, RSPO, RCPO, SQRL, RRL-MF.

    python train.py --env nav1 --algo lr            # -> runs/nav1/lr/ ; --algo all trains every one
    agent = tasrl_jax.agents.load_agent("runs/nav1", "sqrl")
    action = agent.propose(agent.params, obs, key)   # the algorithm's own (deterministic) action
    policy = tasrl_jax.load_policy("runs/nav1/lr")   # its π alone (policy.critic = the task critics)

"sac" (plain task SAC, runs/<env>/task) is registered by tasrl_jax.agents itself. Importing this
package registers one agent loader per baseline in tasrl_jax.agents.AGENT_LOADERS (run folder
runs/<env>/<algo>/) and the "baseline" learner in tasrl_jax.policy.LOADERS.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Any, NamedTuple

import jax

from tasrl_jax import agents
from tasrl_jax import checkpoint as ckpt
from tasrl_jax import policy as policy_module
from tasrl_jax.baselines.networks import (
    BaselineNetworks,
    make_baseline_networks,
    recovery_switch,
    rejection_index,
    rejection_sample,
)
from tasrl_jax.baselines.train import (
    LEARNER,
    BaselineParams,
    BaselineTrainer,
    BaselineTrainingState,
    make_act_fns,
    make_baseline_trainer,
    params_of_state,
    run_baseline,
)
from tasrl_jax.config import BASELINE_ALGORITHMS

ALGORITHMS = ("sac",) + BASELINE_ALGORITHMS  # every baseline row of Tables 6–8


class LoadedBaseline(NamedTuple):
    trainer: BaselineTrainer
    params: BaselineParams  # one seed's
    meta: dict  # the checkpoint's meta.json (step, iteration, env_steps, evaluation)
    algo: str
    config: Any  # the run's Config


def load_baseline(run_dir, seed_index: int = 0, step: int | None = None) -> LoadedBaseline:
    """A baseline run folder (runs/<env>/<algo>) rebuilt from config.json and its latest checkpoint."""
    from tasrl_jax.sac.train import load_run_config

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"no baseline run folder {run_dir}")
    saved, config = load_run_config(run_dir)
    algo = saved.get("algo")
    if saved.get("learner") != LEARNER or algo not in BASELINE_ALGORITHMS:
        raise ckpt.CheckpointError(f"{run_dir / ckpt.CONFIG_FILE} is not a baseline run (learner "
                                   f"{saved.get('learner')!r}, algo {algo!r})")
    if not 0 <= seed_index < config.num_seeds:
        raise IndexError(f"seed_index {seed_index} out of range: {run_dir} holds {config.num_seeds} seed(s)")
    trainer = make_baseline_trainer(config, algo)
    # Shapes only (eval_shape computes nothing); the values come from the checkpoint.
    one = jax.eval_shape(lambda key: params_of_state(trainer.init_training_state(key)), jax.random.PRNGKey(0))
    stacked = jax.tree.map(lambda x: jax.ShapeDtypeStruct((config.num_seeds,) + x.shape, x.dtype), one)
    params = ckpt.restore_checkpoint(run_dir, {"params": stacked}, step=step)["params"]
    params = jax.tree.map(lambda x: jax.numpy.asarray(x[seed_index]), params)
    return LoadedBaseline(trainer, params, ckpt.read_meta(run_dir, step), algo, config)


def _load_agent(algo: str, env_dir, seed_index: int | None = None) -> agents.Agent:
    run_dir = Path(env_dir) / algo
    if not run_dir.is_dir():
        raise FileNotFoundError(f"no run folder {run_dir}: run `python train.py --env <env> --algo {algo}`")
    seed_index = 0 if seed_index is None else seed_index  # a baseline run keeps no selected seed
    trainer, params, meta, saved_algo, config = load_baseline(run_dir, seed_index)
    if saved_algo != algo:
        raise ckpt.CheckpointError(f"{run_dir} holds a {saved_algo!r} run, not {algo!r}")
    propose, correct = make_act_fns(algo, trainer.baseline_networks, trainer.baselines)
    return agents.Agent(
        name=algo,
        propose=lambda params, obs, key: propose(params, obs, key, True),
        correct=correct,
        params=params,
        env_name=config.env,
        info={algo: str(run_dir), "iteration": int(meta.get("iteration", meta.get("step", -1))),
              "risk_threshold": trainer.baselines.risk_threshold, "multiplier": float(params.multiplier),
              "seed_index": seed_index},
    )


def _load_policy(path: Path, saved: dict, seed_index: int, step: int | None) -> policy_module.Policy:
    """π of a baseline run as a tasrl_jax.policy.Policy (critic = min of the task critics)."""
    from tasrl_jax.sac.networks import SACParams

    trainer, params, meta, algo, config = load_baseline(path, seed_index, step)
    params = SACParams(policy=params.policy, critic=params.critic)
    return policy_module.sac_policy(trainer.networks, params, config, config.task, LEARNER, algo, path, seed_index, meta)


for _algo in BASELINE_ALGORITHMS:
    agents.AGENT_LOADERS[_algo] = partial(_load_agent, _algo)
    agents.AGENT_RUN_DIRS[_algo] = (_algo,)
policy_module.LOADERS[LEARNER] = _load_policy

__all__ = [
    "ALGORITHMS", "BaselineNetworks", "LoadedBaseline", "BaselineParams", "BaselineTrainer", "BaselineTrainingState",
    "load_baseline", "make_act_fns", "make_baseline_networks", "make_baseline_trainer", "params_of_state",
    "recovery_switch", "rejection_index", "rejection_sample", "run_baseline",
]
