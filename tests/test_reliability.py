"""Reliability: malformed requests by the thousand, a server killed mid-episode, broken checkpoints."""

from __future__ import annotations

import math
import os
import resource
import socket
import threading
import time
from pathlib import Path

import grpc
import pytest
from conftest import build_model_dir
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from client.client import PlannerClient
from compdiffuser.episodes import ReplanPolicy, run_episode
from compdiffuser_api.v1 import planner_pb2 as pb
from compdiffuser_api.v1 import planner_pb2_grpc
from server.app import PlanningServer
from server.launch import ServerProcess
from server.settings import ServerSettings

ROOT = Path(__file__).resolve().parent.parent
FUZZ_EXAMPLES = int(os.environ.get("COMPDIFFUSER_FUZZ_EXAMPLES", "10000"))

floats = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e308, -1e308, 5e-324, 10.0, 22.0, -3.0]),
)
states = st.one_of(st.lists(floats, max_size=6), st.just([]), st.just([1.0, 2.0]), st.just([10.0, 3.0]))
counts = st.one_of(st.integers(0, 2**32 - 1), st.sampled_from([0, 1, 8, 9, 64, 65, 512, 513, 2**32 - 1]))


@st.composite
def plan_requests(draw) -> pb.PlanRequest:
    request = pb.PlanRequest(
        model=draw(st.sampled_from(["tiny"] * 4 + ["tiny-dd"] * 2 + ["", "nope", "x" * 300])),
        version=draw(st.sampled_from(["", "", "", "v1", "v9", "\x00"])),
        start=draw(states),
        goal=draw(states),
        num_chunks=draw(counts),
        mode=draw(st.integers(0, 7)),
        num_candidates=draw(counts),
        denoise_steps=draw(st.one_of(st.integers(0, 3), counts)),
        return_chunks=draw(st.booleans()),
    )
    if draw(st.booleans()):
        request.seed = draw(st.integers(0, 2**64 - 1))
    if draw(st.integers(0, 3)) == 0:  # map-aware planning: in [0, 1], else INVALID_ARGUMENT
        request.obstacle_guidance = draw(st.one_of(floats, st.sampled_from([0.0, 0.5, 1.0, 1.0000001, -1e-9])))
    # Keep the valid ones cheap (the fuzzer is about input handling) and the invalid ones invalid.
    if 0 < request.denoise_steps <= 512:
        request.denoise_steps = min(request.denoise_steps, 3)
    return request


EXPECTED_CODES = {
    grpc.StatusCode.OK,
    grpc.StatusCode.INVALID_ARGUMENT,
    grpc.StatusCode.NOT_FOUND,
}


def rss_mib() -> float:
    """Current resident set size of this process (the server runs in it)."""
    with open("/proc/self/statm") as handle:
        return int(handle.read().split()[1]) * resource.getpagesize() / 2**20


@pytest.fixture(scope="module")
def fuzz_server(tmp_path_factory):
    root = tmp_path_factory.mktemp("models")
    build_model_dir(root, name="tiny")
    build_model_dir(root, name="tiny-dd", architecture="monolithic")
    server = PlanningServer(ServerSettings(models=root, port=0, metrics=False, max_message_bytes=1024 * 1024)).start()
    yield server
    server.stop(grace=0)


