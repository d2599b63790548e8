import logging
import threading

import numpy as np
import pytest
import torch

import compdiffuser.planner as planner_module
from compdiffuser import runtime
from compdiffuser.compose import MODES
from compdiffuser.planner import PlanArgumentError, Planner
from compdiffuser.types import PlanOptions

START, GOAL = [0.0, 0.0], [20.0, 20.0]


@pytest.fixture
def planner(model_dir):
    return Planner.load(model_dir)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("n", [1, 2, 3, 8])
def test_plan_shapes_and_exact_endpoints(planner, mode, n):
    result = planner.plan(START, GOAL, num_chunks=n, mode=mode, num_candidates=3, denoise_steps=3, seed=1)
    frames = 10 * n + 6  # (H - L) n + L with H = 16, L = 6
    assert result.trajectory.shape == (frames, 2) and result.trajectory.dtype == np.float32
    assert result.actions.shape == (frames - 1, 2) and np.abs(result.actions).max() <= 1.0
    assert result.chunks.shape == (n, 16, 2)
    assert result.candidate_scores.shape == (3,)
    assert result.score == pytest.approx(float(result.candidate_scores.min()))
    np.testing.assert_array_equal(result.trajectory[0], np.float32(START))
    np.testing.assert_array_equal(result.trajectory[-1], np.float32(GOAL))
    assert (result.num_chunks, result.mode, result.seed, result.stride) == (n, mode, 1, 4)
    assert result.timings["total_s"] >= result.timings["sample_s"] > 0


def test_same_seed_same_plan_other_seed_other_plan(planner):
    a = planner.plan(START, GOAL, seed=11)
    b = planner.plan(START, GOAL, seed=11)
    c = planner.plan(START, GOAL, seed=12)
    np.testing.assert_array_equal(a.trajectory, b.trajectory)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert not np.array_equal(a.trajectory, c.trajectory)


def test_defaults_come_from_the_manifest_and_seed_is_reported(planner):
    result = planner.plan(START, GOAL, return_chunks=False)
    assert (result.num_chunks, result.num_candidates, result.denoise_steps, result.mode) == (
        3,
        4,
        5,
        "autoregressive",
    )
    assert result.chunks is None and isinstance(result.seed, int)
    replay = planner.plan(START, GOAL, seed=result.seed)
    np.testing.assert_array_equal(result.trajectory, replay.trajectory)


def test_batched_problems_match_single_plans(planner):
    settings = planner.settings(num_chunks=2, mode="parallel", num_candidates=3, denoise_steps=3)
    problems = [planner.problem(START, GOAL, 5), planner.problem([4.0, 8.0], [12.0, 0.0], 6)]
    batched = planner.plan_batch(problems, settings)
    for problem, result in zip(problems, batched, strict=True):
        options = PlanOptions(num_chunks=2, mode="parallel", num_candidates=3, denoise_steps=3)
        single = planner.plan(problem.start, problem.goal, options, seed=problem.seed)
        np.testing.assert_allclose(result.trajectory, single.trajectory, atol=1e-3)  # float32 rounding only
        assert result.seed == problem.seed


