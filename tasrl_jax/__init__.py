"""TAS-RL learners: SAC, Algorithm 1, the shield, the threshold tool and evaluation."""

from tasrl_jax.policy import Policy, load_policy

__all__ = ["Policy", "load_policy"]
