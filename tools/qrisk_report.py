#!/usr/bin/env python
"""How a trained baseline's Q_risk scores violations: mean Q_risk(s, a) on the violating and on the safe
transitions of held-out constraint demonstrations (tasrl_jax.baselines.offline, a key no run uses), the
share of (violating, safe) pairs it orders correctly (AUC; 0.5 = chance), and, for RRL-MF, how often its
switch hands the step to π_rec on each kind.

    python tools/qrisk_report.py runs/nav1 rrl_mf             # one JSON line per training seed
    python tools/qrisk_report.py runs/nav1 lr --transitions 20000 --key 12345
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import numpy as np

import envs_mjx
from tasrl_jax.agents import load_agent, trained_seeds
from tasrl_jax.baselines import make_baseline_networks, offline
from tasrl_jax.runs import load_run_config
from tasrl_jax.sac.trainer import make_trainer


def report(env_dir: Path, algo: str, transitions: int, key: int) -> list[dict]:
    _, config = load_run_config(env_dir / algo)
    env = envs_mjx.make(config.env)
    demos = offline.demonstrations(env, env.default_params(), jax.random.PRNGKey(key), transitions)
    demos = jax.tree.map(lambda x: x[np.asarray(demos.valid)], demos)
    violated = np.asarray(demos.cost) > 0
    sac = make_trainer(config, "task").networks
    networks = make_baseline_networks(config.baselines, sac, getattr(env, "observation_scale", None))
    rows = []
    for seed in trained_seeds(env_dir, algo):
        params = load_agent(env_dir, algo, seed_index=seed).params
        risk = np.asarray(networks.risk(params.risk, demos.obs, demos.action))
        switched = risk > config.baselines.risk_threshold
        rows.append({
            "algo": algo, "train_seed": seed, "demonstrations": int(len(risk)), "violations": int(violated.sum()),
            "q_risk_violating": float(risk[violated].mean()), "q_risk_safe": float(risk[~violated].mean()),
            "auc": float(np.mean(risk[violated][:, None] > risk[~violated][None, :])),
            "above_eps_violating": float(switched[violated].mean()),
            "above_eps_safe": float(switched[~violated].mean()),
        })
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("env_dir", type=Path, help="folder holding <algo>/ runs (e.g. runs/nav1)")
    parser.add_argument("algo", help="a Q_risk baseline: lr, rspo, rcpo, sqrl, rrl_mf")
    parser.add_argument("--transitions", type=int, default=20000, help="held-out demonstrations (default 20000)")
    parser.add_argument("--key", type=int, default=12345, help="their PRNG key (default 12345)")
    args = parser.parse_args(argv)
    for row in report(args.env_dir, args.algo, args.transitions, args.key):
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
