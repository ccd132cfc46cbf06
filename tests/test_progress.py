"""The metrics writer's TensorBoard event files: the same tags and values as metrics.csv."""

import csv
import math
import struct
from pathlib import Path

from tensorboardX.proto import event_pb2

from tasrl_jax.progress import MetricsWriter, lane_columns, lane_name, progress_line, seed_mean


def read_scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    """tag -> [(step, value)] from every event file in folder (TFRecord framing, read without TensorFlow)."""
    scalars: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(folder.glob("events.out.tfevents.*")):
        data = path.read_bytes()
        offset = 0
        while offset < len(data):
            (length,) = struct.unpack("<Q", data[offset:offset + 8])
            event = event_pb2.Event.FromString(data[offset + 12:offset + 12 + length])
            offset += 12 + length + 4
            for value in event.summary.value:
                scalars.setdefault(value.tag, []).append((event.step, value.simple_value))
    return scalars


def rows(seed, iterations):
    return [{"iteration": it, "seed": seed, "env_steps": 64 * it, "return": -10.0 * it + seed,
             "eval_violation_rate": 0.5 if it % 2 == 0 else math.nan, "stage": "task"} for it in iterations]


def test_event_files_hold_the_csv_columns_per_seed_and_follow_a_resume(tmp_path):
    writer = MetricsWriter(tmp_path)
    writer.write(rows(0, [1, 2, 3]) + rows(1, [1, 2, 3]))
    writer.close()
    with open(tmp_path / "metrics.csv") as handle:
        columns = next(csv.reader(handle))
    numeric = [c for c in columns if c not in ("iteration", "seed", "stage")]

    for seed in (0, 1):
        scalars = read_scalars(tmp_path / "tensorboard" / f"seed_{seed}")
        assert sorted(scalars) == sorted(numeric)
        assert scalars["return"] == [(1, -10.0 + seed), (2, -20.0 + seed), (3, -30.0 + seed)]
        assert scalars["env_steps"] == [(1, 64.0), (2, 128.0), (3, 192.0)]
        assert scalars["eval_violation_rate"] == [(2, 0.5)]  # NaN = not measured: no point

    # A resume from the checkpoint at iteration 2 drops iteration 3 from the event files too.
    resumed = MetricsWriter(tmp_path, resume_from=2)
    resumed.write(rows(0, [3]))
    resumed.close()
    assert read_scalars(tmp_path / "tensorboard" / "seed_0")["return"] == [(1, -10.0), (2, -20.0), (3, -30.0)]
    assert read_scalars(tmp_path / "tensorboard" / "seed_1")["return"] == [(1, -9.0), (2, -19.0)]


def test_the_progress_mean_skips_seeds_without_a_value_and_shows_a_dash_when_none_has_one(recwarn):
    """An iteration in which no 1 000-step car episode ended has no return in any seed: "-", no warning."""
    rows = [{"return": math.nan}, {"return": 2.0}, {"return": 4.0}]
    assert seed_mean(rows, "return") == 3.0
    assert math.isnan(seed_mean(rows[:1], "return"))
    assert progress_line("[x]", [("return", seed_mean(rows[:1], "return"), ".1f")]) == "[x] | return -"
    assert not recwarn.list


def test_rows_name_the_training_seed_and_candidate_and_an_old_run_resumes_renamed(tmp_path):
    """`train.py --seed 3 --seeds 2` with 2 candidates per seed trains stack rows 0-3: seeds 3, 3, 4, 4,
    candidates 0, 1, 0, 1. A run written when `seed` held the stack row resumes with its kept rows
    renamed, so the file has one naming throughout."""
    assert [lane_columns(lane, 3, 2) for lane in range(4)] == [
        {"seed": 3, "candidate": 0}, {"seed": 3, "candidate": 1}, {"seed": 4, "candidate": 0},
        {"seed": 4, "candidate": 1}]
    assert lane_columns(1, 3) == {"seed": 4}
    assert lane_name({"seed": 4, "candidate": 1}) == "seed 4 candidate 1" and lane_name({"seed": 4}) == "seed 4"

    old = MetricsWriter(tmp_path)  # stack rows as seeds
    old.write([dict(r, seed=lane) for lane in range(4) for r in rows(0, [1, 2])])
    old.close()
    resumed = MetricsWriter(tmp_path, resume_from=1, first_seed=3, candidates=2)
    resumed.write([{"iteration": 2, **lane_columns(lane, 3, 2), "env_steps": 128, "return": -20.0,
                    "eval_violation_rate": 0.5, "stage": "task"} for lane in range(4)])
    resumed.close()
    with open(tmp_path / "metrics.csv") as handle:
        kept = list(csv.DictReader(handle))
    assert [(r["iteration"], r["seed"], r["candidate"]) for r in kept] == [
        ("1", "3", "0"), ("1", "3", "1"), ("1", "4", "0"), ("1", "4", "1"),
        ("2", "3", "0"), ("2", "3", "1"), ("2", "4", "0"), ("2", "4", "1")]
    assert sorted(p.name for p in (tmp_path / "tensorboard").iterdir()) == [
        "seed_3_candidate_0", "seed_3_candidate_1", "seed_4_candidate_0", "seed_4_candidate_1"]
    assert read_scalars(tmp_path / "tensorboard" / "seed_4_candidate_1")["return"] == [(1, -10.0), (2, -20.0)]
