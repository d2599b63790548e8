"""Episodes side by side with their plans batched (client.lockstep), on a tiny real model and real MuJoCo
episodes: the same plans as one at a time (to float32 rounding), deterministic, errors where they belong."""

import contextlib
import json
import sys
import threading

import numpy as np
import pytest

from client import evaluate
from client.lockstep import run_lockstep
from compdiffuser import episodes
from compdiffuser.episodes import run_episode
from compdiffuser.errors import PlanArgumentError
from compdiffuser.mazes import make_env
from compdiffuser.planner import Planner

START, GOAL = [1.0, 1.0], [6.0, 6.0]


def counting(planner: Planner) -> list[tuple[int, object, str]]:
    """Record each pass (``plan_jobs``): its problems, their settings and the thread that ran it."""
    passes, real = [], planner.plan_jobs

    def plan_jobs(jobs, *args, **kwargs):
        passes.append((len(jobs), [job.settings for job in jobs], threading.current_thread().name))
        return real(jobs, *args, **kwargs)

    planner.plan_jobs = plan_jobs
    return passes


def two_plans(source, job, held=None):
    """An episode in miniature: a plan, then a replan with fewer chunks from its midpoint."""
    offset, seed = job
    start = np.asarray(START) + offset
    first = source.plan(start, GOAL, num_chunks=3, denoise_steps=2, num_candidates=2, seed=seed)
    middle = first.trajectory[len(first.trajectory) // 2]
    second = source.plan(middle, GOAL, num_chunks=2, denoise_steps=2, num_candidates=2, seed=seed + 1)
    return first, second


def test_batched_plans_equal_single_ones_and_run_on_the_calling_thread(model_dir):
    planner = Planner.load(model_dir)
    jobs = [(0.3 * i, 100 + 7 * i) for i in range(5)]
    alone = [two_plans(planner, job) for job in jobs]
    passes = counting(planner)
    results = {}
    stats = run_lockstep(planner, jobs, two_plans, results.__setitem__, workers=3)
    assert sorted(results) == list(range(5))
    for (a1, a2), (b1, b2) in zip(alone, (results[i] for i in range(5)), strict=True):
        assert a1.seed == b1.seed and a2.seed == b2.seed
        np.testing.assert_allclose(a1.trajectory, b1.trajectory, atol=1e-3)
        np.testing.assert_allclose(a2.trajectory, b2.trajectory, atol=1e-3)
    # 3 workers, 5 jobs of 2 plans: passes of 3, 3 (first plans, then replans), then the last two jobs' plans;
    # every pass on this thread.
    assert [n for n, _, _ in passes] == [3, 3, 2, 2]
    assert {name for _, _, name in passes} == {threading.current_thread().name}
    assert [{s.num_chunks for s in settings} for _, settings, _ in passes] == [{3}, {2}, {3}, {2}]
    assert stats == {"passes": 4, "problems": 10}
    assert b1.batch_size > 1  # what the plan reports


def test_plans_with_different_chunk_counts_share_a_pass(model_dir):
    """Episodes out of step (one replanning with fewer chunks while another makes its first plan) still
    have their plans computed together; a mode of its own gets its own pass."""
    planner = Planner.load(model_dir)

    def one_plan(source, job, held):
        chunks, mode = job
        return source.plan(START, GOAL, num_chunks=chunks, mode=mode, denoise_steps=2, num_candidates=2, seed=chunks)

    passes = counting(planner)
    results = {}
    jobs = [(3, "parallel"), (1, "parallel"), (2, "parallel"), (2, "gsc")]
    run_lockstep(planner, jobs, one_plan, results.__setitem__, workers=4)
    assert sorted(n for n, _, _ in passes) == [1, 3]
    assert [results[i].num_chunks for i in range(4)] == [3, 1, 2, 2]


def test_results_come_in_job_order_and_runs_repeat_exactly(model_dir):
    planner = Planner.load(model_dir)
    jobs = [(0.2 * i, 3 * i) for i in range(6)]
    order, runs = [], []
    for _ in range(2):
        results = []

        def collect(index, result, results=results):
            order.append(index)
            results.append(result)

        run_lockstep(planner, jobs, two_plans, collect, workers=4)
        runs.append([np.concatenate([a.trajectory, b.trajectory]) for a, b in results])
    assert order == [*range(6), *range(6)]
    for first, second in zip(*runs, strict=True):
        np.testing.assert_array_equal(first, second)


def test_a_failing_episode_stops_the_others_and_is_raised(model_dir):
    planner = Planner.load(model_dir)

    def sometimes_fails(source, job, held):
        if job == 2:
            raise ValueError("episode 2 broke")
        return two_plans(source, (0.0, job))

    seen, finished = [], []
    with pytest.raises(ValueError, match="episode 2 broke"):
        run_lockstep(
            planner,
            range(6),
            sometimes_fails,
            lambda i, r: seen.append(i),
            workers=3,
            on_finished=lambda i, r: finished.append(i),
        )
    assert 2 not in seen and all(i < 2 for i in seen)  # in order: nothing after the failed one
    assert set(seen) <= set(finished) and 2 not in finished  # every finished episode reached on_finished
    assert not [t for t in threading.enumerate() if t.name.startswith("episode-")]  # no worker left behind


def test_a_bad_request_gets_its_own_error_and_its_batch_mates_their_plans(model_dir):
    planner = Planner.load(model_dir)

    def one_plan(source, job, held):
        start = [1.0, 1.0, 1.0] if job == 1 else START  # job 1: a state of the wrong size
        try:
            return source.plan(start, GOAL, num_chunks=2, denoise_steps=1, num_candidates=1, seed=job)
        except PlanArgumentError as error:
            return error

    results = {}
    run_lockstep(planner, range(3), one_plan, results.__setitem__, workers=3)
    assert isinstance(results[1], PlanArgumentError) and results[1].field == "start"
    assert results[0].trajectory.shape[1] == 2 and results[2].trajectory.shape[1] == 2


def test_evaluate_with_batched_episodes(model_dir, tmp_path, capsys):
    args = ["--model", str(model_dir), "--num-candidates", "2", "--denoise-steps", "2", "--seeds", "0", "1"]
    args += ["--tasks", "1", "3", "--episodes-per-task", "2", "--max-replans", "3", "--no-progress"]
    reports = {}
    for k in (1, 3, 3):
        out = tmp_path / f"report-{k}-{len(reports)}.json"
        assert evaluate.main([*args, "--batch-episodes", str(k), "--json", str(out)]) == 0
        reports.setdefault(k, []).append(json.loads(out.read_text()))
    one, (three, again) = reports[1][0], reports[3]
    assert three["batch_episodes"] == 3 and "batch_episodes" not in one
    assert three["episodes"] == again["episodes"]  # deterministic
    keys = [(e["seed"], e["task"], e["episode"], e["reset_seed"]) for e in three["episodes"]]
    assert keys == [(e["seed"], e["task"], e["episode"], e["reset_seed"]) for e in one["episodes"]]
    assert three["plans"] == sum(e["replans"] + 1 for e in three["episodes"])
    assert three["plan_latency_p50_s"] > 0
    assert "--batch-episodes 3" in three["command"]

    for bad, why in (
        (["--batch-episodes", "0"], "expected at least 1, got 0"),
        (["--batch-episodes", "2", "--target", "localhost:1"], "in-process"),
    ):
        with pytest.raises(SystemExit):
            evaluate.main([*args, *bad])
        assert why in capsys.readouterr().err


def test_a_stopped_batched_evaluation_resumes(model_dir, tmp_path, monkeypatch):
    out = tmp_path / "report.json"
    journal = tmp_path / "report.json.partial.jsonl"
    args = ["--model", str(model_dir), "--num-candidates", "1", "--denoise-steps", "1", "--seeds", "0", "1"]
    args += ["--tasks", "1", "3", "--episodes-per-task", "2", "--no-progress", "--json", str(out)]
    args += ["--batch-episodes", "2"]
    real, calls = episodes.run_episode, []

    def stops_at_the_fifth(*a, **k):
        calls.append(a[3])
        if len(calls) == 5:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(episodes, "run_episode", stops_at_the_fifth)
    with pytest.raises(KeyboardInterrupt):
        evaluate.main(args)
    kept = [json.loads(line) for line in journal.read_text().splitlines()[1:]]
    assert 1 <= len(kept) <= 4 and not out.exists()
    with pytest.raises(SystemExit, match="other settings"):  # the batch size is one of the settings
        evaluate.main([*args[:-2], "--resume"])

    calls.clear()
    monkeypatch.setattr(episodes, "run_episode", lambda *a, **k: calls.append(a[3]) or real(*a, **k))
    assert evaluate.main([*args, "--resume"]) == 0
    assert len(calls) == 8 - len(kept)  # only the episodes not in the journal ran again
    report = json.loads(out.read_text())
    order = [(e["seed"], e["task"], e["episode"]) for e in report["episodes"]]
    assert order == [(s, t, e) for s in (0, 1) for t in (1, 3) for e in (0, 1)]
    # The journal holds episodes as they finished (any order); the report, in order, has them unchanged.
    by_key = {(e["seed"], e["task"], e["episode"]): e for e in report["episodes"]}
    assert all(by_key[k["record"]["seed"], k["record"]["task"], k["record"]["episode"]] == k["record"] for k in kept)


def test_episodes_on_several_threads_reset_exactly_as_one_at_a_time(model_dir):
    """OGBench draws an episode's start and goal noise from NumPy's global RNG; episodes resetting on
    several threads at once must each get their own seed's noise (compdiffuser.mazes.seeded_global_numpy)."""
    planner = Planner.load(model_dir)
    jobs = [(task, 1000 + 17 * task + i) for task in (1, 2, 3) for i in range(3)]

    def episode(source, job, env):
        task, seed = job
        return run_episode(source, "medium", task, seed, num_candidates=1, denoise_steps=1, env=env, max_steps=5)

    with contextlib.ExitStack() as stack:
        env = stack.enter_context(env_for("medium"))
        alone = [episode(planner, job, env) for job in jobs]
    together = {}
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as possible: resets overlap, as they may on a busy machine
    try:
        run_lockstep(planner, jobs, episode, together.__setitem__, workers=9, resource=lambda: env_for("medium"))
    finally:
        sys.setswitchinterval(interval)
    for i, result in enumerate(alone):
        np.testing.assert_array_equal(result.start, together[i].start)
        np.testing.assert_array_equal(result.goal, together[i].goal)


@contextlib.contextmanager
def env_for(maze: str):
    env = make_env(maze)
    try:
        yield env
    finally:
        env.close()
