"""``python -m server`` as a child process: the one way the demo, the benchmarks and the tests start a server.

    with ServerProcess(Path("models")) as server:          # free ports, returns once it is serving
        client = PlannerClient(server.target)

The ports are the server's own choice (port 0) unless given, and come back through ``--ports-file`` (no log
parsing); give them to reserve a slot that a proxy can list before the process exists. The server's
stderr goes to a log file whose tail is in every error. ``stop()`` sends SIGTERM (graceful: in-flight
plans finish) and waits; ``kill()`` is SIGKILL.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


class ServerProcess:
    def __init__(
        self,
        models: Path,
        *args: str,
        port: int = 0,
        metrics_port: int | None = 0,
        compute_threads: int | None = None,
        env: dict[str, str] | None = None,
        log_level: str = "WARNING",
    ):
        """``args``: more ``python -m server`` flags. ``metrics_port=None`` runs without the metrics port."""
        self.models, self.args = Path(models), args
        self.port, self.metrics_port = port, metrics_port
        self.compute_threads, self.env, self.log_level = compute_threads, env or {}, log_level
        self.process: subprocess.Popen | None = None
        self._scratch = Path(tempfile.mkdtemp(prefix="compdiffuser-server-"))  # removed once the process is gone
        self.log_path = self._scratch / "server.log"

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    @property
    def pid(self) -> int | None:
        return None if self.process is None else self.process.pid

    def start(self, timeout: float = 300.0, wait: bool = True) -> ServerProcess:
        """Launch and block until the server has loaded its models and bound its ports (``wait=False``:
        return at once; ``wait_started`` blocks later, so that several servers load side by side)."""
        self._scratch.mkdir(parents=True, exist_ok=True)
        ports_file = self._ports_file = self._scratch / "ports.json"
        ports_file.unlink(missing_ok=True)
        command = [sys.executable, "-m", "server", "--models", str(self.models), "--host", "127.0.0.1"]
        command += ["--port", str(self.port), "--ports-file", str(ports_file), "--log-level", self.log_level]
        if self.metrics_port is None:
            command.append("--no-metrics")
        else:
            command += ["--metrics-host", "127.0.0.1", "--metrics-port", str(self.metrics_port)]
        if self.compute_threads is not None:
            command += ["--compute-threads", str(self.compute_threads)]
        command += list(self.args)
        with open(self.log_path, "ab") as log:
            self.process = subprocess.Popen(
                command, cwd=ROOT, env={**os.environ, **self.env}, stdout=subprocess.DEVNULL, stderr=log
            )
        return self.wait_started(timeout) if wait else self

    def wait_started(self, timeout: float = 300.0) -> ServerProcess:
        ports_file = self._ports_file
        deadline = time.monotonic() + timeout
        while not ports_file.exists():
            if self.process.poll() is not None:
                tail = self.log_tail()
                self._remove_scratch()
                raise RuntimeError(f"the server exited with code {self.process.returncode}:\n{tail}")
            if time.monotonic() > deadline:
                tail = self.log_tail()
                self.kill()
                raise TimeoutError(f"the server did not start within {timeout} s:\n{tail}")
            time.sleep(0.05)
        ports = json.loads(ports_file.read_text())
        self.port, self.metrics_port = ports["port"], ports["metrics_port"]
        return self

    def log_tail(self, lines: int = 20) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""

    def signal(self, signum: int) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signum)

    def stop(self, timeout: float = 60.0) -> int | None:
        """SIGTERM, then wait (SIGKILL after ``timeout``); returns the exit code."""
        if self.process is None:
            return None
        self.signal(signal.SIGTERM)
        try:
            code = self.process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            return self.process.returncode
        self._remove_scratch()
        return code

    def kill(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.kill()
            self.process.wait()
        self._remove_scratch()

    def _remove_scratch(self) -> None:
        """The log and the ports file go with the process; a later ``start`` makes the folder again."""
        shutil.rmtree(self._scratch, ignore_errors=True)

    def __enter__(self) -> ServerProcess:
        return self.start() if self.process is None else self

    def __exit__(self, *exc) -> None:
        self.stop()
