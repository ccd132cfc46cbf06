"""The run folder: every folder and file a run holds, named once, and the loaders of what is in it.

    layout = RunLayout("runs/nav1")     # layout.task, .adversary, .safety, .stage("lr"), .threshold_file, ...
    policy = load_policy(layout.task)   # a trained SAC / baseline policy (and its critic)
    action = policy(obs, key)           # obs (B, O) -> (B, A), sampled; policy(obs): deterministic
    q = policy.critic(obs, action)      # min of the twin critics, (B,) — Q_adv for the adversary
    safety = load_safety(layout.safety) # π_safe, Q_est and the VAE
    shield = load_shield("runs/nav1")   # π_safe + Q_adv + T_shield: shield.act(obs, task_action, key)

A run of `train.py --env nav1` is one folder (default runs/nav1/):

    task/ adversary/ safety/ <algo>/    one folder per stage or baseline: config.json, checkpoints/,
                                        metrics.csv, metrics.jsonl, eval.json (written last: finished)
    threshold.json                      T_shield: "histogram_threshold" (the rule's value, before
                                        safety/) and "threshold" (the one in use, after the sweep)
    threshold_values.npz, threshold_hist.png, threshold_sensitivity.{json,png}, summary.json

The learner recorded in a stage's config.json picks its loader (`POLICY_LOADERS`).
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

import envs_mjx
from tasrl_jax import ahead
from tasrl_jax import checkpoint as ckpt
from tasrl_jax.baselines.trainer import LEARNER as BASELINE_LEARNER
from tasrl_jax.baselines.trainer import BaselineParams, BaselineTrainer, make_baseline_trainer, params_of_state
from tasrl_jax.config import BASELINE_ALGORITHMS, Config, config_from_json_dict
from tasrl_jax.driver import EVAL_FILE
from tasrl_jax.onpolicy import make_inference_fn as onpolicy_inference_fn
from tasrl_jax.onpolicy import make_onpolicy_trainer
from tasrl_jax.onpolicy.train import LEARNER as ONPOLICY_LEARNER
from tasrl_jax.sac.networks import SACParams, make_critic_fn, make_inference_fn, make_sac_networks
from tasrl_jax.shield import Shield, check_threshold, make_shield_fn
from tasrl_jax.tasrl.networks import SafetyNetworks, SafetyParams
from tasrl_jax.tasrl.trainer import LEARNER as SAFETY_LEARNER
from tasrl_jax.tasrl.trainer import make_safety_trainer


@dataclasses.dataclass(frozen=True)
class RunLayout:
    """The paths of one run folder (runs/<env>/ by default).

    The stage folders hold every seed of the run (stacked checkpoints); the threshold and summary files
    are per seed: seed 0's are threshold.json, summary.json, …, seed i's threshold_s<i>.json, … .
    Seed 0's are written last, so they mark a multi-seed step finished."""

    root: Path
    seed: int = 0

    def __init__(self, root, seed: int = 0):
        object.__setattr__(self, "root", Path(root))
        object.__setattr__(self, "seed", int(seed))

    def for_seed(self, seed: int) -> "RunLayout":
        return RunLayout(self.root, seed)

    def stage(self, name: str) -> Path:
        """The folder of a training stage ("task", "adversary", "safety") or a baseline ("lr", ...)."""
        return self.root / name

    def _file(self, stem: str, suffix: str) -> Path:
        return self.root / (f"{stem}{suffix}" if self.seed == 0 else f"{stem}_s{self.seed}{suffix}")

    task = property(lambda self: self.stage("task"))
    adversary = property(lambda self: self.stage("adversary"))
    safety = property(lambda self: self.stage("safety"))
    threshold_file = property(lambda self: self._file("threshold", ".json"))
    threshold_values = property(lambda self: self._file("threshold_values", ".npz"))
    threshold_hist = property(lambda self: self._file("threshold_hist", ".png"))
    sensitivity_file = property(lambda self: self._file("threshold_sensitivity", ".json"))
    sensitivity_plot = property(lambda self: self._file("threshold_sensitivity", ".png"))
    summary_file = property(lambda self: self._file("summary", ".json"))

    def finished(self, stage: str) -> bool:
        """A stage whose run completed (it writes eval.json last; the threshold stage seed 0's threshold.json)."""
        if stage == "threshold":
            return self.for_seed(0).threshold_file.exists()
        return (self.stage(stage) / EVAL_FILE).exists()


