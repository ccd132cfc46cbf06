"""The paper's safe-RL baselines on task SAC: RP, LR, RSPO, RCPO, SQRL, RRL-MF.

    python train.py --env nav1 --algo lr            # -> runs/nav1/lr/ ; --algo all trains every one
    agent = tasrl_jax.agents.load_agent("runs/nav1", "sqrl")
    action = agent.propose(agent.params, obs, key)   # the algorithm's own (deterministic) action
    policy = tasrl_jax.load_policy("runs/nav1/lr")   # its π alone (policy.critic = the task critics)

networks.py and losses.py are the pieces, trainer.py the pure algorithm (one SACTrainer subclass),
train.py the stage driver; tasrl_jax.runs loads their run folders and tasrl_jax.agents their agents.
"""

from tasrl_jax.baselines.networks import (
    BaselineNetworks,
    make_baseline_networks,
    recovery_switch,
    rejection_index,
    rejection_sample,
)
from tasrl_jax.baselines.train import run_baseline
from tasrl_jax.baselines.trainer import (
    BaselineParams,
    BaselineTrainer,
    BaselineTrainingState,
    make_act_fns,
    make_baseline_trainer,
    params_of_state,
)
from tasrl_jax.config import BASELINE_ALGORITHMS

ALGORITHMS = ("sac",) + BASELINE_ALGORITHMS  # every baseline row of Tables 6–8

__all__ = [
    "ALGORITHMS", "BaselineNetworks", "BaselineParams", "BaselineTrainer", "BaselineTrainingState", "make_act_fns",
    "make_baseline_networks", "make_baseline_trainer", "params_of_state", "recovery_switch", "rejection_index",
    "rejection_sample", "run_baseline",
]