@pytest.mark.parametrize("mode", ["parallel", "autoregressive", "gsc"])
def test_problems_with_different_chunks_and_candidates_share_one_pass(planner, mode):
    """The batcher's case of a controller replanning with fewer chunks: one pass, each plan as alone."""
    shapes = [(3, 2), (1, 3), (2, 4), (3, 1)]  # (chunks, candidates)
    per = [planner.settings(num_chunks=n, mode=mode, num_candidates=c, denoise_steps=3) for n, c in shapes]
    assert len({planner.batch_key(s) for s in per}) == 1
    problems = [planner.problem(START, GOAL, 5), planner.problem([4.0, 8.0], [12.0, 0.0], 6)] * 2
    calls = []
    network = planner._network

    class Counting(torch.nn.Module):
        overlap = network.overlap

        def forward(self, x, t, cond):
            calls.append(x.shape[0])
            return network(x, t, cond)

    planner._network = Counting()
    try:
        batched = planner.plan_batch(problems, per)
    finally:
        planner._network = network
    assert len(calls) == 3 * (1 if mode != "autoregressive" else 3)  # steps × chunk positions, as for one plan
    for problem, settings, result in zip(problems, per, batched, strict=True):
        single = planner.plan(
            problem.start,
            problem.goal,
            seed=problem.seed,
            num_chunks=settings.num_chunks,
            mode=mode,
            num_candidates=settings.num_candidates,
            denoise_steps=3,
        )
        assert (result.num_chunks, result.num_candidates) == (settings.num_chunks, settings.num_candidates)
        assert result.trajectory.shape == single.trajectory.shape and result.candidate_scores.shape == (
            settings.num_candidates,
        )
        # float32 rounding only (world units, up to 12 here): oneDNN's channels-last kernels split 18 rows and
        # 8 rows differently, which moved one waypoint by 1.2e-3 after three denoising steps of this tiny model
        np.testing.assert_allclose(result.trajectory, single.trajectory, atol=2e-3)
        np.testing.assert_allclose(result.actions, single.actions, atol=2e-3)


def test_one_pass_refuses_settings_that_cannot_share_it(planner):
    settings = [planner.settings(mode="parallel"), planner.settings(mode="gsc")]
    with pytest.raises(ValueError, match="batch_key"):
        planner.plan_batch([planner.problem(START, GOAL, 1)] * 2, settings)
    with pytest.raises(ValueError, match="one per problem"):
        planner.plan_batch([planner.problem(START, GOAL, 1)] * 2, settings[:1])


@pytest.mark.parametrize(
    ("kwargs", "field", "fragment"),
    [
        ({"start": [0.0, 0.0, 0.0]}, "start", "expected 2 values, got shape (3,)"),
        ({"goal": [1.0]}, "goal", "expected 2 values, got shape (1,)"),
        ({"start": [float("nan"), 0.0]}, "start", "expected finite values"),
        ({"goal": [float("inf"), 0.0]}, "goal", "expected finite values"),
        ({"goal": [1e6, 0.0]}, "goal", "expected values within"),
        ({"start": "here"}, "start", "expected a sequence of 2 numbers"),
        ({"num_chunks": 0}, "num_chunks", "expected an integer in [1, 8], got 0"),
        ({"num_chunks": 9}, "num_chunks", "expected an integer in [1, 8], got 9"),
        ({"num_chunks": 2.5}, "num_chunks", "expected an integer in [1, 8], got 2.5"),
        ({"num_candidates": 0}, "num_candidates", "expected an integer in [1, 64], got 0"),
        ({"num_candidates": 65}, "num_candidates", "got 65"),
        ({"denoise_steps": 513}, "denoise_steps", "expected an integer in [1, 512], got 513"),
        ({"mode": "monolithic"}, "mode", "expected one of ['parallel', 'autoregressive'"),
        ({"seed": -1}, "seed", "expected an integer in [0, "),
    ],
)
def test_bad_arguments_name_field_expected_and_given(planner, kwargs, field, fragment):
    arguments = {"start": START, "goal": GOAL, **kwargs}
    with pytest.raises(PlanArgumentError) as info:
        planner.plan(**arguments)
    assert info.value.field == field
    assert str(info.value).startswith(f"{field}: ") and fragment in str(info.value)


def test_margin_accepts_slightly_outside_the_data_range(planner):
    planner.plan([-2.0, -2.0], [22.0, 22.0], num_chunks=1, num_candidates=1, denoise_steps=1, seed=0)


def test_step_hook_can_abort(planner):
    class Abort(Exception):
        pass

    seen = []

    def hook(index, total):
        seen.append((index, total))
        if index == 2:
            raise Abort

    with pytest.raises(Abort):
        planner.plan(START, GOAL, denoise_steps=5, on_step=hook)
    assert seen == [(0, 5), (1, 5), (2, 5)]