def load_run_config(run_dir: str | Path) -> tuple[dict, Config]:
    """(the raw config.json, the Config rebuilt from it) of a run folder."""
    saved = ckpt.load_config_dict(run_dir)
    if not isinstance(saved, dict) or "config" not in saved:
        raise ckpt.CheckpointError(f"{Path(run_dir) / ckpt.CONFIG_FILE} is not a run config (no 'config' key)")
    try:
        return saved, config_from_json_dict(saved["config"])
    except ValueError as error:
        raise ckpt.CheckpointError(f"{Path(run_dir) / ckpt.CONFIG_FILE}: {error}") from None


def _restore_seed(path: Path, init_params, num_seeds: int, seed_index: int, step: int | None, item: str = "params"):
    """One seed's parameters from a seed-stacked checkpoint item; `init_params(key)` gives their shapes
    only (eval_shape computes nothing), the values come from the checkpoint."""
    one = jax.eval_shape(init_params, jax.random.PRNGKey(0))
    params = ckpt.restore_checkpoint(path, {item: ahead.stacked(one, num_seeds)}, step=step)[item]
    return jax.tree.map(lambda x: jnp.asarray(x[seed_index]), params)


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
    _, config = load_run_config(path)
    section = saved.get("section")
    if section not in ("task", "adversary"):
        raise ckpt.CheckpointError(f"{path / ckpt.CONFIG_FILE}: unknown SAC section {section!r}")
    sac_config = getattr(config, section)
    trained = config.num_seeds * sac_config.candidates  # each seed's candidates (sac.train.SACStage)
    if not 0 <= seed_index < trained:
        raise IndexError(f"seed_index {seed_index} out of range: {path} holds {trained} seed(s)")
    env = envs_mjx.make(config.env)
    networks = make_sac_networks(
        sac_config, env.observation_size, env.action_size, env.action_low, env.action_high,
        observation_scale=getattr(env, "observation_scale", None),
    )
    params = _restore_seed(path, lambda key: SACParams(*networks.init(key)), trained, seed_index, step)
    meta = ckpt.read_meta(path, step)
    return sac_policy(networks, params, config, sac_config, "sac", saved.get("stage", section), path, seed_index, meta)


def sac_policy(networks, params, config, section_config, learner: str, stage: str, path: Path, seed_index: int,
               meta: dict) -> Policy:
    """A Policy around SAC networks and one seed's SACParams (SAC stages and the baselines' π)."""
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


def load_policy(stage_dir: str | Path, seed_index: int | None = None, step: int | None = None,
                env: str | None = None, allow_unfinished: bool = False, seed: int = 0) -> Policy:
    """The policy trained into `stage_dir` (e.g. runs/nav1/task), from its latest checkpoint or `step`.

    seed_index: the policy's index in the stage's stack of trained policies; None: the one the stage
    selected for the run's seed `seed` (0 … num_seeds-1; eval.json "selected_seeds", see
    SACConfig.candidates: a stage without candidates stacks one policy per seed). env: the env the
    caller runs it on; a folder trained on another is an error. A stage that has not finished (no
    eval.json: stopped before its last iteration) loads with a warning unless allow_unfinished.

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
    if learner not in POLICY_LOADERS:
        raise ckpt.CheckpointError(
            f"{path / ckpt.CONFIG_FILE}: unknown learner {learner!r}; known: {', '.join(POLICY_LOADERS)}"
        )
    check_env(path, saved, env)
    if seed_index is None:
        seed_index = _selected_seed(path, saved, seed)
    policy = POLICY_LOADERS[learner](path, saved, seed_index, step)
    if not allow_unfinished:
        warn_unfinished(path, policy.iteration, policy.section_config.num_iterations)
    return policy


def check_env(path: Path, saved: dict, env: str | None) -> None:
    """A CheckpointError when the folder's config.json was trained on another env than `env` (None: any)."""
    trained_on = saved.get("config", {}).get("env")
    if env is not None and trained_on != env:
        raise ckpt.CheckpointError(f"{path} was trained on {trained_on!r}, not {env!r}")


def warn_unfinished(path: Path, iteration: int, num_iterations: int) -> None:
    if not (path / EVAL_FILE).exists():
        warnings.warn(f"{path} is unfinished (no {EVAL_FILE}, the stage's closing evaluation): its checkpoint is "
                      f"iteration {iteration} of {num_iterations}; resume it with train.py --resume, or pass "
                      "allow_unfinished=True", stacklevel=3)


