"""TAS-RL learners: SAC, Algorithm 1, the shield, the threshold tool and evaluation."""

from tasrl_jax.policy import Policy, load_policy
from tasrl_jax.shield import Shield, load_shield

__all__ = ["Policy", "Shield", "load_policy", "load_shield"]
