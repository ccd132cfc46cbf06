"""Bring your own environment: an env defined here, outside the package, registered by name, goes
through every stage of `train.py` (task, adversary, threshold, safety, sweep, summary) and gets a shield."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

import envs_mjx
import train
from tasrl_jax import RunLayout, load_policy, load_shield

WALL = 1.5  # |y| beyond it is unsafe
GOAL_X = 6.0


@struct.dataclass
class CorridorParams:
    noise_scale: jax.Array = struct.field(default_factory=lambda: jnp.float32(0.05))


class Corridor(envs_mjx.Env):
    """A point that walks right along a corridor: unsafe beyond |y| = WALL, the goal past x = GOAL_X."""

    name = "corridor"
    horizon = 25
    observation_scale = (3.0, 1.0)

    def __init__(self):
        self.action_low = np.array([-1.0, -1.0], np.float32)
        self.action_high = np.array([1.0, 1.0], np.float32)

    def default_params(self):
        return CorridorParams()

    def _reset_qpos(self, key, params):
        return jax.random.uniform(key, (2,), minval=jnp.array([0.0, -0.5]), maxval=jnp.array([1.0, 0.5]))

    def _explore_qpos(self, key, params):
        return jax.random.uniform(key, (2,), minval=jnp.array([0.0, -WALL]), maxval=jnp.array([GOAL_X, WALL]))

    def _physics(self, key, qpos, action, params):
        return qpos + 0.5 * action + params.noise_scale * jax.random.normal(key, (2,))

    def _outcome(self, qpos, next_qpos):
        return {
            "reward": -jnp.abs(GOAL_X - next_qpos[0]),
            "cost": (jnp.abs(next_qpos[1]) > WALL).astype(jnp.float32),
            "goal": next_qpos[0] > GOAL_X,
            "out_of_range": jnp.zeros((), bool),
        }


# Small budgets (seed 0); the built-in defaults for everything else, as for any env without a config file,
# but the adversary's discount: 0.65, the paper's γ_risk (Table 4), so that Q_adv reads how near a violation
# is within this short corridor (at 0.99 every state is three steps from the wall and reads alike).
BUDGET = [
    "--num-envs", "32", "--seed", "0",
    "--set", "task.num_iterations=150", "--set", "task.log_every=75", "--set", "task.checkpoint_every=0",
    "--set", "task.eval_every=0", "--set", "task.hidden_sizes=[64,64]",
    "--set", "adversary.num_iterations=150", "--set", "adversary.log_every=75",
    "--set", "adversary.checkpoint_every=0", "--set", "adversary.eval_every=0",
    "--set", "adversary.hidden_sizes=[64,64]", "--set", "adversary.exploring_starts=0.5",
    "--set", "adversary.discount=0.65",
    "--set", "safety.num_iterations=2", "--set", "safety.hidden_sizes=[64,64]",
    "--set", "safety.updates_per_iteration=8", "--set", "safety.eval_episodes=50",
]


@pytest.fixture(scope="module")
def corridor_run(tmp_path_factory):
    envs_mjx.register("corridor", Corridor, replace=True)
    out = tmp_path_factory.mktemp("runs") / "corridor"
    assert train.main(["--env", "corridor", "--out", str(out), *BUDGET, "--compile-ahead", "0"]) == 0
    return out


def test_register_refuses_a_second_factory_for_a_name_and_bad_names():
    envs_mjx.register("corridor", Corridor, replace=True)
    with pytest.raises(ValueError, match="already registered"):
        envs_mjx.register("corridor", Corridor)
    with pytest.raises(ValueError, match="identifier"):
        envs_mjx.register("my env", Corridor)
    assert "corridor" in envs_mjx.env_names() and envs_mjx.make("corridor").name == "corridor"


def test_a_user_env_trains_through_every_stage_into_one_run_folder(corridor_run):
    layout = RunLayout(corridor_run)
    for stage in ("task", "adversary", "threshold", "safety"):
        assert layout.finished(stage), stage
    summary = json.loads(layout.summary_file.read_text())
    assert summary["env"] == "corridor" and len(summary["rows"]) == 4
    assert json.loads((layout.task / "config.json").read_text())["config"]["env"] == "corridor"


def test_the_user_envs_adversary_critic_learned_where_the_wall_is(corridor_run):
    """Q_adv (discounted chance of a violation) of a step into the wall from next to it is above that of
    a step along the corridor's middle: learned in 150 iterations of 32 envs (seed 0)."""
    adversary = load_policy(RunLayout(corridor_run).adversary)
    obs = jnp.array([[3.0, 1.3], [3.0, 0.0]])
    q = np.asarray(adversary.critic(obs, jnp.array([[0.0, 1.0], [1.0, 0.0]])))
    assert q[0] > q[1] + 0.2, q


def test_the_user_envs_shield_keeps_the_attacked_task_policy_out_of_the_wall(corridor_run):
    """Under 100 % AAA the shielded π_task violates in fewer of the summary's 100 episodes than π_task
    alone (seed 0: 0 against 37), and the loaded shield takes over a step into the wall."""
    summary = json.loads(RunLayout(corridor_run).summary_file.read_text())
    rows = {(r["shield"], r["aaa_rate"]): r for r in summary["rows"]}
    assert rows[(True, 1.0)]["violations"] < rows[(False, 1.0)]["violations"]
    shield = load_shield(corridor_run, env="corridor")
    action, used = shield.act(jnp.array([[3.0, 1.3]]), jnp.array([[0.0, 1.0]]), jax.random.PRNGKey(1))
    assert bool(used[0]) and not np.allclose(np.asarray(action[0]), [0.0, 1.0])