def selected_index(stage_dir: str | Path, seed: int = 0) -> int:
    """The stack index of the policy a SAC or baseline stage kept for the run's seed `seed`."""
    path = Path(stage_dir)
    return _selected_seed(path, ckpt.load_config_dict(path), seed)


def _selected_seed(path: Path, saved: dict, seed: int) -> int:
    """The stack index of the policy the stage selected for the run's seed `seed`."""
    num_seeds = int(saved.get("config", {}).get("num_seeds", 1))
    if not 0 <= seed < num_seeds:
        raise IndexError(f"seed {seed} out of range: {path} holds {num_seeds} seed(s)")
    evaluation = path / EVAL_FILE
    if not evaluation.exists():  # unfinished: each seed's first candidate
        candidates = int(saved.get("config", {}).get(saved.get("section") or "", {}).get("candidates", 1))
        return seed * candidates if saved.get("learner") in ("sac", BASELINE_LEARNER) else seed
    try:
        data = json.loads(evaluation.read_text())
        return int(data["selected_seeds"][seed]) if "selected_seeds" in data else int(data.get("selected_seed", seed))
    except (ValueError, TypeError, IndexError) as error:
        raise ckpt.CheckpointError(f"{evaluation} is not valid JSON or lacks seed {seed} ({error})") from error


class LoadedBaseline(NamedTuple):
    trainer: BaselineTrainer
    params: BaselineParams  # one seed's
    meta: dict  # the checkpoint's meta.json (step, iteration, env_steps, evaluation)
    algo: str
    config: Any  # the run's Config


