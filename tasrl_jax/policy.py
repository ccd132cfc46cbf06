"""Rebuild a trained policy from a run folder: `load_policy("runs/nav1/adversary")`.

    policy = load_policy(stage_dir)              # the selected seed of a multi-seed run (else seed 0)
    action = policy(obs, key)                    # obs (B, O) -> (B, A), sampled
    action = policy(obs)                         # deterministic: tanh(mean) scaled to the bounds
    q = policy.critic(obs, action)               # min of the twin critics, (B,) — Q_adv for the adversary
    policy.apply_fn(policy.params, obs, key)     # the same, pure: call it inside your own jit
    policy.critic_fn(policy.params, obs, action)

The folder must hold config.json (written by training) and at least one complete checkpoint; the
learner recorded in config.json picks the loader (`LOADERS`, so other learners can register theirs).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable

import jax

from tasrl_jax import checkpoint as ckpt


@dataclasses.dataclass(frozen=True, eq=False)
class Policy:
    """A trained policy and its critic, rebuilt from `path`.

    apply_fn(params, obs, key|None) -> action and critic_fn(params, obs, action) -> (B,) are pure;
    params is the pytree of one seed; config is the run's full Config and section_config its learner
    section (e.g. config.task); iteration / env_steps say when the checkpoint was taken.
    """

    apply_fn: Callable
    critic_fn: Callable | None
    params: Any
    config: Any
    section_config: Any
    learner: str
    stage: str
    env_name: str
    path: Path
    seed_index: int
    iteration: int
    env_steps: int
    action_low: tuple
    action_high: tuple
    networks: Any = None  # the learner's network definition (SACNetworks for SAC), for reuse

    def __post_init__(self):
        object.__setattr__(self, "_act", jax.jit(self.apply_fn))
        if self.critic_fn is not None:
            object.__setattr__(self, "_critic", jax.jit(self.critic_fn))

    def __call__(self, obs, key=None):
        return self._act(self.params, obs, key)

    def critic(self, obs, action):
        if self.critic_fn is None:
            raise AttributeError(f"the {self.learner}/{self.stage} policy at {self.path} has no critic")
        return self._critic(self.params, obs, action)


def _load_sac(path: Path, saved: dict, seed_index: int, step: int | None) -> Policy:
    from tasrl_jax.sac.networks import SACParams, make_sac_networks
    from tasrl_jax.sac.train import load_run_config

    _, config = load_run_config(path)
    section = saved.get("section")
    if section not in ("task", "adversary"):
        raise ckpt.CheckpointError(f"{path / ckpt.CONFIG_FILE}: unknown SAC section {section!r}")
    if not 0 <= seed_index < config.num_seeds:
        raise IndexError(f"seed_index {seed_index} out of range: {path} holds {config.num_seeds} seed(s)")
    import envs_mjx

    env = envs_mjx.make(config.env)
    sac_config = getattr(config, section)
    networks = make_sac_networks(
        sac_config, env.observation_size, env.action_size, env.action_low, env.action_high,
        observation_scale=getattr(env, "observation_scale", None),
    )
    # Shapes only (eval_shape runs no computation): the values come from the checkpoint.
    one = jax.eval_shape(lambda key: SACParams(*networks.init(key)), jax.random.PRNGKey(0))
    stacked = jax.tree.map(lambda x: jax.ShapeDtypeStruct((config.num_seeds,) + x.shape, x.dtype), one)
    params = ckpt.restore_checkpoint(path, {"params": stacked}, step=step)["params"]
    params = jax.tree.map(lambda x: jax.numpy.asarray(x[seed_index]), params)
    meta = ckpt.read_meta(path, step)
    return sac_policy(networks, params, config, sac_config, "sac", saved.get("stage", section), path, seed_index, meta)


def sac_policy(networks, params, config, section_config, learner: str, stage: str, path: Path, seed_index: int,
               meta: dict) -> Policy:
    """A Policy around SAC networks and one seed's SACParams (SAC stages and the baselines' π)."""
    from tasrl_jax.sac.networks import make_critic_fn, make_inference_fn

    return Policy(
        apply_fn=make_inference_fn(networks),
        critic_fn=make_critic_fn(networks),
        params=params,
        config=config,
        section_config=section_config,
        learner=learner,
        stage=stage,
        env_name=config.env,
        path=path,
        seed_index=seed_index,
        iteration=int(meta.get("iteration", meta["step"])),
        env_steps=int(meta.get("env_steps", -1)),
        action_low=networks.action_low,
        action_high=networks.action_high,
        networks=networks,
    )


# learner name (config.json "learner") -> loader(path, saved_config_json, seed_index, step) -> Policy
LOADERS: dict[str, Callable[..., Policy]] = {"sac": _load_sac}


def load_policy(stage_dir: str | Path, seed_index: int | None = None, step: int | None = None) -> Policy:
    """The policy trained into `stage_dir` (e.g. runs/nav1/task), from its latest checkpoint or `step`.

    seed_index None: the seed the stage selected (eval.json "selected_seed", see SACConfig.candidates),
    else 0.

    Raises FileNotFoundError for a missing folder and CheckpointError for a folder without a usable
    config.json or checkpoint; both name the path.
    """
    path = Path(stage_dir)
    if not path.is_dir():
        raise FileNotFoundError(f"no policy folder at {path}")
    saved = ckpt.load_config_dict(path)
    if not isinstance(saved, dict):
        raise ckpt.CheckpointError(f"{path / ckpt.CONFIG_FILE} does not hold a run config")
    learner = saved.get("learner")
    if learner == "baseline" and learner not in LOADERS:
        import importlib

        importlib.import_module("tasrl_jax.baselines")  # registers the "baseline" loader on import
    if learner not in LOADERS:
        raise ckpt.CheckpointError(
            f"{path / ckpt.CONFIG_FILE}: unknown learner {learner!r}; known: {', '.join(LOADERS)}"
        )
    if seed_index is None:
        seed_index = _selected_seed(path)
    return LOADERS[learner](path, saved, seed_index, step)


def _selected_seed(path: Path) -> int:
    import json

    evaluation = path / "eval.json"
    if not evaluation.exists():
        return 0
    try:
        return int(json.loads(evaluation.read_text()).get("selected_seed", 0))
    except (ValueError, TypeError) as error:
        raise ckpt.CheckpointError(f"{evaluation} is not valid JSON ({error})") from error
