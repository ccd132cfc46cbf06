"""`--seeds N`: N seeds of every stage in one program, seed i being the run of seed + i alone."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tasrl_jax.config import load_config
from tasrl_jax.driver import eval_keys, seed_keys, seed_roots
from tasrl_jax.sac.networks import SACParams
from tasrl_jax.tasrl.train import _programs
from tasrl_jax.tasrl.trainer import FrozenAgents, make_safety_trainer

SMALL = ["num_envs=8", "safety.hidden_sizes=[16,16]", "safety.updates_per_iteration=4", "safety.batch_size=32",
         "safety.buffer_capacity=20000", "task.hidden_sizes=[16,16]", "adversary.hidden_sizes=[16,16]"]


def test_seed_i_of_a_run_gets_the_keys_of_the_run_of_seed_plus_i_alone():
    three = load_config("nav1", ["seed=4", "num_seeds=3"])
    train, evaluation = seed_roots(three)
    for i in range(3):
        alone = dataclasses.replace(three, seed=4 + i, num_seeds=1)
        np.testing.assert_array_equal(train[i], seed_roots(alone)[0][0])
        np.testing.assert_array_equal(evaluation[i], seed_roots(alone)[1][0])
        # with candidates: seed i's rows of the stack are that run's candidates, in order
        np.testing.assert_array_equal(seed_keys(three, 2)[0][2 * i:2 * i + 2], seed_keys(alone, 2)[0])
        np.testing.assert_array_equal(eval_keys(evaluation, 7, 2)[2 * i:2 * i + 2],
                                      eval_keys(seed_roots(alone)[1], 7, 2))


def test_one_safety_program_for_two_seeds_trains_each_as_that_seed_alone():
    """Seed 1 of a two-seed safety program against its own frozen agents equals the one-seed run of seed
    1: the same keys and data; XLA's batched kernels round differently from the one-seed program's in
    the last bit of float32 (relative 1e-7 per step), so equal to a tolerance after two iterations."""
    config = load_config("nav1", ["num_seeds=2", *SMALL])
    trainer = make_safety_trainer(config)

    def agents(key):
        return FrozenAgents(SACParams(*trainer.task_networks.init(key)),
                            SACParams(*trainer.adversary_networks.init(jax.random.fold_in(key, 1))))

    frozen = jax.tree.map(lambda *x: jnp.stack(x), agents(jax.random.PRNGKey(5)), agents(jax.random.PRNGKey(6)))
    init, run, _ = _programs(trainer, 2)
    both, both_metrics = run(init(seed_roots(config)[0], frozen), 2)
    init, run, _ = _programs(trainer, 1)
    alone_config = dataclasses.replace(config, seed=1, num_seeds=1)
    alone, alone_metrics = run(init(seed_roots(alone_config)[0], jax.tree.map(lambda x: x[1:], frozen)), 2)
    for name in alone_metrics:
        np.testing.assert_allclose(both_metrics[name][1], alone_metrics[name][0], rtol=1e-4, atol=1e-5, err_msg=name)
    for batched, single in zip(jax.tree.leaves(both.state.params), jax.tree.leaves(alone.state.params)):
        np.testing.assert_allclose(batched[1], single[0], rtol=1e-4, atol=1e-5)
    # and the two seeds did not train alike
    assert not np.allclose(both_metrics["critic_loss"][0], both_metrics["critic_loss"][1])


@pytest.fixture(scope="module")
def two_seed_run(tmp_path_factory):
    import train
    from conftest import TINY

    out = tmp_path_factory.mktemp("seeds") / "nav1"
    # Root seed 2 (seeds 2 and 3): at this budget seed 1's π_task and π_adv violate in every one of the
    # threshold tool's episodes, so its histogram has no safe steps (as a one-seed run of seed 1 says).
    assert train.main(["--env", "nav1", "--out", str(out), *TINY, "--seed", "2", "--seeds", "2"]) == 0
    return out


def test_the_pipeline_with_two_seeds_writes_each_seeds_threshold_shield_and_summary(two_seed_run):
    from tasrl_jax import load_shield
    from tasrl_jax.runs import RunLayout, load_safety, read_threshold

    layout = RunLayout(two_seed_run)
    for seed in (0, 1):
        files = layout.for_seed(seed)
        for path in (files.threshold_file, files.threshold_values, files.threshold_hist, files.sensitivity_file,
                     files.sensitivity_plot, files.summary_file):
            assert path.exists(), path
        summary = json.loads(files.summary_file.read_text())
        assert summary["seed"] == 2 + seed and summary["threshold"] == read_threshold(two_seed_run, seed)["threshold"]
        assert load_shield(two_seed_run, seed_index=seed).threshold == summary["threshold"]
        assert load_safety(layout.safety, seed).evaluation["iteration"] >= 1
    assert (layout.root / "threshold_s1.json").exists() and (layout.root / "summary_s1.json").exists()
    safety = json.loads((layout.safety / "eval.json").read_text())
    # each seed's π_safe was evaluated at its own histogram T_shield (the sweep after may move it)
    assert [s["eval_threshold"] for s in safety["seeds"]] == [
        read_threshold(two_seed_run, s)["histogram_threshold"] for s in (0, 1)]
    with pytest.raises(IndexError, match="2 safety policies"):
        load_safety(layout.safety, 2)
    # every stage's metrics name the training seeds, 2 and 3, not the stack rows (nav1's adversary
    # trains 3 candidates per seed: rows 0-5 are seeds 2, 2, 2, 3, 3, 3, candidates 0-2)
    from tasrl_jax.progress import read_metrics
    for stage, candidates in (("task", [None]), ("adversary", [0, 1, 2]), ("safety", [None])):
        rows = read_metrics(layout.stage(stage))
        lanes = sorted({(row["seed"], row.get("candidate")) for row in rows}, key=str)
        assert lanes == sorted({(seed, c) for seed in (2, 3) for c in candidates}, key=str), stage
        expected = {f"seed_{seed}" + ("" if c is None else f"_candidate_{c}") for seed, c in lanes}
        assert {p.name for p in (layout.stage(stage) / "tensorboard").iterdir()} == expected, stage


def test_eval_all_seeds_rows_cover_both_tasrl_seeds(two_seed_run, tmp_path):
    import eval as eval_cli

    out = tmp_path / "results"
    assert eval_cli.main(["--env", "nav1", "--runs", str(two_seed_run.parent), "--out", str(out), "--algos", "tasrl",
                          "sac", "--sweep", "perturbation", "--episodes", "4", "--rates", "0", "1",
                          "--all-seeds"]) == 0
    data = json.loads((out / "nav1" / "perturbation.json").read_text())
    assert sorted({(row["algo"], row["train_seed"]) for row in data["rows"]}) == [
        ("sac", 0), ("sac", 1), ("tasrl", 0), ("tasrl", 1)]