def test_monolithic_baseline_plans_the_whole_horizon(monolithic_dir):
    planner = Planner.load(monolithic_dir)
    assert planner.modes == ("monolithic",)
    result = planner.plan(START, GOAL, num_chunks=3, denoise_steps=3, seed=0)
    assert result.trajectory.shape == (planner.plan_length(3), 2) == (36, 2)
    np.testing.assert_array_equal(result.trajectory[[0, -1]], np.float32([START, GOAL]))
    with pytest.raises(PlanArgumentError, match="mode: expected one of \\['monolithic'\\]"):
        planner.plan(START, GOAL, mode="parallel")
    assert result.num_candidates == 1  # nothing to rank a monolithic sample by
    with pytest.raises(PlanArgumentError, match=r"num_candidates: expected an integer in \[1, 1\], got 2"):
        planner.plan(START, GOAL, num_candidates=2)


@pytest.mark.parametrize("mode", [*MODES, None])
def test_bfloat16_compute_plans_close_to_float32(model_dir, monolithic_dir, mode):
    directory = monolithic_dir if mode is None else model_dir
    plans = {
        dtype: Planner.load(directory, compute_dtype=dtype).plan(
            START, GOAL, num_chunks=3, mode=mode, num_candidates=1, denoise_steps=3, seed=4
        )
        for dtype in ("float32", "bfloat16")
    }
    fast, exact = plans["bfloat16"], plans["float32"]
    assert fast.trajectory.dtype == np.float32 and np.all(np.isfinite(fast.trajectory))
    np.testing.assert_array_equal(fast.trajectory[[0, -1]], np.float32([START, GOAL]))
    assert not np.array_equal(fast.trajectory, exact.trajectory)  # it did compute in another precision
    # bfloat16 keeps 8 mantissa bits and this untrained network's guided steps amplify them; the plans still
    # agree to well under a cell (4 units) on average, where a broken path would be off by the maze's size.
    assert np.abs(fast.trajectory - exact.trajectory).mean() < 1.5


def test_unknown_compute_dtype_is_refused(model_dir):
    with pytest.raises(ValueError, match="compute_dtype: expected one of"):
        Planner.load(model_dir, compute_dtype="float16")


def _plan_on_thread(planner, name):
    worker = threading.Thread(target=lambda: planner.plan([0.0, 0.0], [4.0, 4.0], seed=0), name=name)
    worker.start()
    worker.join()


def test_planning_on_a_second_live_thread_warns_once(planner, monkeypatch, caplog):
    monkeypatch.setattr(planner_module, "PLANNING_THREADS", runtime._PlanningThreads())
    monkeypatch.setattr(torch, "get_num_threads", lambda: 2)
    planner.plan([0.0, 0.0], [4.0, 4.0], seed=0)
    with caplog.at_level(logging.WARNING, logger="compdiffuser.planner"):
        _plan_on_thread(planner, "worker-1")
        _plan_on_thread(planner, "worker-2")
    warnings = [r.getMessage() for r in caplog.records if r.name == "compdiffuser.planner"]
    assert len(warnings) == 1
    assert "'worker-1'" in warnings[0] and "'MainThread'" in warnings[0] and "2-3x slower" in warnings[0]


def test_threads_that_plan_one_after_another_do_not_warn(planner, monkeypatch, caplog):
    monkeypatch.setattr(planner_module, "PLANNING_THREADS", runtime._PlanningThreads())
    monkeypatch.setattr(torch, "get_num_threads", lambda: 2)
    with caplog.at_level(logging.WARNING, logger="compdiffuser.planner"):
        _plan_on_thread(planner, "first")  # it has exited (and its OpenMP team with it) before the next one
        _plan_on_thread(planner, "second")
        planner.plan([0.0, 0.0], [4.0, 4.0], seed=0)  # main is alive, but "second" has exited too
    assert not [r for r in caplog.records if r.name == "compdiffuser.planner"]
