"""Health probe for containers and scripts: exit 0 when the server reports SERVING, 1 otherwise.

python -m server.probe [--target 127.0.0.1:50051] [--service NAME] [--timeout 3] [--ca CA.pem]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m server.probe", description=__doc__.split("\n\n")[0])
    parser.add_argument("--target", default="127.0.0.1:50051")
    parser.add_argument("--service", default="", help="'' for the whole server, or a model name")
    parser.add_argument("--timeout", type=float, default=3.0)
    parser.add_argument("--ca", type=Path, default=None, help="PEM CA bundle: probe over TLS, trusting it")
    args = parser.parse_args(argv)
    try:
        channel = (
            grpc.secure_channel(args.target, grpc.ssl_channel_credentials(args.ca.read_bytes()))
            if args.ca
            else grpc.insecure_channel(args.target)
        )
        with channel:
            response = health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(service=args.service), timeout=args.timeout
            )
    except grpc.RpcError as error:
        print(f"{args.target}: {error.code().name} {error.details()}", file=sys.stderr)
        return 1
    status = health_pb2.HealthCheckResponse.ServingStatus.Name(response.status)
    print(f"{args.target} {args.service or '(server)'}: {status}")
    return 0 if status == "SERVING" else 1


if __name__ == "__main__":
    raise SystemExit(main())
