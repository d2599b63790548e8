"""The evaluation CLI and the model-card writer, on a tiny (untrained) model and real MuJoCo episodes."""

import json

import pytest

from client import card, evaluate, grid
from compdiffuser import episodes
from compdiffuser.planner import Planner


def test_evaluate_report_figures_and_card(model_dir, tmp_path):
    out = tmp_path / "report.json"
    figures = tmp_path / "figures"
    code = evaluate.main(
        [
            "--model",
            str(model_dir.parent),
            "--episodes-per-task",
            "1",
            "--seeds",
            "0",
            "1",
            "--num-candidates",
            "1",
            "--denoise-steps",
            "1",
            "--json",
            str(out),
            "--figures",
            str(figures),
            "--no-progress",
        ]
    )
    assert code == 0
    report = json.loads(out.read_text())
    assert report["model"] == "tiny" and report["seeds"] == [0, 1] and len(report["episodes"]) == 10
    assert set(report["success_by_task"]) == {"1", "2", "3", "4", "5"}
    assert 0.0 <= report["success_mean"] <= 100.0 and report["plan_latency_p50_s"] > 0
    assert report["command"].startswith("python -m client.evaluate --model")
    assert report["command"].endswith("--no-progress --control waypoints --route off")  # the defaults it ran under
    # One figure per task (seed 0, episode 0), plus the first failure of a task whose first episode succeeded.
    outcome = {(e["seed"], e["task"]): e["success"] for e in report["episodes"]}
    expected = [f"tiny-task{t}.png" for t in range(1, 6)]
    expected += [f"tiny-task{t}-first-failure.png" for t in range(1, 6) if outcome[0, t] and not outcome[1, t]]
    assert sorted(p.name for p in figures.iterdir()) == sorted(expected)
    reset_seeds = {e["reset_seed"] for e in report["episodes"]}
    assert len(reset_seeds) == 10  # every (seed, task, episode) has its own reset

    assert card.main([str(model_dir), str(out)]) == 0
    text = (model_dir / "card.md").read_text()
    assert "## Evaluation" in text and report["command"] in text
    assert "| autoregressive | off | waypoints, one plan |" in text
    Planner.load(model_dir)  # the card's new hash was written into the manifest


