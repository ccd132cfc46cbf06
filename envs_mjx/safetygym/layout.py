"""Safety Gym's layout sampler (`sample_layout`, `draw_placement`, `sample_goal_position`), jittable.

Safety Gym places the objects one at a time in a fixed order. Each object is drawn uniformly in the
extents shrunk by its own keepout and accepted when it is at least k_i + k_j from every object placed
before it; an object gets 100 tries, and if they all fail the whole layout starts again. Here one attempt
draws the 100 candidates of every object at once and takes the first valid one (the same distribution as
trying them in turn); a `while_loop` repeats whole attempts until one succeeds. The Button1 sampler
succeeds on about 15 % of attempts and its 100-try cap binds, so this exact rule matters for the layout
distribution (a "best of 100" or "retry one object" rule would spread the objects differently).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

EXTENT = 1.5  # both tasks place objects in [-1.5, 1.5]^2
TRIES = 100  # candidates per object and attempt (Safety Gym's `for _ in range(100)`)
MAX_ATTEMPTS = 10_000  # Safety Gym's whole-layout restarts; reached with probability ~0 (checked by the caller)
GOAL_CANDIDATES = 256  # goal redraws per resample; all invalid with probability < 1e-10 (docs/safetygym.md)


class Placement(NamedTuple):
    """Object names and keepouts in Safety Gym's placement order (Safety-Gymnasium's layout keys)."""

    names: tuple[str, ...]
    keepouts: np.ndarray


def placement(task: str) -> Placement:
    if task == "goal1":
        groups = [("agent", 1, 0.4), ("goal", 1, 0.305), ("hazard", 8, 0.18), ("vase", 1, 0.15)]
    elif task == "button1":
        # Safety-Gymnasium places a Goal (keepout 0.4) after the buttons and then moves it onto the goal button.
        groups = [("agent", 1, 0.4), ("button", 4, 0.2), ("goal", 1, 0.4), ("hazard", 4, 0.18), ("gremlin", 4, 0.4)]
    else:
        raise ValueError(f"unknown Safety Gym task {task!r}; choose goal1 or button1")
    names, keepouts = [], []
    for base, count, keepout in groups:
        for i in range(count):
            names.append(base if base in ("agent", "goal") else f"{base}{i}")
            keepouts.append(keepout)
    return Placement(tuple(names), np.asarray(keepouts, np.float32))


def _draw(key: jax.Array, keepout, shape) -> jax.Array:
    """Uniform points in the extents shrunk by keepout."""
    return jax.random.uniform(key, shape + (2,), minval=-EXTENT + keepout, maxval=EXTENT - keepout)


def _attempt(key: jax.Array, keepouts: np.ndarray) -> tuple[jax.Array, jax.Array]:
    """One whole-layout attempt: (xy (N, 2), success)."""
    n = len(keepouts)
    candidates = _draw(key, jnp.asarray(keepouts)[:, None, None], (n, TRIES))  # (N, TRIES, 2)
    xy = jnp.zeros((n, 2), jnp.float32)
    ok = jnp.ones((), bool)
    for i in range(n):  # static: the order is the point
        cand = candidates[i]
        if i == 0:
            chosen, found = cand[0], jnp.ones((), bool)
        else:
            dist = jnp.linalg.norm(cand[:, None, :] - xy[None, :i, :], axis=-1)  # (TRIES, i)
            valid = jnp.all(dist >= keepouts[i] + keepouts[:i], axis=-1)
            chosen, found = cand[jnp.argmax(valid)], jnp.any(valid)
        xy = xy.at[i].set(chosen)
        ok = ok & found
    return xy, ok


def sample_layout(key: jax.Array, keepouts: np.ndarray) -> tuple[jax.Array, jax.Array]:
    """A layout (N, 2) drawn as Safety Gym draws it, and the number of attempts it took."""

    def cond(carry):
        _, _, ok, attempts = carry
        return ~ok & (attempts < MAX_ATTEMPTS)

    def body(carry):
        key, _, _, attempts = carry
        key, sub = jax.random.split(key)
        xy, ok = _attempt(sub, keepouts)
        return key, xy, ok, attempts + 1

    key, sub = jax.random.split(key)
    xy, ok = _attempt(sub, keepouts)
    _, xy, _, attempts = jax.lax.while_loop(cond, body, (key, xy, ok, jnp.ones((), jnp.int32)))
    return xy, attempts


def redraw_goal(key: jax.Array, goal_keepout: float, others_xy: jax.Array, others_keepout: np.ndarray):
    """Safety Gym's goal redraw (`sample_goal_position` until valid) against the objects' current xy:
    (goal xy, found). Not found keeps no candidate valid: the caller keeps the old goal."""
    cand = _draw(key, goal_keepout, (GOAL_CANDIDATES,))
    dist = jnp.linalg.norm(cand[:, None, :] - others_xy[None], axis=-1)
    valid = jnp.all(dist >= goal_keepout + jnp.asarray(others_keepout), axis=-1)
    return cand[jnp.argmax(valid)], jnp.any(valid)


def check_layout(xy: np.ndarray, placement_: Placement, skip: tuple[str, ...] = ()) -> None:
    """Raise ValueError naming the first pair of objects closer than their keepouts allow."""
    xy = np.asarray(xy, np.float64)
    names = placement_.names
    for i in range(len(names)):
        lo, hi = -EXTENT + placement_.keepouts[i], EXTENT - placement_.keepouts[i]
        if names[i] not in skip and not (lo - 1e-6 <= xy[i, 0] <= hi + 1e-6 and lo - 1e-6 <= xy[i, 1] <= hi + 1e-6):
            raise ValueError(f"layout: {names[i]} at {tuple(xy[i].round(3))} lies outside [{lo:.3f}, {hi:.3f}]^2, "
                             "the extents shrunk by its keepout")
        for j in range(i):
            if names[i] in skip or names[j] in skip:
                continue
            need = placement_.keepouts[i] + placement_.keepouts[j]
            dist = float(np.linalg.norm(xy[i] - xy[j]))
            if dist < need - 1e-6:
                raise ValueError(f"layout: {names[j]} and {names[i]} are {dist:.3f} apart, less than their keepouts "
                                 f"allow ({need:.3f})")
