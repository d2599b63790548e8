"""Operator mistakes, with real server processes: a version still being copied is never half-loaded, and a
server started with a models directory or pin it cannot use fails fast with one line and a non-zero exit."""

from __future__ import annotations

import ctypes
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import build_model_dir

from client.client import PlannerClient
from server.launch import ServerProcess

ROOT = Path(__file__).resolve().parent.parent
START, GOAL = [0.0, 0.0], [20.0, 20.0]


def versions_served(client: PlannerClient) -> list[str]:
    return [f"{m.name}/{m.version}" for m in client.list_models()]


def test_a_version_being_copied_is_never_half_loaded(tmp_path):
    models = tmp_path / "models"
    build_model_dir(models, name="tiny", version="v1")
    complete = build_model_dir(tmp_path / "staging", name="tiny", version="v2", seed=3)
    with (
        ServerProcess(models, "--reload-rpc", metrics_port=None) as server,
        PlannerClient(server.target, model="tiny", retries=0, timeout=60) as client,
    ):
        assert versions_served(client) == ["tiny/v1"]

        # 1. the manifest copied first, the weights not yet (or half): refused, v1 keeps serving
        partial = models / "tiny" / "v2"
        partial.mkdir()
        shutil.copy(complete / "manifest.json", partial)
        shutil.copy(complete / "invdyn.safetensors", partial)
        weights = (complete / "planner.safetensors").read_bytes()
        (partial / "planner.safetensors").write_bytes(weights[: len(weights) // 2])
        response = client.reload_models()
        assert not response.loaded and "tiny/v2" in response.failed[0], response
        assert "sha256 mismatch" in response.failed[0] or "missing" in response.failed[0]
        assert client.plan(START, GOAL, denoise_steps=1).version == "v1"

        # 2. the weights copied first, the manifest last: not a version yet, nothing to report
        shutil.rmtree(partial)
        partial.mkdir()
        for name in ("planner.safetensors", "invdyn.safetensors", "card.md"):
            shutil.copy(complete / name, partial)
        response = client.reload_models()
        assert not response.loaded and not response.failed
        assert client.plan(START, GOAL, denoise_steps=1).version == "v1"

        # 3. the safe way: copy to a dot-name, then rename; a SIGHUP reload picks it up once complete
        shutil.rmtree(partial)
        staged = models / "tiny" / ".v2.partial"
        shutil.copytree(complete, staged)
        assert not client.reload_models().loaded  # the staging name is never loaded
        os.rename(staged, partial)
        server.signal(signal.SIGHUP)
        deadline = time.monotonic() + 30
        while versions_served(client) != ["tiny/v2"] and time.monotonic() < deadline:
            time.sleep(0.1)
        assert versions_served(client) == ["tiny/v2"]
        assert client.plan(START, GOAL, denoise_steps=1).version == "v2"


def _signal_a_thread(pid: int, tid: int, signum: int) -> None:
    """Send ``signum`` to one thread of another process (glibc's tgkill), as the kernel may on a plain kill."""
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.tgkill(pid, tid, signum) != 0:
        raise OSError(ctypes.get_errno(), f"tgkill({pid}, {tid}, {signum})")


def _threads_taking(pid: int, *signums: int) -> list[int]:
    """The process's threads other than its main one that block none of ``signums``, oldest first (the
    long-lived ones: a gRPC poller or a compute thread, not a short-lived worker)."""
    taking = []
    for tid in sorted(int(t) for t in os.listdir(f"/proc/{pid}/task")):
        if tid == pid:
            continue
        status = Path(f"/proc/{pid}/task/{tid}/status").read_text()
        blocked = int(next(line.split()[1] for line in status.splitlines() if line.startswith("SigBlk:")), 16)
        if not any(blocked >> (signum - 1) & 1 for signum in signums):
            taking.append(tid)
    return taking


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread signals via tgkill (Linux)")
def test_signals_delivered_to_any_thread_are_handled(tmp_path):
    """The kernel hands a process-wide signal to any thread that does not block it; the server must act
    on it whichever thread gets it (a main thread asleep in one long wait never ran the handler: SIGHUP
    was lost and SIGTERM waited for SIGKILL)."""
    models = tmp_path / "models"
    build_model_dir(models, name="tiny", version="v1")
    complete = build_model_dir(tmp_path / "staging", name="tiny", version="v2", seed=3)
    with (
        ServerProcess(models, metrics_port=None) as server,
        PlannerClient(server.target, model="tiny", retries=0, timeout=60) as client,
    ):
        threads = _threads_taking(server.pid, signal.SIGHUP, signal.SIGTERM)
        assert threads, "the server runs its gRPC and compute work on threads besides the main one"
        shutil.copytree(complete, models / "tiny" / "v2")
        _signal_a_thread(server.pid, threads[0], signal.SIGHUP)
        deadline = time.monotonic() + 30
        while versions_served(client) != ["tiny/v2"] and time.monotonic() < deadline:
            time.sleep(0.1)
        assert versions_served(client) == ["tiny/v2"]

        _signal_a_thread(server.pid, threads[0], signal.SIGTERM)  # one thread: a second SIGTERM exits at once
        assert server.process.wait(timeout=30) == 0, server.log_tail()


def run_server(*args: str, timeout: float = 60, prefix: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    command = [*prefix, sys.executable, "-m", "server", "--port", "0", "--metrics-port", "0", *args]
    return subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def assert_one_line(result: subprocess.CompletedProcess, expected: str) -> None:
    assert result.returncode == 2, result
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and expected in lines[0], result.stderr
    assert "Traceback" not in result.stderr


def test_a_missing_models_directory_or_a_file_fails_fast(tmp_path):
    assert_one_line(run_server("--models", str(tmp_path / "nowhere")), f"models: {tmp_path / 'nowhere'} does not exist")
    (tmp_path / "file").write_text("not a directory\n")
    assert_one_line(run_server("--models", str(tmp_path / "file")), "is not a directory")


def test_a_pin_to_a_missing_version_fails_fast(tmp_path):
    build_model_dir(tmp_path, name="tiny", version="v1")
    result = run_server("--models", str(tmp_path), "--pins", "tiny=v7")
    assert_one_line(result, f"pins: tiny=v7: no such version under {tmp_path / 'tiny'} (found v1)")
    result = run_server("--models", str(tmp_path), "--pins", "other=v1")
    assert_one_line(result, "pins: other=v1: no such version")


def test_invalid_settings_fail_with_one_line(tmp_path):
    result = run_server("--models", str(tmp_path), "--queue-size", "zero")
    assert_one_line(result, "server: invalid settings: queue_size: Input should be a valid integer")
    assert "(got 'zero')" in result.stderr


@pytest.mark.skipif(shutil.which("setpriv") is None, reason="needs setpriv (util-linux)")
def test_an_unreadable_models_directory_fails_fast(tmp_path):
    build_model_dir(tmp_path / "models")
    locked = tmp_path / "models" / "tiny"
    locked.chmod(0)
    try:
        # without the capabilities that let root read anything, as an unprivileged server would run
        drop = ("setpriv", "--bounding-set=-dac_override,-dac_read_search", "--inh-caps=-dac_override,-dac_read_search")
        result = run_server("--models", str(tmp_path / "models"), prefix=drop)
        assert_one_line(result, f"models: {locked} cannot be read (permission denied)")
    finally:
        locked.chmod(0o755)
