"""On-policy learners: TRPO, CPO and PPO-Lagrangian (the paper's Safety Gym baselines), vmapped and jitted."""

from tasrl_jax.onpolicy.config import ONPOLICY_ALGORITHMS, OnPolicyConfig
from tasrl_jax.onpolicy.networks import OnPolicyNetworks, OnPolicyParams, RunningStats, make_inference_fn
from tasrl_jax.onpolicy.trainer import OnPolicyRunner, OnPolicyState, OnPolicyTrainer, make_onpolicy_trainer

__all__ = [
    "ONPOLICY_ALGORITHMS", "OnPolicyConfig", "OnPolicyNetworks", "OnPolicyParams", "OnPolicyRunner", "OnPolicyState",
    "OnPolicyTrainer", "RunningStats", "make_inference_fn", "make_onpolicy_trainer",
]
