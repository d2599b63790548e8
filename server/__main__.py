"""``python -m server --models models --port 50051 --metrics-port 9100`` (``--help`` lists every setting)."""

from __future__ import annotations

import signal
import sys
import threading

from server.app import PlanningServer
from server.logs import configure
from server.settings import parse_settings


def main(argv: list[str] | None = None) -> int:
    settings = parse_settings(argv)
    configure(settings.log_level, settings.log_format)
    server = PlanningServer(settings)

    def in_background(target):
        return lambda signum, frame: threading.Thread(target=target, daemon=True).start()

    signal.signal(signal.SIGTERM, in_background(server.stop))
    signal.signal(signal.SIGINT, in_background(server.stop))
    signal.signal(signal.SIGHUP, in_background(server.reload))
    server.start()
    print(
        f"serving on {settings.host}:{server.port}, metrics on {settings.metrics_host}:{server.metrics_port}",
        file=sys.stderr,
        flush=True,
    )
    server.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
