"""Optional bearer-token authentication for the gRPC port."""

from __future__ import annotations

import hmac

import grpc

HEALTH_PREFIX = "/grpc.health.v1.Health/"
REFLECTION_PREFIX = "/grpc.reflection."


class BearerTokenInterceptor(grpc.ServerInterceptor):
    """Requires ``authorization: Bearer <token>`` metadata (constant-time comparison); health checks stay
    open so orchestrators can probe, reflection is open unless ``protect_reflection``."""

    def __init__(self, token: str, protect_reflection: bool = True):
        self._expected = f"Bearer {token}".encode()
        self._protect_reflection = protect_reflection

        def deny(request, context):
            context.abort(grpc.StatusCode.UNAUTHENTICATED, "authorization: expected 'Bearer <token>' metadata")

        self._deny = grpc.unary_unary_rpc_method_handler(deny)

    def intercept_service(self, continuation, handler_call_details):
        method = handler_call_details.method
        if method.startswith(HEALTH_PREFIX) or (method.startswith(REFLECTION_PREFIX) and not self._protect_reflection):
            return continuation(handler_call_details)
        for key, value in handler_call_details.invocation_metadata or ():
            if key == "authorization":
                given = value.encode() if isinstance(value, str) else value
                if hmac.compare_digest(given, self._expected):
                    return continuation(handler_call_details)
        return self._deny
