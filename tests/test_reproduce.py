"""reproduce.py: the plan, --dry-run, the sweeps it runs on finished run folders and the tables it renders."""

import json
import shutil

import reproduce


def _study(tiny_nav1_run, tmp_path):
    """A runs/ tree holding the tiny nav1 pipeline (one seed)."""
    runs = tmp_path / "runs"
    shutil.copytree(tiny_nav1_run, reproduce.run_folder(runs, "nav1"))
    return runs


def test_the_plan_lists_every_step_once_and_marks_finished_ones(tiny_nav1_run, tmp_path, capsys):
    runs = _study(tiny_nav1_run, tmp_path)
    steps = reproduce.plan(["nav1", "maze"], 1, reproduce.ALGOS, runs)
    # nav1 = pipeline + 6 baselines + 2 sweeps; maze = pipeline + 6 baselines + 1 sweep (every seed in each)
    assert len(steps) == 9 + 8 and len({s.name for s in steps}) == len(steps)
    assert [s.done() for s in steps[:2]] == [True, False]  # the nav1 pipeline is there, its RP is not
    # a saved sweep counts as done only when it covers every algorithm asked for
    saved = reproduce.sweep_file(runs, "nav1", "perturbation")
    saved.parent.mkdir(parents=True)
    saved.write_text(json.dumps({"algos": {"tasrl": {}, "sac": {}}}))
    sweep = next(s for s in steps if s.name == "nav1: perturbation sweep")
    assert not sweep.done()
    assert next(s for s in reproduce.plan(["nav1"], 1, ["tasrl", "sac"], runs) if s.name == sweep.name).done()
    saved.unlink()
    assert reproduce.main(["--envs", "nav1", "--seeds", "1", "--algos", "tasrl", "sac", "--runs", str(runs),
                           "--out", str(tmp_path / "paper"), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "[done] nav1: TAS-RL pipeline" in out and "[todo] nav1: perturbation sweep" in out
    assert not (tmp_path / "paper").exists()


def test_reproduce_runs_the_sweeps_and_renders_the_tables_and_the_docs_section(tiny_nav1_run, tmp_path):
    runs, out = _study(tiny_nav1_run, tmp_path), tmp_path / "paper"
    doc = tmp_path / "results.md"
    doc.write_text("# Results\n<!-- results/paper/nav1/perturbation.md -->\nold table\n<!-- end -->\ntail\n")
    args = ["--envs", "nav1", "--seeds", "1", "--algos", "tasrl", "sac", "--runs", str(runs), "--out", str(out),
            "--docs", str(doc)]
    assert reproduce.main(args) == 0
    table = (out / "nav1" / "perturbation.md").read_text()
    assert "| tasrl (paper) |" in table and "| sac |" in table
    result = json.loads((out / "nav1" / "perturbation.json").read_text())
    assert {row["algo"] for row in result["rows"]} == {"tasrl", "sac"}
    assert (out / "nav1" / "dynamics.md").exists() and (out / "README.md").exists()
    assert (out / "nav1" / "figures" / "nav1_threshold_histogram_seed0.png").exists()
    assert (out / "nav1" / "figures" / "nav1_safety_training_curves.png").exists()
    text = doc.read_text()
    assert "old table" not in text and "| tasrl (paper) |" in text and text.endswith("<!-- end -->\ntail\n")
    section = text.split("<!-- results/paper/nav1/perturbation.md -->\n")[1].split("<!-- end -->")[0]
    assert section.startswith("| algorithm |") and "#" not in section and "1.00" not in section  # violations only
    # --only tables renders again from the saved sweeps without running any step
    sweeps = reproduce.sweep_file(runs, "nav1", "perturbation")
    stamp = sweeps.stat().st_mtime_ns
    assert reproduce.main([*args, "--only", "tables"]) == 0
    assert sweeps.stat().st_mtime_ns == stamp


def test_the_index_keeps_the_envs_rendered_by_an_earlier_call(tmp_path):
    for env, sweep in (("nav1", "perturbation"), ("nav1", "dynamics"), ("maze", "perturbation")):
        (tmp_path / env / "figures").mkdir(parents=True, exist_ok=True)
        (tmp_path / env / f"{sweep}.md").write_text("| table |\n")
    page = reproduce.index_page(tmp_path, seeds=3)
    assert "- nav1 perturbation: [perturbation.md](nav1/perturbation.md)" in page
    assert "- nav1 dynamics: [dynamics.md](nav1/dynamics.md)" in page
    assert "- maze perturbation: [perturbation.md](maze/perturbation.md)" in page
    assert "nav2" not in page and "maze dynamics" not in page and "Seeds 0-2" in page
