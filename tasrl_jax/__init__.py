"""TAS-RL learners: SAC, Algorithm 1, the shield, the threshold tool and evaluation."""

from tasrl_jax.runs import Policy, RunLayout, load_policy, load_shield
from tasrl_jax.shield import Shield

__all__ = ["Policy", "RunLayout", "Shield", "load_policy", "load_shield"]
