"""Action perturbations of the robustness study (the paper's App. F.1), applied to the task policy's action.

    action = perturb(key, mode, rate, action, random_action, adversary_action)

modes: "random"   — with probability `rate` the action is replaced by a uniform random action (the
                    paper's text);
       "additive" — noise U(−rate, rate) times the action box's half-width is added to every
                    component, then clipped to the box (what the public code did; on nav's [−1, 1]
                    box this is exactly U(−rate, rate));
       "aaa"      — with probability `rate` the action is replaced by π_adv's action (alternative
                    adversarial action).
Where the perturbation acts (before the shield sees the action, the paper's setting, or after it, at
the actuator) is the caller's choice; see sweeps.py.

`perturb_by_index` takes the mode as a (traceable) index into MODES, so one compiled sweep vmaps over
perturbation kinds as well as rates. The same draws decide "replaced?" for random and AAA, so at equal
rate and key both replace the same steps (common random numbers across the table).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

MODES = ("random", "additive", "aaa")
RANDOM, ADDITIVE, AAA = range(3)


def mode_index(mode: str) -> int:
    if mode not in MODES:
        raise ValueError(f"unknown perturbation {mode!r}; choose one of {', '.join(MODES)}")
    return MODES.index(mode)


def perturb_by_index(key, kind, rate, action, random_action, adversary_action, action_low=-1.0, action_high=1.0):
    """The perturbed actions (B, A) for kind = MODES index; kind and rate in [0, 1] may be traced.

    Rate 0 leaves every action unchanged and rate 1 replaces every one (uniform draws lie in [0, 1)).
    """
    replace_key, noise_key = jax.random.split(key)
    replaced = jax.random.uniform(replace_key, action.shape[:-1]) < rate
    replacement = jnp.where(kind == AAA, adversary_action, random_action)
    swapped = jnp.where(replaced[..., None], replacement, action)
    low, high = jnp.asarray(action_low, action.dtype), jnp.asarray(action_high, action.dtype)
    noise = jax.random.uniform(noise_key, action.shape, minval=-1.0, maxval=1.0) * rate * (high - low) / 2
    noisy = jnp.clip(action + noise, low, high)
    return jnp.where(kind == ADDITIVE, noisy, swapped)


def perturb(key, mode: str, rate, action, random_action, adversary_action, action_low=-1.0, action_high=1.0):
    """`perturb_by_index` with the mode by name (a static choice)."""
    return perturb_by_index(key, mode_index(mode), rate, action, random_action, adversary_action,
                            action_low, action_high)
