"""Action perturbations of the robustness study (SPEC §6), applied to the task policy's action.

    action = perturb(key, mode, rate, action, random_action, adversary_action)

modes: "random"   — with probability `rate` the action is replaced by a uniform random action (the
                    paper's text);
       "additive" — noise U(−rate, rate) is added to every component (what the public code did);
       "aaa"      — with probability `rate` the action is replaced by π_adv's action (alternative
                    adversarial action).
Where the perturbation acts (before the shield sees the action, the paper's setting, or after it, at
the actuator) is the caller's choice; see evaluate.py.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

MODES = ("random", "additive", "aaa")


def perturb(key, mode: str, rate, action, random_action, adversary_action):
    """The perturbed actions (B, A); `rate` in [0, 1] may be traced (a vmapped sweep over rates)."""
    if mode not in MODES:
        raise ValueError(f"unknown perturbation {mode!r}; choose one of {', '.join(MODES)}")
    replace_key, noise_key = jax.random.split(key)
    if mode == "additive":
        return action + jax.random.uniform(noise_key, action.shape, minval=-1.0, maxval=1.0) * rate
    replaced = jax.random.uniform(replace_key, action.shape[:-1]) < rate
    other = random_action if mode == "random" else adversary_action
    return jnp.where(replaced[..., None], other, action)
