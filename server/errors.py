"""The server's own errors, refinements of the shared status vocabulary (``compdiffuser_api.status``), and the
one place that maps any exception to a gRPC status code and message."""

from __future__ import annotations

import grpc

from compdiffuser_api.status import (
    Cancelled,
    DeadlineExceeded,
    InvalidArgument,
    NotFound,
    ResourceExhausted,
    Unavailable,
    status_of,
)

__all__ = [
    "CallerShareExceeded",
    "Cancelled",
    "DeadlineExceeded",
    "InvalidArgument",
    "ModelNotFound",
    "QueueFull",
    "RequestTooCostly",
    "StartupError",
    "Unavailable",
    "status_for",
]


class ModelNotFound(NotFound):
    """No served model has the requested name, or it serves another version."""


class QueueFull(ResourceExhausted):
    """The admission queue holds as many requests as it may."""


class StartupError(Exception):
    """A setting the server cannot start with (its message is the one line the process prints)."""


class RequestTooCostly(InvalidArgument):
    """One request above the server's per-request cost: refused at admission, never queued."""


class CallerShareExceeded(ResourceExhausted):
    """A caller holds its whole share of the admission queue."""


def status_for(error: BaseException, request_id: str) -> tuple[grpc.StatusCode, str]:
    """(code, message) for an exception; unexpected ones get a generic message with the request id."""
    known = status_of(error)
    if known is not None:
        return known
    return grpc.StatusCode.INTERNAL, f"internal error; see the server log for request id {request_id}"
