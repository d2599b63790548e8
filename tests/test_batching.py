"""The compute thread is the only server thread that runs PyTorch: plans, and model loading and warm-up at
startup and on reload (server/batching.py says why: a second OpenMP team made every plan about 3x slower)."""

from __future__ import annotations

import threading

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
    load, plan_batch = Planner.load.__func__, Planner.plan_batch

    def recording_load(cls, *args, **kwargs):
        threads["load"].add(threading.current_thread().name)
        return load(cls, *args, **kwargs)

    def recording_plan_batch(self, *args, **kwargs):
        threads["plan"].add(threading.current_thread().name)
        return plan_batch(self, *args, **kwargs)

    monkeypatch.setattr(Planner, "load", classmethod(recording_load))
    monkeypatch.setattr(Planner, "plan_batch", recording_plan_batch)
    server = PlanningServer(ServerSettings(models=tmp_path, port=0, metrics=False, grace_seconds=5)).start()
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
