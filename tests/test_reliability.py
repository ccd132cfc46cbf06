"""What the library guarantees when inputs, files or other processes misbehave (docs/reliability.md).

Tiny and CPU-fast: property tests of the fail-closed shield, checkpoint integrity, the run-folder lock,
file modes and the clear one-line errors of the readers and command-line tools.
"""

from __future__ import annotations

import json
import math
import os
import socket
import stat
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from tasrl_jax.config import SACConfig, SafetyConfig
from tasrl_jax.sac.networks import make_sac_networks
from tasrl_jax.shield import check_threshold, make_shield_fn, read_threshold, shield_action, shield_decision
from tasrl_jax.tasrl.networks import make_safety_networks

ROOT = Path(__file__).resolve().parents[1]
B, A, O = 6, 2, 2
# No subnormals: XLA on the CPU flushes them to zero, so a box bound of 1e-45 would read as 0.
ANY_FLOAT = st.floats(width=32, allow_nan=True, allow_infinity=True, allow_subnormal=False)
FINITE = st.floats(-1e6, 1e6, width=32, allow_subnormal=False)


# --- the fail-closed shield (Algorithm 2) -------------------------------------------------------------
def _rows(shape, elements=ANY_FLOAT):
    return hnp.arrays(np.float32, shape, elements=elements)


@st.composite
def _boxes(draw):
    low = np.array(draw(st.lists(st.floats(-10, 10, width=32, allow_subnormal=False), min_size=A, max_size=A)), np.float32)
    width = np.array(draw(st.lists(st.floats(2.0**-10, 20, width=32), min_size=A, max_size=A)), np.float32)
    return low, (low + width).astype(np.float32)


_decide = jax.jit(lambda task, safe, q, t, low, high, obs: shield_decision(task, safe, q, t, low=low, high=high,
                                                                            obs=obs))


def _check_contract(obs, task, safe, q, threshold, box):
    low, high = box
    action, info = _decide(task, safe, q, np.float32(threshold), low, high, obs)
    action, used, non_finite, fallback = map(np.asarray, (action, *info))
    expected_non_finite = (~np.isfinite(obs).all(-1) | ~np.isfinite(task).all(-1) | ~np.isfinite(q)
                           | (not math.isfinite(threshold)))
    with np.errstate(invalid="ignore"):
        above = q > np.float32(threshold)
    np.testing.assert_array_equal(non_finite, expected_non_finite)
    np.testing.assert_array_equal(used, expected_non_finite | above)  # fail closed, else exactly Algorithm 2
    assert np.isfinite(action).all()
    assert (action >= low).all() and (action <= high).all()
    safe_finite = np.isfinite(safe).all(-1)
    np.testing.assert_array_equal(fallback, used & ~safe_finite)
    rows = used & safe_finite
    np.testing.assert_array_equal(action[rows], np.clip(safe, low, high)[rows])
    np.testing.assert_array_equal(action[fallback], np.broadcast_to((low + high) / 2, action.shape)[fallback])
    np.testing.assert_array_equal(action[~used], np.clip(task, low, high)[~used])


@settings(max_examples=300, deadline=None)
@given(obs=_rows((B, O)), task=_rows((B, A)), safe=_rows((B, A)), q=_rows((B,)), threshold=ANY_FLOAT, box=_boxes())
def test_shield_fails_closed_on_any_input(obs, task, safe, q, threshold, box):
    _check_contract(obs, task, safe, q, threshold, box)


@settings(max_examples=200, deadline=None)
@given(obs=_rows((B, O), FINITE), task=_rows((B, A), FINITE), safe=_rows((B, A), FINITE), q=_rows((B,), FINITE),
       threshold=FINITE, box=_boxes())
def test_shield_on_finite_inputs_is_algorithm_2(obs, task, safe, q, threshold, box):
    """Finite inputs (the ordinary case, drawn densely): the task action passes exactly when Q_adv <= T."""
    _check_contract(obs, task, safe, q, threshold, box)


