"""A grpcurl-like command line that knows nothing of our stubs: it discovers everything by server reflection.

    python -m client.call --target 127.0.0.1:50051 list
    python -m client.call --target 127.0.0.1:50051 describe compdiffuser.v1.Planner
    python -m client.call --target 127.0.0.1:50051 compdiffuser.v1.Planner/Plan \\
        '{"model": "pointmaze-medium-stitch", "start": [0, 0], "goal": [20, 20], "seed": 0}'

Requests and responses are JSON (protobuf's JSON mapping).
"""

from __future__ import annotations

import argparse
import sys

import grpc
from google.protobuf import descriptor_pool, json_format, message_factory
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m client.call", description=__doc__.split("\n\n")[0])
    parser.add_argument("--target", default="127.0.0.1:50051")
    parser.add_argument("--token", default=None, help="bearer token, if the server requires one")
    parser.add_argument("--timeout", type=float, default=60.0)
    parser.add_argument("what", help="'list', 'describe SERVICE', or SERVICE/METHOD")
    parser.add_argument("argument", nargs="?", default=None, help="service name for describe; JSON request")
    args = parser.parse_args(argv)
    metadata = (("authorization", f"Bearer {args.token}"),) if args.token else ()

    with grpc.insecure_channel(args.target) as channel:
        database = ProtoReflectionDescriptorDatabase(channel)
        pool = descriptor_pool.DescriptorPool(database)
        if args.what == "list":
            for service in database.get_services():
                print(service)
            return 0
        if args.what == "describe":
            service = pool.FindServiceByName(args.argument)
            for method in service.methods:
                print(
                    f"{service.full_name}/{method.name}({method.input_type.full_name}) "
                    f"returns ({method.output_type.full_name})"
                )
            return 0
        service_name, _, method_name = args.what.rpartition("/")
        method = pool.FindServiceByName(service_name).methods_by_name[method_name]
        request_class = message_factory.GetMessageClass(method.input_type)
        response_class = message_factory.GetMessageClass(method.output_type)
        request = json_format.Parse(args.argument or "{}", request_class())
        call = channel.unary_unary(
            f"/{service_name}/{method_name}",
            request_serializer=request_class.SerializeToString,
            response_deserializer=response_class.FromString,
        )
        try:
            response = call(request, timeout=args.timeout, metadata=metadata)
        except grpc.RpcError as error:
            print(f"{error.code().name}: {error.details()}", file=sys.stderr)
            return 1
        print(json_format.MessageToJson(response, preserving_proto_field_name=True))
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
