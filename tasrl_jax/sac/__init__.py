"""Soft Actor-Critic: the task policy π_task and the adversary π_adv / Q_adv.

networks.py and losses.py are the pieces, trainer.py the pure algorithm, train.py the stage driver.
"""

from tasrl_jax.driver import NonFiniteError, ResumeError
from tasrl_jax.sac.networks import SACNetworks, SACParams, make_critic_fn, make_inference_fn, make_sac_networks
from tasrl_jax.sac.train import SACResult, run_sac
from tasrl_jax.sac.trainer import SAC_STAGES, Runner, SACTrainer, TrainingState, make_trainer

__all__ = [
    "SAC_STAGES", "NonFiniteError", "ResumeError", "Runner", "SACNetworks", "SACParams", "SACResult", "SACTrainer",
    "TrainingState", "make_critic_fn", "make_inference_fn", "make_sac_networks", "make_trainer", "run_sac",
]
