"""``python -m server --models models --port 50051 --metrics-port 9100`` (``--help`` lists every setting)."""

from __future__ import annotations

import json
import os
import signal
import sys
import threading

from pydantic import ValidationError

from server.app import PlanningServer
from server.errors import StartupError
from server.logs import configure
from server.settings import parse_settings

SIGNAL_POLL_S = 0.2  # how long a signal delivered to another thread may wait for its handler (see main)


def _settings_error(error: ValidationError) -> str:
    """One line for invalid settings: each field, what was wrong, what was given."""
    parts = []
    for item in error.errors():
        field = ".".join(str(part) for part in item["loc"]) or "settings"
        given = f" (got {item['input']!r})" if "input" in item and not isinstance(item["input"], dict) else ""
        parts.append(f"{field}: {item['msg']}{given}")
    return "; ".join(parts)


def main(argv: list[str] | None = None) -> int:
    try:
        settings = parse_settings(argv)
    except ValidationError as error:
        print(f"server: invalid settings: {_settings_error(error)}", file=sys.stderr)
        return 2
    configure(settings.log_level, settings.log_format)
    server = PlanningServer(settings)

    # Until start() returns nothing is in flight, so a signal may end the process the default way.
    try:
        server.start()
    except StartupError as error:
        print(f"server: cannot start: {error}", file=sys.stderr)
        return 2
    stopping = threading.Event()

    def stop(signum, frame) -> None:
        if stopping.is_set():  # a second SIGTERM/SIGINT: stop waiting for in-flight requests
            os._exit(128 + signum)
        stopping.set()
        threading.Thread(target=server.stop, daemon=True).start()

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGHUP, lambda signum, frame: threading.Thread(target=server.reload, daemon=True).start())
    print(
        f"serving on {settings.host}:{server.port}, metrics on {settings.metrics_host}:{server.metrics_port}",
        file=sys.stderr,
        flush=True,
    )
    if settings.ports_file is not None:  # written last and atomically: a reader sees all of it or nothing
        ports = {"port": server.port, "metrics_port": server.metrics_port, "pid": os.getpid()}
        partial = settings.ports_file.with_name(settings.ports_file.name + ".tmp")
        partial.write_text(json.dumps(ports) + "\n")
        os.replace(partial, settings.ports_file)
    # The main thread waits in short slices, not in one blocking wait: the kernel may hand a process-wide
    # signal to any thread (a gRPC or PyTorch one), and CPython runs the Python handler only once the main
    # thread next executes bytecode — a main thread asleep in one long wait would never run it, and a
    # SIGTERM or SIGHUP delivered that way would be lost (tests/test_operators.py sends them to a non-main thread).
    while not server.wait(timeout=SIGNAL_POLL_S):
        pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
