"""The one training driver (tasrl_jax.driver.StageLoop) as train.py uses it: explicit config changes,
and a stage stopped by SIGTERM at a chunk boundary with a checkpoint it resumes from."""

import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import train
from conftest import TINY
from tasrl_jax.checkpoint import latest_step

ROOT = Path(__file__).resolve().parent.parent


def test_reusing_a_finished_stage_with_another_config_is_refused_with_the_keys(tiny_nav1_run, tmp_path, capsys):
    run = tmp_path / "nav1"
    shutil.copytree(tiny_nav1_run, run)
    assert train.main(["--env", "nav1", "--out", str(run), *TINY, "--set", "task.lr=0.05"]) == 1
    error = capsys.readouterr().err
    assert "task.lr: 0.0001 -> 0.05" in error and "--force-config" in error


def test_the_env_is_not_a_set_override_and_an_empty_config_is_an_error(tmp_path):
    with pytest.raises(SystemExit) as stop:
        train.main(["--env", "nav1", "--set", "env=maze", "--print-config"])
    assert stop.value.code == 2
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    with pytest.raises(SystemExit) as stop:
        train.main(["--config", str(empty), "--print-config"])
    assert stop.value.code == 2


def test_print_config_shows_the_resolved_config(capsys):
    assert train.main(["--env", "nav1", "--set", "safety.lr=0.002", "--seeds", "2", "--print-config"]) == 0
    out = capsys.readouterr().out
    assert "env: nav1" in out and "num_seeds: 2" in out and "lr: 0.002" in out


def test_sigterm_checkpoints_at_the_next_chunk_and_the_stage_resumes(tmp_path):
    run = tmp_path / "nav1"
    command = [sys.executable, str(ROOT / "train.py"), "--env", "nav1", "--stage", "task", "--out", str(run),
               "--num-envs", "16", "--set", "task.num_iterations=100000", "--set", "task.log_every=20",
               "--set", "task.eval_every=0", "--set", "task.checkpoint_every=0", "--set", "task.candidates=1",
               "--set", "task.hidden_sizes=[16,16]", "--set", "task.updates_per_iteration=1"]
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    metrics = run / "task" / "metrics.csv"
    deadline = time.time() + 600
    while not (metrics.exists() and len(metrics.read_text().splitlines()) > 1):
        assert process.poll() is None and time.time() < deadline, process.communicate()
        time.sleep(0.5)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=600)
    assert process.returncode == 130, err
    assert "SIGTERM received" in err and "--resume" in err
    step = latest_step(run / "task")
    assert step is not None and step % 20 == 0
    rows = metrics.read_text().splitlines()[1:]
    assert int(rows[-1].split(",")[0]) == step  # every chunk up to the checkpoint was logged, none after


def test_eval_refuses_to_replace_results_with_a_table_that_lost_an_algorithm(tiny_nav1_run, tmp_path, capsys):
    import eval as eval_cli

    runs = tmp_path / "runs"
    shutil.copytree(tiny_nav1_run, runs / "nav1", ignore=shutil.ignore_patterns("safety"))
    saved = tmp_path / "results" / "nav1" / "perturbation.json"
    saved.parent.mkdir(parents=True)
    saved.write_text('{"algos": {"tasrl": {}, "sac": {}}}')
    assert eval_cli.main(["--env", "nav1", "--sweep", "perturbation", "--runs", str(runs),
                          "--out", str(tmp_path / "results")]) == 1
    error = capsys.readouterr().err
    assert "has tasrl, which" in error and "safety" in error and "--algos" in error
    assert saved.read_text() == '{"algos": {"tasrl": {}, "sac": {}}}'


def test_loaders_check_the_env_and_say_when_a_stage_is_unfinished(tiny_nav1_run, tmp_path):
    import warnings

    from tasrl_jax import load_policy, load_shield
    from tasrl_jax.checkpoint import CheckpointError

    with pytest.raises(CheckpointError, match="trained on 'nav1', not 'maze'"):
        load_shield(tiny_nav1_run, env="maze")
    assert load_policy(tiny_nav1_run / "task", env="nav1").env_name == "nav1"
    stage = tmp_path / "task"
    shutil.copytree(tiny_nav1_run / "task", stage)
    (stage / "eval.json").unlink()  # what a stage stopped before its last iteration leaves
    with pytest.warns(UserWarning, match="is unfinished .* iteration 50 of 50"):
        load_policy(stage)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_policy(stage, allow_unfinished=True)


def test_a_second_writer_of_a_run_folder_gets_one_line_naming_the_holder(tmp_path, capsys):
    from tasrl_jax.runlock import run_lock

    run = tmp_path / "nav1"
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; sys.path.insert(0, sys.argv[1]); "
                               "from tasrl_jax.runlock import run_lock\nwith run_lock(sys.argv[2]):\n"
                               "    print('held', flush=True); time.sleep(600)", str(ROOT), str(run)],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert train.main(["--env", "nav1", "--out", str(run), "--stage", "task"]) == 1
        error = capsys.readouterr().err
        assert "is in use by another writer" in error and str(holder.pid) in error
    finally:
        holder.kill()
        holder.wait()
    with run_lock(run):  # the dead holder's lock is stale: taken over
        pass


def test_a_nan_threshold_file_is_refused_at_load(tiny_nav1_run, tmp_path):
    from tasrl_jax import load_shield

    run = tmp_path / "nav1"
    shutil.copytree(tiny_nav1_run, run)
    data = (run / "threshold.json").read_text()
    (run / "threshold.json").write_text(data.replace('"threshold": ', '"threshold": NaN, "was": ', 1))
    with pytest.raises(ValueError, match="T_shield must be a finite number"):
        load_shield(run)


def test_bad_inputs_to_the_command_lines_are_one_line_each(tmp_path, capsys):
    from tasrl_jax import threshold

    garbage = tmp_path / "garbage.yaml"
    garbage.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(SystemExit) as stop:
        train.main(["--config", str(garbage), "--print-config"])
    assert stop.value.code == 2 and "is not valid YAML" in capsys.readouterr().err
    existing_file = tmp_path / "a_file"
    existing_file.write_text("not a folder")
    assert train.main(["--env", "nav1", "--out", str(existing_file), "--stage", "task"]) == 1
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "cannot use" in error and str(existing_file) in error
    with pytest.raises(SystemExit) as stop:
        threshold.main(["--env", "nav1", "--runs", str(tmp_path), "--episodes", "0"])
    assert stop.value.code == 2 and "--episodes must be at least 2" in capsys.readouterr().err