def test_fuzzed_requests_get_documented_codes_and_the_server_stays_healthy(fuzz_server):
    channel = grpc.insecure_channel(f"127.0.0.1:{fuzz_server.port}")
    stub = planner_pb2_grpc.PlannerStub(channel)
    seen: dict[str, int] = {}
    before = rss_mib()

    @settings(max_examples=FUZZ_EXAMPLES, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    @given(plan_requests())
    def one(request):
        try:
            response = stub.Plan(request, timeout=30)
            code = grpc.StatusCode.OK
            assert len(response.trajectory.values) == math.prod(response.trajectory.shape)
        except grpc.RpcError as error:
            code = error.code()
            assert error.details(), "every refusal says why"
            if code == grpc.StatusCode.INVALID_ARGUMENT:
                assert ": expected " in error.details() and ", got " in error.details()
        assert code in EXPECTED_CODES, (code, request)
        seen[code.name] = seen.get(code.name, 0) + 1

    one()
    health = PlannerClient(f"127.0.0.1:{fuzz_server.port}", retries=0)
    assert health.health() == "SERVING"
    after = rss_mib()
    print(f"fuzzed {sum(seen.values())} requests: {seen}; RSS {before:.0f} -> {after:.0f} MiB")
    assert sum(seen.values()) >= min(FUZZ_EXAMPLES, 10_000) * 0.9
    assert after - before < 200, "memory grew while fuzzing"
    channel.close()


def test_oversized_message_is_refused_and_the_server_keeps_serving(fuzz_server):
    with grpc.insecure_channel(f"127.0.0.1:{fuzz_server.port}") as channel:
        stub = planner_pb2_grpc.PlannerStub(channel)
        huge = pb.PlanRequest(model="tiny", start=[0.0] * 300_000, goal=[0.0, 0.0])  # 2.4 MB > 1 MiB limit
        with pytest.raises(grpc.RpcError) as info:
            stub.Plan(huge, timeout=10)
        assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        ok = stub.Plan(pb.PlanRequest(model="tiny", start=[0, 0], goal=[20, 20], denoise_steps=1), timeout=10)
        assert ok.trajectory.shape == [36, 2]


def test_episode_survives_a_server_killed_mid_episode(tmp_path):
    """kill -9 the server while an episode runs; the client retries with backoff and the episode finishes
    after the server is restarted on the same port."""
    build_model_dir(tmp_path)
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]

    def launch():
        return ServerProcess(tmp_path, port=port, metrics_port=None).start(wait=False)

    servers = [launch()]
    client = PlannerClient(f"127.0.0.1:{port}", model="tiny", timeout=60, wait_for_ready=True, reconnect_backoff=0.5)

    class KillingPlanner:
        """Kills the server right before the second plan of the episode, then restarts it."""

        def __init__(self):
            self.calls = 0

        def plan(self, *args, **kwargs):
            self.calls += 1
            if self.calls == 2:
                servers[0].kill()
                threading.Timer(1.5, lambda: servers.append(launch())).start()
            return client.plan(*args, **kwargs)

    try:
        planner = KillingPlanner()
        result = run_episode(
            planner,
            "medium",
            1,
            seed=0,
            num_candidates=1,
            denoise_steps=1,
            max_steps=400,
            replan=ReplanPolicy(max_replans=2, distance_threshold=0.0),
        )
        assert planner.calls >= 2 and len(result.plans) == planner.calls
        assert result.steps > 0
    finally:
        time.sleep(2.0)
        for server in servers:
            server.kill()
        client.close()


def test_broken_models_at_startup_are_refused_by_file_while_the_others_serve(tmp_path, caplog):
    """One model's only version is truncated, another carries a pickle: both are refused with a message
    naming the file (and, for the truncated one, both hashes); the healthy model serves."""
    build_model_dir(tmp_path, name="good")
    truncated = build_model_dir(tmp_path, name="truncated") / "planner.safetensors"
    truncated.write_bytes(truncated.read_bytes()[:-100])
    (build_model_dir(tmp_path, name="pickled") / "weights.pt").write_bytes(b"\x80\x04\x95pickle")
    server = PlanningServer(ServerSettings(models=tmp_path, port=0, metrics=False)).start()
    try:
        with PlannerClient(f"127.0.0.1:{server.port}", retries=0) as client:
            assert [m.name for m in client.list_models()] == ["good"]
            assert client.plan([0, 0], [20, 20], model="good", denoise_steps=1).model == "good"
            assert client.health("good") == "SERVING"
            with pytest.raises(Exception, match="NOT_FOUND"):
                client.plan([0, 0], [20, 20], model="truncated")
        errors = [r.__dict__.get("error", "") for r in caplog.records if r.getMessage() == "model load failed"]
        assert any(f"{truncated}: sha256 mismatch, manifest says" in e and "file has" in e for e in errors), errors
        assert any("weights.pt: file not listed in the manifest" in e for e in errors), errors
    finally:
        server.stop(grace=0)
