"""Soft Actor-Critic: the task policy π_task and the adversary π_adv / Q_adv (the paper's App. A)."""

from tasrl_jax.sac.networks import SACNetworks, SACParams, make_critic_fn, make_inference_fn, make_sac_networks
from tasrl_jax.sac.train import (
    SAC_STAGES,
    NonFiniteError,
    ResumeError,
    Runner,
    SACResult,
    SACTrainer,
    TrainingState,
    make_trainer,
    run_sac,
)

__all__ = [
    "SAC_STAGES", "NonFiniteError", "ResumeError", "Runner", "SACNetworks", "SACParams", "SACResult", "SACTrainer",
    "TrainingState", "make_critic_fn", "make_inference_fn", "make_sac_networks", "make_trainer", "run_sac",
]