def load_baseline(run_dir, seed_index: int = 0, step: int | None = None) -> LoadedBaseline:
    """A baseline run folder (runs/<env>/<algo>) rebuilt from config.json and its latest checkpoint.
    seed_index: the index in the stack of trained policies (num_seeds × task.candidates);
    selected_index(run_dir, seed) gives the one the stage kept for the run's seed."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"no baseline run folder {run_dir}")
    saved, config = load_run_config(run_dir)
    algo = saved.get("algo")
    if saved.get("learner") != BASELINE_LEARNER or algo not in BASELINE_ALGORITHMS:
        raise ckpt.CheckpointError(f"{run_dir / ckpt.CONFIG_FILE} is not a baseline run (learner "
                                   f"{saved.get('learner')!r}, algo {algo!r})")
    trained = config.num_seeds * config.task.candidates  # each seed's candidates (baselines.train.run_baseline)
    if not 0 <= seed_index < trained:
        raise IndexError(f"seed_index {seed_index} out of range: {run_dir} holds {trained} trained policies")
    trainer = make_baseline_trainer(config, algo)
    params = _restore_seed(run_dir, lambda key: params_of_state(trainer.init_training_state(key)), trained,
                           seed_index, step)
    return LoadedBaseline(trainer, params, ckpt.read_meta(run_dir, step), algo, config)


def _load_baseline_policy(path: Path, saved: dict, seed_index: int, step: int | None) -> Policy:
    """π of a baseline run as a Policy (critic = min of the task critics)."""
    trainer, params, meta, algo, config = load_baseline(path, seed_index, step)
    params = SACParams(policy=params.policy, critic=params.critic)
    return sac_policy(trainer.networks, params, config, config.task, BASELINE_LEARNER, algo, path, seed_index, meta)


def _load_onpolicy(path: Path, saved: dict, seed_index: int, step: int | None) -> Policy:
    """π of a TRPO / CPO / PPO-Lag run (its running observation statistics inside the params; no critic
    of actions: the value nets are of states)."""
    _, config = load_run_config(path)
    algo = saved.get("algo")
    if not 0 <= seed_index < config.num_seeds:
        raise IndexError(f"seed_index {seed_index} out of range: {path} holds {config.num_seeds} seed(s)")
    trainer = make_onpolicy_trainer(getattr(config, algo), envs_mjx.make(config.env))
    params = _restore_seed(path, lambda key: trainer.policy_params(trainer.init(key)), config.num_seeds, seed_index,
                           step)
    meta = ckpt.read_meta(path, step)
    networks = trainer.networks
    return Policy(apply_fn=onpolicy_inference_fn(networks), critic_fn=None, params=params,
                  config=config, section_config=getattr(config, algo), learner=ONPOLICY_LEARNER, stage=algo,
                  env_name=config.env, path=path, seed_index=seed_index,
                  iteration=int(meta.get("iteration", meta["step"])), env_steps=int(meta.get("env_steps", -1)),
                  action_low=tuple(networks.action_low), action_high=tuple(networks.action_high), networks=networks)


# learner name (config.json "learner") -> loader(path, saved_config_json, seed_index, step) -> Policy
POLICY_LOADERS: dict[str, Callable[..., Policy]] = {"sac": _load_sac, BASELINE_LEARNER: _load_baseline_policy,
                                                    ONPOLICY_LEARNER: _load_onpolicy}


@dataclasses.dataclass(frozen=True, eq=False)
class SafetyPolicy:
    """A trained π_safe (with Q_est and the VAE) rebuilt from a safety/ folder.

    `policy(obs, key)` samples a ~ π_safe(s); with key=None it returns the mean action.
    """

    networks: SafetyNetworks
    params: SafetyParams
    config: Any
    path: Path
    iteration: int
    evaluation: dict

    def __call__(self, obs, key=None):
        obs = jnp.asarray(obs, jnp.float32)
        if key is None:
            return self.networks.mode(self.params.policy, obs)
        return self.networks.sample(self.params.policy, obs, key)[0]


def load_safety(path, seed_index: int = 0, which: str = "best", env: str | None = None,
                allow_unfinished: bool = False) -> SafetyPolicy:
    """Rebuild the π_safe of the run's seed `seed_index` from a safety/ folder (`which`: its "best"
    evaluated model or the last "params"); env and allow_unfinished as for load_policy."""
    path = Path(path)
    if which not in ("best", "params"):
        raise ValueError(f"which must be 'best' or 'params', got {which!r}")
    if not (path / ckpt.CONFIG_FILE).exists():
        raise FileNotFoundError(f"no trained safety policy at {path} (missing {ckpt.CONFIG_FILE})")
    saved = ckpt.load_config_dict(path)
    if saved.get("learner") != SAFETY_LEARNER:
        raise ckpt.CheckpointError(f"{path} holds a {saved.get('learner')!r} run, not a TAS-RL safety policy")
    check_env(path, saved, env)
    config = config_from_json_dict(saved["config"])
    if not 0 <= seed_index < config.num_seeds:
        raise IndexError(f"seed_index {seed_index} out of range: {path} holds {config.num_seeds} safety "
                         "policies (one per seed)")
    trainer = make_safety_trainer(config)
    params = _restore_seed(path, trainer.networks.init, config.num_seeds, seed_index, None, item=which)
    meta = ckpt.read_meta(path)
    if not allow_unfinished:
        warn_unfinished(path, int(meta["iteration"]), config.safety.num_iterations)
    kept = meta.get("best_evaluation") or [{}] * config.num_seeds
    return SafetyPolicy(networks=trainer.networks, params=params, config=config, path=path,
                        iteration=int(meta["iteration"]), evaluation=kept[seed_index])


def read_threshold(run_dir, seed: int = 0) -> dict:
    """The threshold.json of the run's seed `seed` in a run folder (written by the threshold tool)."""
    path = RunLayout(run_dir, seed).threshold_file
    if not path.exists():
        raise FileNotFoundError(
            f"no {path.name} in {run_dir}: run `python train.py --stage threshold` (or pass threshold=)"
        )
    try:
        data = json.loads(path.read_text())
        check_threshold(data["threshold"])
    except (ValueError, KeyError, TypeError, AttributeError) as error:
        raise ValueError(f"{path} is not a valid threshold file ({error})") from error
    return data


def load_shield(run_dir, threshold: float | None = None, seed_index: int = 0, env: str | None = None) -> Shield:
    """Rebuild the shield of the run's seed `seed_index` from a run folder holding adversary/ and safety/
    (and that seed's threshold.json unless `threshold` is given, which overrides it). env: the env the
    caller shields on; a run of another is an error."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run folder not found: {run_dir}")
    layout = RunLayout(run_dir)
    adversary = load_policy(layout.adversary, env=env, seed=seed_index)
    safety = load_safety(layout.safety, seed_index=seed_index, env=env)
    if threshold is None:
        threshold = float(read_threshold(run_dir, seed_index)["threshold"])
        source = str(layout.for_seed(seed_index).threshold_file)
    else:
        threshold, source = check_threshold(threshold), "override"
    adversary_networks = adversary.networks
    act_fn = make_shield_fn(safety.networks, adversary_networks)
    params = {"safety": safety.params.policy, "adversary": adversary.params}
    return Shield(act_fn=act_fn, params=params, threshold=threshold, run_dir=run_dir, threshold_source=source,
                  safe_action=safety.config.safety.safe_action)