def test_some_tasks_a_guidance_override_and_one_replayed_episode(model_dir, tmp_path, capsys):
    out = tmp_path / "report.json"
    common = ["--model", str(model_dir), "--num-candidates", "1", "--denoise-steps", "1", "--guidance-weight", "1.0"]
    common.append("--no-progress")
    args = [*common, "--tasks", "2", "4", "--seeds", "3", "--episodes-per-task", "1"]
    assert evaluate.main([*args, "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert set(report["success_by_task"]) == {"2", "4"} and len(report["episodes"]) == 2
    assert "--guidance-weight 1.0" in report["command"]

    figures = tmp_path / "replay"
    assert evaluate.main([*common, "--replay", "3", "4", "0", "--figures", str(figures)]) == 0
    episode = next(e for e in report["episodes"] if e["task"] == 4)
    printed = capsys.readouterr().out
    assert f"(reset seed {episode['reset_seed']})" in printed
    assert ("success" if episode["success"] else "failure") in printed.split("reset seed")[1]
    assert len(list(figures.glob("tiny-seed3-task4-episode0-plan*.png"))) == 1 + episode["replans"]


def test_grid_writes_every_cell_and_resumes(model_dir, tmp_path, capsys):
    out = tmp_path / "grid"
    args = ["--model", str(model_dir), "--candidates", "1", "2", "--steps", "1", "2", "--episodes-per-task", "1"]
    args += ["--tasks", "1", "--out", str(out), "--no-progress"]
    assert grid.main(args) == 0
    assert sorted(p.name for p in out.glob("*.json")) == ["c1-s1.json", "c1-s2.json", "c2-s1.json", "c2-s2.json"]
    cell = json.loads((out / "c2-s1.json").read_text())
    assert (cell["num_candidates"], cell["denoise_steps"], cell["seeds"]) == (2, 1, [0])
    text = (out / "table.md").read_text()
    assert "| candidates \\ steps | 1 | 2 |" in text and text.count("\n| ") == 3 and "python -m client.grid" in text
    (out / "c1-s1.json").write_text(json.dumps({**json.loads((out / "c1-s1.json").read_text()), "success_mean": 42.0}))
    capsys.readouterr()
    assert grid.main(args) == 0  # every cell exists: nothing reruns, the table is rebuilt from the files
    assert "candidates, " not in capsys.readouterr().out and "| 1 | 42 % · " in (out / "table.md").read_text()


def test_command_line_overrides_are_checked(model_dir, monolithic_dir):
    planner = Planner.load(model_dir)  # the guidance weight is a plan option now, not a change to the model
    assert planner.settings(guidance_weight=1.0).guidance_weight == 1.0
    assert planner.settings().guidance_weight == planner.limits.guidance_weight == 2.0
    with pytest.raises(SystemExit, match=r"--guidance-weight: guidance_weight: expected a number in \[0, 20\]"):
        evaluate.main(["--model", str(model_dir), "--guidance-weight", "-1"])
    with pytest.raises(SystemExit, match=r"--guidance-weight: .*a monolithic model has no guidance"):
        evaluate.main(["--model", str(monolithic_dir), "--guidance-weight", "1"])
    for bad in ("1.5", "nan", "-0.1"):
        with pytest.raises(SystemExit):
            evaluate.main(["--model", str(model_dir), "--obstacle-guidance", bad])


def test_monolithic_reports_have_no_guidance_weight(monolithic_dir, tmp_path):
    out = tmp_path / "report.json"
    args = ["--model", str(monolithic_dir), "--tasks", "1", "--seeds", "0", "--episodes-per-task", "1"]
    args += ["--num-candidates", "1", "--denoise-steps", "1", "--no-progress"]
    assert evaluate.main([*args, "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["mode"] == "monolithic" and report["guidance_weight"] is None
    assert card.main([str(monolithic_dir), str(out)]) == 0
    assert "| monolithic | off | waypoints, one plan | " in (monolithic_dir / "card.md").read_text()
    assert "| none |" in (monolithic_dir / "card.md").read_text()
    with pytest.raises(SystemExit, match=r"--guidance-weight: .*a monolithic model has no guidance"):
        evaluate.main([*args, "--guidance-weight", "1.0"])


def test_a_stopped_evaluation_resumes_from_its_journal(model_dir, tmp_path, monkeypatch):
    out = tmp_path / "report.json"
    journal = tmp_path / "report.json.partial.jsonl"
    args = ["--model", str(model_dir), "--num-candidates", "1", "--denoise-steps", "1", "--seeds", "0", "1"]
    args += ["--tasks", "1", "3", "--episodes-per-task", "1", "--no-progress", "--json", str(out)]
    assert evaluate.main(args) == 0
    uninterrupted = json.loads(out.read_text())
    assert not journal.exists()  # removed once the report is written

    real = episodes.run_episode
    calls = []

    def stopped_after_three(*a, **k):
        if len(calls) == 3:
            raise KeyboardInterrupt
        calls.append(a)
        return real(*a, **k)

    out.unlink()
    monkeypatch.setattr(episodes, "run_episode", stopped_after_three)
    with pytest.raises(KeyboardInterrupt):
        evaluate.main(args)
    assert not out.exists() and len(journal.read_text().splitlines()) == 1 + 3  # header + three episodes

    with pytest.raises(SystemExit, match="other settings"):  # kept episodes must belong to this evaluation
        evaluate.main([*args, "--denoise-steps", "2", "--resume"])
    calls.clear()
    monkeypatch.setattr(episodes, "run_episode", lambda *a, **k: calls.append(a) or real(*a, **k))
    assert evaluate.main([*args, "--resume"]) == 0
    assert len(calls) == 1  # only the fourth episode ran again
    resumed = json.loads(out.read_text())
    assert resumed["episodes"] == uninterrupted["episodes"]
    assert resumed["success_by_task"] == uninterrupted["success_by_task"] and resumed["plans"] == uninterrupted["plans"]
    assert not journal.exists()
