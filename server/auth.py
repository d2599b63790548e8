"""Optional bearer-token authentication for the gRPC port: a Plan token for callers, an admin token for the
model-control RPC (ReloadModels)."""

from __future__ import annotations

import hmac

import grpc

HEALTH_PREFIX = "/grpc.health.v1.Health/"
REFLECTION_PREFIX = "/grpc.reflection."
ADMIN_METHODS = frozenset({"/compdiffuser.v1.Planner/ReloadModels"})


class BearerTokenInterceptor(grpc.ServerInterceptor):
    """Requires ``authorization: Bearer <token>`` metadata (constant-time comparison). ``token`` (the Plan
    token) opens every RPC but the admin ones; ``admin_token`` opens all of them, and is the only token
    the admin RPCs accept (the Plan token gets PERMISSION_DENIED there). Health checks stay open so that
    orchestrators can probe; reflection is open unless ``protect_reflection``. With ``token`` None only the
    admin RPCs are guarded."""

    def __init__(self, token: str | None, admin_token: str | None = None, protect_reflection: bool = True):
        self._user = f"Bearer {token}".encode() if token else None
        self._admin = f"Bearer {admin_token}".encode() if admin_token else None
        self._protect_reflection = protect_reflection

        def deny(code: grpc.StatusCode, message: str):
            return grpc.unary_unary_rpc_method_handler(lambda request, context: context.abort(code, message))

        self._unauthenticated = deny(
            grpc.StatusCode.UNAUTHENTICATED, "authorization: expected 'Bearer <token>' metadata"
        )
        self._admin_only = deny(
            grpc.StatusCode.PERMISSION_DENIED,
            "authorization: this RPC changes what every caller gets and needs the server's admin token",
        )

    def _given(self, handler_call_details) -> bytes | None:
        for key, value in handler_call_details.invocation_metadata or ():
            if key == "authorization":
                return value.encode() if isinstance(value, str) else value
        return None

    def intercept_service(self, continuation, handler_call_details):
        method = handler_call_details.method
        if method.startswith(HEALTH_PREFIX):
            return continuation(handler_call_details)
        given = self._given(handler_call_details)
        admin = given is not None and self._admin is not None and hmac.compare_digest(given, self._admin)
        if method in ADMIN_METHODS:
            if admin:
                return continuation(handler_call_details)
            if given is not None and self._user is not None and hmac.compare_digest(given, self._user):
                return self._admin_only
            return self._unauthenticated if self._admin is not None else self._admin_only
        if self._user is None:  # no Plan token: only the admin RPCs are guarded
            return continuation(handler_call_details)
        if method.startswith(REFLECTION_PREFIX) and not self._protect_reflection:
            return continuation(handler_call_details)
        if admin or (given is not None and hmac.compare_digest(given, self._user)):
            return continuation(handler_call_details)
        return self._unauthenticated
