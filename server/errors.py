"""Service errors and the one place that maps any exception to a gRPC status code and message."""

from __future__ import annotations

import grpc

from compdiffuser.planner import PlanArgumentError


class ServiceError(Exception):
    """An error with a status code and a message meant for the caller."""

    code = grpc.StatusCode.INTERNAL


class ModelNotFound(ServiceError):
    code = grpc.StatusCode.NOT_FOUND


class QueueFull(ServiceError):
    code = grpc.StatusCode.RESOURCE_EXHAUSTED


class DeadlineExceeded(ServiceError):
    code = grpc.StatusCode.DEADLINE_EXCEEDED


class Cancelled(ServiceError):
    code = grpc.StatusCode.CANCELLED


class Unavailable(ServiceError):
    code = grpc.StatusCode.UNAVAILABLE


class InvalidArgument(ServiceError):
    code = grpc.StatusCode.INVALID_ARGUMENT


class StartupError(Exception):
    """A setting the server cannot start with (its message is the one line the process prints)."""


class RequestTooCostly(InvalidArgument):
    """One request above the server's per-request cost: refused at admission, never queued."""


class CallerShareExceeded(ServiceError):
    """A caller holds its whole share of the admission queue."""

    code = grpc.StatusCode.RESOURCE_EXHAUSTED


def status_for(error: BaseException, request_id: str) -> tuple[grpc.StatusCode, str]:
    """(code, message) for an exception; unexpected ones get a generic message with the request id."""
    if isinstance(error, ServiceError):
        return error.code, str(error)
    if isinstance(error, PlanArgumentError):
        return grpc.StatusCode.INVALID_ARGUMENT, str(error)
    return grpc.StatusCode.INTERNAL, f"internal error; see the server log for request id {request_id}"
