"""Replicas on loopback: three real server processes behind the real HAProxy binary (with the compose
stack's own docker/haproxy.cfg), and the same three behind gRPC client-side balancing.

For both: requests from one client spread over every replica (read from each replica's /metrics; one
client is one HTTP/2 connection, so a spread shows per-request balancing); a replica killed with SIGKILL
during traffic loses no request without an error reaching its caller; once the health check has noticed,
every request succeeds; a replica that cannot load its models never gets traffic; a replica started later
joins without restarting anything. ``.ci/run`` installs Debian's haproxy; without it the proxy tests skip.
"""

from __future__ import annotations

import shutil
import subprocess
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
from conftest import build_model_dir

from bench.replicas import HAPROXY_CONFIG, HAProxy, Replica, render_haproxy_config
from client.client import PlannerClient, PlannerError

START, GOAL = [0.0, 0.0], [20.0, 20.0]
PLAN = {"num_candidates": 1, "denoise_steps": 1, "seed": 0}


@pytest.fixture
def models(tmp_path):
    build_model_dir(tmp_path / "models", name="tiny")
    (tmp_path / "empty").mkdir()
    return tmp_path


@pytest.fixture
def replicas(models):
    """Three healthy replicas, one that cannot load a model (an empty repository), one slot not started."""
    healthy = [Replica(models / "models").start() for _ in range(3)]
    broken = Replica(models / "empty").start()
    later = Replica(models / "models")
    try:
        for replica in healthy:
            assert replica.wait_until_answering()[0] == 200
        status, body = broken.wait_until_answering()
        assert status == 503 and "no model is loaded" in body
        yield healthy, broken, later
    finally:
        for replica in [*healthy, broken, later]:
            replica.kill()


def traffic(client: PlannerClient, calls: int, callers: int = 4) -> tuple[list, list[PlannerError]]:
    """``calls`` plans from ``callers`` threads through one client; every call ends in a result or an error."""
    results, errors = [], []

    def one(_):
        try:
            results.append(client.plan(START, GOAL, timeout=20, **PLAN))
        except PlannerError as error:
            errors.append(error)

    with ThreadPoolExecutor(callers) as pool:
        list(pool.map(one, range(calls)))
    assert len(results) + len(errors) == calls
    return results, errors


def wait_for(condition, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.2)
    raise AssertionError(f"{what} within {timeout} s")


def kill_during_traffic(client: PlannerClient, victim: Replica, calls: int = 60) -> tuple[list, list]:
    """Traffic in the background; SIGKILL ``victim`` once it has answered a few plans."""
    outcome: dict = {}

    def run():
        outcome["results"], outcome["errors"] = traffic(client, calls)

    worker = threading.Thread(target=run)
    start = victim.plans()
    worker.start()
    wait_for(lambda: victim.plans() >= start + 3, 30, "the victim never answered a plan")
    victim.kill()
    worker.join(timeout=120)
    assert not worker.is_alive(), "a request hung after a replica was killed"
    return outcome["results"], outcome["errors"]


def assert_spread(replicas: list[Replica], before: list[float], calls: int) -> None:
    counts = [r.plans() - b for r, b in zip(replicas, before, strict=True)]
    assert sum(counts) >= calls, counts
    assert min(counts) >= calls / (3 * len(replicas)), f"requests did not spread over every replica: {counts}"


# -------------------------------------------------------------------------------- HAProxy
def test_the_compose_proxy_config_is_valid_as_shipped():
    binary = shutil.which("haproxy") or pytest.skip("haproxy is not installed (`apt-get install haproxy`)")
    check = subprocess.run([binary, "-c", "-f", str(HAPROXY_CONFIG)], capture_output=True, text=True)
    assert check.returncode == 0, check.stdout + check.stderr


