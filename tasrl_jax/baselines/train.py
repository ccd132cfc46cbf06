"""`run_baseline`: a baseline trained by SAC's stage driver (tasrl_jax.sac.train.run_sac)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import envs_mjx
from tasrl_jax.baselines.trainer import make_baseline_trainer
from tasrl_jax.config import Config
from tasrl_jax.sac.train import SACResult, run_sac


def run_baseline(
    config: Config,
    algo: str,
    run_dir: str | Path,
    resume: bool = False,
    stop_after: int | None = None,
    log: Callable[[str], None] = print,
    env: envs_mjx.Env | None = None,
    mesh: Any = None,
    force_config: bool = False,
) -> SACResult:
    """Train baseline `algo` into run_dir (usually runs/<env>/<algo>) with SAC's driver (run_sac):
    the same progress lines, metrics files, checkpoints, resume and NaN stop; seeds vmapped (and split
    over the devices of `mesh`, tasrl_jax.distributed, as run_sac does). Each seed trains the task
    section's `candidates` and keeps the best by unperturbed success, as π_task does, so SAC's row and
    the baselines' are selected alike."""
    trainer = make_baseline_trainer(config, algo, env=env)
    return run_sac(config, algo, run_dir, resume=resume, stop_after=stop_after, log=log, trainer=trainer, mesh=mesh,
                   force_config=force_config, candidates=config.task.candidates)
