"""Shared pytest options: `--runslow` enables tests marked `@pytest.mark.slow` (skipped by default); the
longest modules are collected first; after each test module the compiled programs are released
(tasrl_jax.driver.release_compiled)."""

import gc

import pytest


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="also run tests marked slow")


# The modules that take longest (`pytest --durations`: the car_goal1 pipeline is a third of the suite), run
# first: the suite is single-threaded compile and small-batch work, so the README runs it on two workers
# (`-n 2`, pytest-xdist, one module per worker at a time), and a long module started last would leave one
# worker idle while the other finishes it.
LONGEST_FIRST = ("test_safetygym_pipeline.py", "test_baselines.py", "test_seeds.py", "test_ahead.py",
                 "test_baselines_offline.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order
    if config.getoption("--runslow"):
        return
    skip_slow = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip_slow)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """One process runs every module's programs; without this it keeps each executable's memory maps and
    crashed inside XLA past the kernel's map limit, late in the suite."""
    yield
    from tasrl_jax.driver import release_compiled

    release_compiled()
    gc.collect()


# CI-sized budgets of a whole nav1 pipeline (seed 0); the run is shared by the tests that need one. One task
# candidate (nav1 trains 3): the tests check the stages' plumbing, test_sac_train.py the candidates.
TINY = [
    "--num-envs", "32", "--seed", "0", "--set", "task.candidates=1",
    "--set", "task.num_iterations=50", "--set", "task.log_every=25", "--set", "task.checkpoint_every=0",
    "--set", "task.eval_every=0", "--set", "adversary.num_iterations=50", "--set", "adversary.log_every=25",
    "--set", "adversary.checkpoint_every=0", "--set", "adversary.eval_every=0",
    "--set", "safety.num_iterations=2", "--set", "safety.hidden_sizes=[64,64]",
    "--set", "safety.updates_per_iteration=8", "--set", "safety.eval_episodes=50",
]


@pytest.fixture(scope="session")
def tiny_nav1_run(tmp_path_factory):
    """runs/nav1 of a tiny `train.py --stage all` (seed 0): task/, adversary/, threshold.json, safety/."""
    import train

    out = tmp_path_factory.mktemp("runs") / "nav1"
    assert train.main(["--env", "nav1", "--out", str(out), *TINY]) == 0
    return out