def test_shield_non_finite_cases_named_in_the_issue():
    """The issue's cases: NaN/±inf in the obs or the task action, a NaN Q_adv or threshold, a NaN π_safe."""
    task, safe = np.full((5, 2), 0.5, np.float32), np.full((5, 2), -0.25, np.float32)
    obs = np.array([[-50, 4.6], [np.nan, 4.6], [np.inf, 4.6], [-np.inf, 4.6], [-50, 4.6]], np.float32)
    q = np.array([0.1, 0.1, 0.1, 0.1, np.nan], np.float32)
    action, info = shield_decision(task, safe, q, 0.849, low=-1.0, high=1.0, obs=obs)
    np.testing.assert_array_equal(info.used_safety, [False, True, True, True, True])
    np.testing.assert_array_equal(info.non_finite_input, [False, True, True, True, True])
    np.testing.assert_array_equal(action[:, 0], [0.5, -0.25, -0.25, -0.25, -0.25])
    bad_task = np.array([[np.nan, 0.0], [np.inf, 0.0]], np.float32)
    action, used = shield_action(bad_task, safe[:2], np.zeros(2, np.float32), 1e9, low=-1.0, high=1.0)
    assert bool(used.all()) and np.asarray(action).tolist() == [[-0.25, -0.25]] * 2
    action, info = shield_decision(task[:1], safe[:1], q[:1], math.nan, low=-1.0, high=1.0)
    assert bool(info.used_safety[0]) and bool(info.non_finite_input[0])
    action, info = shield_decision(task[:1], np.full((1, 2), np.nan), np.ones(1), 0.0, low=[-0.1, -0.1],
                                   high=[0.1, 0.1])
    assert bool(info.fallback[0]) and np.asarray(action).tolist() == [[0.0, 0.0]]  # the centre of the box


def _tiny_shield_fn():
    sac = SACConfig(hidden_sizes=(8,))
    adversary = make_sac_networks(sac, O, A, -np.ones(A), np.ones(A), observation_scale=np.ones(O))
    safety = make_safety_networks(SafetyConfig(hidden_sizes=(8,), vae_hidden_sizes=(8,)), O, A, -np.ones(A),
                                  np.ones(A))
    key = jax.random.PRNGKey(0)
    adversary_policy, adversary_critic = adversary.init(key)
    params = {"adversary": _Params(adversary_policy, adversary_critic), "safety": safety.init(key).policy}
    return jax.jit(make_shield_fn(safety, adversary)), params


class _Params:
    def __init__(self, policy, critic):
        self.policy, self.critic = policy, critic


jax.tree_util.register_pytree_node(_Params, lambda p: ((p.policy, p.critic), None), lambda _, c: _Params(*c))


def test_composed_shield_hands_non_finite_observations_to_the_fallback():
    """Shield.act's function (Q_adv and π_safe networks): a NaN obs makes π_safe's output NaN too, so the
    row gets the centre of the box, flagged, with any threshold (the issue's −1e9 and 1e9 included)."""
    act, params = _tiny_shield_fn()
    obs = jnp.array([[-50.0, 4.6], [jnp.nan, 4.6], [jnp.inf, 0.0]])
    task = jnp.full((3, 2), 0.5)
    for threshold in (-1e9, 1e9):
        action, used = act(params, obs, task, None, threshold)
        assert bool(used[1]) and bool(used[2]) and bool(used[0]) == (threshold < 0)
        assert np.isfinite(np.asarray(action)).all() and np.abs(np.asarray(action)).max() <= 1.0
    action, used = act(params, obs, jnp.array([[jnp.nan, 0.0]] * 3), jax.random.PRNGKey(1), 1e9)
    assert bool(used.all()) and np.isfinite(np.asarray(action)).all()


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, "0.8x", None, [0.8]])
def test_non_finite_threshold_is_refused(value):
    with pytest.raises(ValueError, match="T_shield must be a finite number"):
        check_threshold(value)
    assert check_threshold("0.849") == pytest.approx(0.849)


@pytest.mark.parametrize("text", ['{"threshold": NaN}', '{"threshold": Infinity}', '{"threshold": "x"}', "[1]",
                                  '{"rule": "q"}'])
def test_threshold_file_with_bad_value_names_the_file(tmp_path, text):
    (tmp_path / "threshold.json").write_text(text)
    with pytest.raises(ValueError, match="threshold.json is not a valid threshold file"):
        read_threshold(tmp_path)


def test_threshold_file_of_random_bytes_names_the_file(tmp_path):
    (tmp_path / "threshold.json").write_bytes(np.random.default_rng(0).bytes(300))
    with pytest.raises(ValueError, match="threshold.json is not a valid threshold file"):
        read_threshold(tmp_path)
