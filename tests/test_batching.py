"""The compute thread is the only server thread that runs PyTorch: plans, and model loading and warm-up at
startup and on reload (server/batching.py says why: a second OpenMP team made every plan about 3x slower)."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from conftest import build_model_dir

from client.client import PlannerClient
from compdiffuser.planner import Planner
from server.app import PlanningServer
from server.batching import Batcher
from server.errors import Unavailable
from server.metrics import ServiceMetrics
from server.settings import ServerSettings


@pytest.fixture
def batcher():
    running = Batcher(ServiceMetrics(), queue_size=4, window_s=0.0, max_batch=4, max_batch_candidates=64)
    yield running
    running.stop()


def test_run_executes_on_the_compute_thread_and_returns_its_result(batcher):
    assert batcher.run(lambda: threading.current_thread().name) == "plan-compute"
    assert batcher.run(lambda: batcher.run(lambda: 41) + 1) == 42  # from the compute thread itself: inline


def test_run_hands_back_the_error_and_the_thread_keeps_working(batcher):
    def broken():
        raise ValueError("bad checkpoint")

    with pytest.raises(ValueError, match="bad checkpoint"):
        batcher.run(broken)
    assert batcher.run(lambda: "still here") == "still here"


def test_run_after_stop_is_refused(batcher):
    batcher.stop()
    with pytest.raises(Unavailable, match="shutting down"):
        batcher.run(lambda: None)


def test_torch_runs_only_on_the_compute_thread(tmp_path, monkeypatch):
    build_model_dir(tmp_path, name="tiny", version="v1")
    threads: dict[str, set[str]] = {"load": set(), "plan": set()}
    load, plan_jobs = Planner.load.__func__, Planner.plan_jobs  # plan_jobs: every pass, served or in process

    def recording_load(cls, *args, **kwargs):
        threads["load"].add(threading.current_thread().name)
        return load(cls, *args, **kwargs)

    def recording_plan_jobs(self, *args, **kwargs):
        threads["plan"].add(threading.current_thread().name)
        return plan_jobs(self, *args, **kwargs)

    monkeypatch.setattr(Planner, "load", classmethod(recording_load))
    monkeypatch.setattr(Planner, "plan_jobs", recording_plan_jobs)
    server = PlanningServer(
        ServerSettings(models=tmp_path, port=0, metrics=False, grace_seconds=5, reload_rpc=True)
    ).start()
    try:
        build_model_dir(tmp_path, name="tiny", version="v2", seed=1)
        with PlannerClient(f"127.0.0.1:{server.port}", model="tiny", timeout=30, retries=0) as client:
            client.plan([0.0, 0.0], [20.0, 20.0], num_chunks=2, num_candidates=2, denoise_steps=2, seed=0)
            assert [m.version for m in client.list_models()] == ["v1"]
            client.reload_models()
            assert [m.version for m in client.list_models()] == ["v2"]
            client.plan([0.0, 0.0], [20.0, 20.0], num_chunks=2, num_candidates=2, denoise_steps=2, seed=0)
        server.reload()  # the SIGHUP path, from the main thread
    finally:
        server.stop(grace=0)
    assert threads == {"load": {"plan-compute"}, "plan": {"plan-compute"}}  # warm-ups plan too


def _pending(model, seed: int):
    from server.batching import PendingPlan

    job = model.planner.admit([0.0, 0.0], [20.0, 20.0], seed=seed, num_chunks=2, num_candidates=2, denoise_steps=2)
    return PendingPlan(model, job, return_chunks=False, request_id=f"r{seed}")


def test_the_window_closes_early_for_a_lone_caller_and_for_callers_who_are_all_back(tmp_path):
    """A 2 s window: a lone caller does not wait it out; once two callers were batched together, the next
    batch of the same settings closes as soon as both are back, not when the window ends."""
    from server.repository import ServedModel

    model = ServedModel(Planner.load(build_model_dir(tmp_path)), tmp_path)
    batcher = Batcher(ServiceMetrics(), queue_size=8, window_s=2.0, max_batch=8, max_batch_candidates=64)
    try:
        for seed in range(3):  # one caller, back to back
            alone = _pending(model, seed)
            batcher.submit(alone)
            alone.future.result(timeout=30)
            assert alone.batch_size == 1 and alone.started - alone.enqueued < 1.0

        hold = threading.Event()
        held = threading.Thread(target=batcher.run, args=(hold.wait,))  # keeps the compute thread busy
        held.start()
        pair = [_pending(model, 10), _pending(model, 11)]
        for pending in pair:
            batcher.submit(pending)
        hold.set()
        held.join()
        for pending in pair:
            pending.future.result(timeout=30)
        assert [p.batch_size for p in pair] == [2, 2]

        first, second = _pending(model, 20), _pending(model, 21)
        batcher.submit(first)
        threading.Timer(0.3, batcher.submit, args=(second,)).start()
        for pending in (first, second):
            pending.future.result(timeout=30)
        assert first.batch_size == second.batch_size == 2  # waited for its companion ...
        assert 0.2 < first.started - first.enqueued < 1.5  # ... and no longer (the window is 2 s)
    finally:
        batcher.stop()


def test_requests_that_differ_in_chunks_share_a_batch_and_other_settings_do_not(tmp_path):
    """A controller replanning with fewer chunks near its goal still batches with the others (plain
    composition: the job's batch key); another mode waits for its own batch. Each answer is its own plan."""
    from server.batching import PendingPlan
    from server.repository import ServedModel

    model = ServedModel(Planner.load(build_model_dir(tmp_path)), tmp_path)
    planner = model.planner
    batcher = Batcher(ServiceMetrics(), queue_size=8, window_s=0.5, max_batch=8, max_batch_candidates=64)
    shapes = [(3, "parallel", 2), (1, "parallel", 3), (2, "parallel", 2), (2, "gsc", 2)]  # chunks, mode, candidates
    pending = [
        PendingPlan(
            model,
            planner.admit(
                [0.0, 0.0], [20.0, 20.0], seed=seed, num_chunks=n, mode=mode, num_candidates=c, denoise_steps=2
            ),
            return_chunks=False,
            request_id=f"r{seed}",
        )
        for seed, (n, mode, c) in enumerate(shapes)
    ]
    try:
        hold = threading.Event()
        held = threading.Thread(target=batcher.run, args=(hold.wait,))  # all four are queued before a batch
        held.start()
        for p in pending:
            batcher.submit(p)
        hold.set()
        held.join()
        results = [p.future.result(timeout=30) for p in pending]
    finally:
        batcher.stop()
    assert [p.batch_size for p in pending] == [3, 3, 3, 1]
    for p, result in zip(pending, results, strict=True):
        alone = planner.plan_batch([p.problem], p.settings)[0]
        assert (result.num_chunks, result.mode, result.num_candidates) == (
            p.settings.num_chunks,
            p.settings.mode,
            p.settings.num_candidates,
        )
        np.testing.assert_allclose(result.trajectory, alone.trajectory, atol=1e-3)
