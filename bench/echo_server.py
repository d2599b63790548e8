"""The floor of a served call: a bare grpcio server that answers each call with a reply of the size asked for.

    python -m bench.echo_server --ports-file PORTS.json [--host 127.0.0.1] [--port 0]

One unary method, ``/bench.Echo/Reply``: the request is a decimal byte count, the reply that many bytes. It
has what every Python gRPC server pays (the C core, the completion-queue thread, the handler pool's hand-over,
serialising bytes) and none of ours (no model, no conversions, no queue, no compute thread), so that a
benchmark can set a served plan beside the cheapest call the same transport can make (``bench.controller_loop``).
``EchoServer`` starts one as its own process, as the planning server runs.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent import futures
from pathlib import Path

import grpc

from bench import stop_process

METHOD = "/bench.Echo/Reply"
MAX_REPLY = 64 << 20
# As a PlannerClient's channel: a connection of its own (gRPC otherwise shares one among a process's channels
# to one target), and messages up to MAX_REPLY.
CHANNEL_OPTIONS = [
    ("grpc.use_local_subchannel_pool", 1),
    ("grpc.max_receive_message_length", MAX_REPLY + 1024),
    ("grpc.max_send_message_length", MAX_REPLY + 1024),
]


def _identity(payload: bytes) -> bytes:
    return payload


def _reply(request: bytes, context: grpc.ServicerContext) -> bytes:
    try:
        size = int(request.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"expected a decimal byte count, got {request[:32]!r}")
    if not 0 <= size <= MAX_REPLY:
        context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"expected a byte count in 0..{MAX_REPLY}, got {size}")
    return bytes(size)


def serve(host: str, port: int, ports_file: Path, workers: int = 16) -> None:
    handler = grpc.method_handlers_generic_handler(
        METHOD.split("/")[1], {METHOD.split("/")[2]: grpc.unary_unary_rpc_method_handler(_reply, _identity, _identity)}
    )
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=workers),
        options=[("grpc.max_send_message_length", MAX_REPLY + 1024), ("grpc.max_receive_message_length", 1 << 16)],
    )
    server.add_generic_rpc_handlers((handler,))
    bound = server.add_insecure_port(f"{host}:{port}")
    server.start()
    partial = ports_file.with_suffix(".partial")
    partial.write_text(json.dumps({"port": bound}))
    partial.replace(ports_file)  # whole or absent, never half written
    server.wait_for_termination()


class EchoServer:
    """``python -m bench.echo_server`` as a child process on loopback; ``call(size)`` times nothing itself."""

    def __init__(self, host: str = "127.0.0.1"):
        self.host = host
        self._scratch: Path | None = None  # the ports file and the server's stderr, while it runs
        self.process: subprocess.Popen | None = None
        self.channel: grpc.Channel | None = None
        self.target = ""  # host:port once started

    def start(self, timeout: float = 60.0) -> EchoServer:
        self._scratch = Path(tempfile.mkdtemp(prefix="compdiffuser-echo-"))
        ports = self._scratch / "ports.json"
        command = [sys.executable, "-m", "bench.echo_server", "--host", self.host, "--ports-file", str(ports)]
        with open(self._scratch / "stderr.log", "ab") as log:
            self.process = subprocess.Popen(command, cwd=Path(__file__).resolve().parents[1], stderr=log)
        deadline = time.monotonic() + timeout
        while not ports.exists():
            if self.process.poll() is not None:
                tail = (self._scratch / "stderr.log").read_text(errors="replace")[-2000:]
                self.stop()
                raise RuntimeError(f"the echo server exited with code {self.process.returncode}: {tail}")
            if time.monotonic() > deadline:
                self.stop()
                raise TimeoutError(f"the echo server did not start within {timeout} s")
            time.sleep(0.02)
        try:
            self.target = f"{self.host}:{json.loads(ports.read_text())['port']}"
            self.channel, self.call = caller(self.target)
            grpc.channel_ready_future(self.channel).result(timeout=timeout)
        except BaseException:
            self.stop()
            raise
        return self

    def call(self, size: int) -> int:
        """One round trip with a ``size``-byte reply; returns the bytes received (replaced once started)."""
        raise RuntimeError("EchoServer.call: the server is not started (call start() first)")

    def stop(self) -> None:
        if self.channel is not None:
            self.channel.close()
            self.channel = None
        if self.process is not None:
            stop_process(self.process)
        if self._scratch is not None:  # stop() may run twice: after a failed start, and again
            shutil.rmtree(self._scratch, ignore_errors=True)
            self._scratch = None

    def __enter__(self) -> EchoServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def caller(target: str) -> tuple[grpc.Channel, Callable[[int], int]]:
    """A channel of its own to an echo server (a connection per caller, as each ``PlannerClient`` has) and
    a function making one round trip with a reply of the given size (returning the bytes received)."""
    channel = grpc.insecure_channel(target, options=CHANNEL_OPTIONS)
    method = channel.unary_unary(METHOD)
    return channel, lambda size: len(method(str(int(size)).encode("ascii"), timeout=30.0))


def response_bytes(result) -> int:
    """The encoded size of a plan result's ``PlanResponse`` as the server sends it (a 16-hex-digit request id
    and non-zero timings, which protobuf would otherwise leave out): the reply size to echo."""
    from compdiffuser_api.convert import plan_response  # the echo server's own process never needs it

    return plan_response(result, "0" * 16, 1e-4, 1e-2, 1).ByteSize()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.echo_server", description=__doc__.split("\n\n")[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--ports-file", type=Path, required=True)
    args = parser.parse_args(argv)
    serve(args.host, args.port, args.ports_file)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