def test_replicas_behind_haproxy(replicas, tmp_path):
    binary = shutil.which("haproxy") or pytest.skip("haproxy is not installed (`apt-get install haproxy`)")
    healthy, broken, later = replicas
    config = tmp_path / "haproxy.cfg"
    config.write_text(render_haproxy_config([*healthy, broken, later]))
    proxy = HAProxy(binary, config)
    try:
        # HAProxy starts every server as UP until its checks say otherwise (`fall 2` at 500 ms): wait until
        # the broken replica and the empty slot have been checked DOWN, the healthy ones UP.
        proxy.wait_for_states({"r0": "UP", "r1": "UP", "r2": "UP", "r3": "DOWN", "r4": "DOWN"}, timeout=30)

        with PlannerClient(proxy.target, model="tiny", timeout=20, backoff=0.05) as client:
            before = [r.plans() for r in healthy]
            results, errors = traffic(client, 30)
            assert not errors and all(r.trajectory.shape == (36, 2) for r in results)
            assert_spread(healthy, before, 30)
            assert broken.plans() == 0  # never ready, never sent a request

            results, errors = kill_during_traffic(client, healthy[1])
            assert results, "no request succeeded while one replica of three was killed"
            assert all(e.code.name in ("UNAVAILABLE", "DEADLINE_EXCEEDED") for e in errors), errors

            proxy.wait_for_states({"r1": "DOWN"}, timeout=10)  # its checks noticed the killed replica
            results, errors = traffic(client, 20)
            assert not errors and len(results) == 20

            pid = proxy.process.pid
            later.start()
            proxy.wait_for_states({"r4": "UP"}, timeout=60)  # the replica started later came in
            before = later.plans()
            results, errors = traffic(client, 30)
            assert not errors and later.plans() - before >= 5  # it joined; nothing was restarted
            assert proxy.process.pid == pid and proxy.process.poll() is None
        assert broken.plans() == 0
    finally:
        proxy.stop()


# -------------------------------------------------------------------------------- client-side balancing
def test_replicas_behind_client_side_balancing(replicas):
    healthy, broken, later = replicas
    addresses = [r.target for r in [*healthy, broken, later]]
    with PlannerClient(addresses, model="tiny", timeout=20, backoff=0.05, reconnect_backoff=0.5) as client:
        assert client.target.startswith("ipv4:127.0.0.1:")
        before = [r.plans() for r in healthy]
        results, errors = traffic(client, 30)
        assert not errors and all(r.trajectory.shape == (36, 2) for r in results)
        assert_spread(healthy, before, 30)
        assert broken.plans() == 0  # NOT_SERVING to gRPC health: the balancer never picks it

        results, errors = kill_during_traffic(client, healthy[1])
        assert results
        assert all(e.code.name in ("UNAVAILABLE", "DEADLINE_EXCEEDED") for e in errors), errors
        results, errors = traffic(client, 20)  # the dead connection is out of the pick list at once
        assert not errors and len(results) == 20

        later.start()
        assert later.wait_until_answering()[0] == 200

        def joined():
            before = later.plans()
            traffic(client, 6, callers=2)
            return later.plans() > before

        wait_for(joined, 30, "the replica started later never got a request")
    assert broken.plans() == 0


def test_client_target_forms():
    from client.client import channel_target

    assert channel_target("127.0.0.1:5") == "127.0.0.1:5"
    assert channel_target("dns:///planner:50051") == "dns:///planner:50051"
    assert channel_target(["127.0.0.1:5", "localhost:6"]) == "ipv4:127.0.0.1:5,127.0.0.1:6"
    assert channel_target(["[::1]:5", "::1:6"]) == "ipv6:[::1]:5,[::1]:6"
    with pytest.raises(ValueError, match="host:port"):
        channel_target(["127.0.0.1:5", "nowhere"])
    with pytest.raises(ValueError, match="one family"):
        channel_target(["127.0.0.1:5", "[::1]:6"])


def test_a_proxy_config_error_is_reported_with_haproxys_own_message(tmp_path):
    binary = shutil.which("haproxy") or pytest.skip("haproxy is not installed (`apt-get install haproxy`)")
    broken = tmp_path / "haproxy.cfg"
    broken.write_text(HAPROXY_CONFIG.read_text().replace("balance roundrobin", "balance round-robin"))
    with pytest.raises(RuntimeError, match=r"(?s)haproxy refused the config.*ALERT.*balance only supports"):
        HAProxy(binary, broken)
