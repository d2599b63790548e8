"""Overload: offered load at 4x the measured capacity for a minute against a real server process.

The server must shed the excess with RESOURCE_EXHAUSTED at once, keep the admitted requests' latency
bounded by its queue, keep its memory and thread count bounded, leave nothing queued behind, and plan
normally right after. COMPDIFFUSER_OVERLOAD_SECONDS shortens or lengthens the storm (default 60).
"""

from __future__ import annotations

import os
import re
import threading
import time
import urllib.request
from pathlib import Path

import grpc
import numpy as np
import pytest
from conftest import build_model_dir

from bench.soak import proc_status
from compdiffuser_api.v1 import planner_pb2 as pb
from compdiffuser_api.v1 import planner_pb2_grpc
from server.launch import ServerProcess

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
STORM_SECONDS = float(os.environ.get("COMPDIFFUSER_OVERLOAD_SECONDS", "60"))
QUEUE_SIZE = 4
REQUEST = pb.PlanRequest(
    model="tiny", start=[0.0, 0.0], goal=[20.0, 20.0], num_chunks=4, num_candidates=32, denoise_steps=5
)


def gauge(metrics_port: int, name: str) -> float:
    body = urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5).read().decode()
    return float(re.search(rf"^{name} (\S+)$", body, re.M).group(1))


@pytest.fixture
def server_process(tmp_path):
    build_model_dir(tmp_path)
    # One compute thread: the other core generates the load.
    # One caller (one channel) makes all the load here, so its share is the whole queue.
    server = ServerProcess(
        tmp_path, "--queue-size", str(QUEUE_SIZE), "--max-requests-per-caller", str(QUEUE_SIZE), compute_threads=1
    ).start()
    process, port, metrics_port = server.process, server.port, server.metrics_port
    yield process, port, metrics_port
    server.stop(timeout=30)


def closed_loop(stub, clients: int, seconds: float) -> tuple[float, list[float]]:
    """``clients`` threads planning back to back; returns (requests/s, latencies)."""
    latencies: list[float] = []
    lock = threading.Lock()
    stop_at = time.monotonic() + seconds

    def worker():
        while time.monotonic() < stop_at:
            began = time.perf_counter()
            stub.Plan(REQUEST, timeout=30)
            with lock:
                latencies.append(time.perf_counter() - began)

    threads = [threading.Thread(target=worker) for _ in range(clients)]
    began = time.monotonic()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return len(latencies) / (time.monotonic() - began), latencies


def test_four_times_capacity_is_shed_and_the_server_recovers(server_process):
    process, port, metrics_port = server_process
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    stub = planner_pb2_grpc.PlannerStub(channel)
    closed_loop(stub, QUEUE_SIZE, 2.0)  # warm up
    capacity, base = closed_loop(stub, QUEUE_SIZE, 5.0)
    single_p50 = float(np.median(closed_loop(stub, 1, 3.0)[1]))
    before = proc_status(process.pid)

    rate = 4 * capacity
    outcomes: list[tuple[str, float]] = []
    lock = threading.Lock()
    pending = threading.Semaphore(0)

    def record(future, sent):
        code = future.code()
        with lock:
            outcomes.append((code.name, time.perf_counter() - sent))
        pending.release()

    sent = 0
    began = time.perf_counter()
    peak = dict(before)
    while (now := time.perf_counter()) - began < STORM_SECONDS:
        due = int((now - began) * rate) + 1
        while sent < due:  # open loop: requests go out on schedule whatever the server does
            sent_at = time.perf_counter()
            future = stub.Plan.future(REQUEST, timeout=30)
            future.add_done_callback(lambda f, t=sent_at: record(f, t))
            sent += 1
        if sent % 50 == 0:
            status = proc_status(process.pid)
            peak = {key: max(peak[key], status[key]) for key in peak}
        time.sleep(0.5 / rate)
    for _ in range(sent):
        assert pending.acquire(timeout=60), "a request never finished"
    storm_seconds = time.perf_counter() - began

    codes = [code for code, _ in outcomes]
    admitted = np.array([latency for code, latency in outcomes if code == "OK"])
    shed = np.array([latency for code, latency in outcomes if code == "RESOURCE_EXHAUSTED"])
    p99 = float(np.percentile(admitted, 99))
    time.sleep(1.0)
    after = proc_status(process.pid)
    recovery = closed_loop(stub, 1, 3.0)[1]
    # Capacity again after the storm: this VM's speed drifts by tens of percent over a minute, so goodput is set
    # against the lower of the two measurements (a server whose goodput collapses is far below either).
    capacity_after = closed_loop(stub, QUEUE_SIZE, 5.0)[0]
    print(
        f"\ncapacity {capacity:.1f} req/s with {QUEUE_SIZE} closed-loop clients (p50 {np.median(base) * 1e3:.0f} ms), "
        f"single-client p50 {single_p50 * 1e3:.1f} ms\n"
        f"offered {sent} requests in {storm_seconds:.0f} s ({sent / storm_seconds:.0f} req/s = 4x capacity): "
        f"admitted {len(admitted)} ({len(admitted) / storm_seconds:.1f} req/s), shed {len(shed)} "
        f"(answered in p99 {np.percentile(shed, 99) * 1e3:.1f} ms), other {len(codes) - len(admitted) - len(shed)}\n"
        f"admitted latency p50 {np.median(admitted) * 1e3:.0f} ms, p99 {p99 * 1e3:.0f} ms\n"
        f"server RSS {before['VmRSS'] / 1024:.0f} -> peak {peak['VmRSS'] / 1024:.0f} -> {after['VmRSS'] / 1024:.0f} "
        f"MiB, threads {before['Threads']} -> peak {peak['Threads']} -> {after['Threads']}; "
        f"after the storm p50 {np.median(recovery) * 1e3:.1f} ms, capacity {capacity_after:.1f} req/s"
    )
    channel.close()

    assert len(outcomes) == sent and set(codes) <= {"OK", "RESOURCE_EXHAUSTED"}, "every request answered, as OK or shed"
    assert len(shed) >= 0.25 * sent, "the excess load was shed"
    assert len(admitted) >= 0.5 * min(capacity, capacity_after) * storm_seconds, "goodput held up under overload"
    assert np.percentile(shed, 99) < 0.5, "refusals are immediate"
    # Admitted requests wait at most for the queue ahead of them: bounded by a few full-queue service times.
    assert p99 <= 4 * QUEUE_SIZE / capacity + 0.25, (p99, capacity)
    assert after["VmRSS"] - before["VmRSS"] < 100 * 1024, "memory stayed bounded"
    assert after["Threads"] <= before["Threads"] + QUEUE_SIZE + 16, "no thread leak beyond the handler pool"
    assert gauge(metrics_port, "compdiffuser_queue_depth") == 0, "nothing left queued"
    assert gauge(metrics_port, "compdiffuser_inflight_requests") == 0, "nothing left admitted"
    assert np.median(recovery) <= 3 * single_p50 + 0.02, "serves normally right after"
