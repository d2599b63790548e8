"""The one vocabulary of gRPC status codes and exceptions, shared by the server and the client.

The server raises these classes (or their subclasses) and answers with their ``code`` and ``details``
(``status_of``); the client turns a failed call back into the class its code names (``error_for``). So
``except NotFound`` means the same on both sides of the wire, and ``InvalidArgument`` is also the library's
``PlanArgumentError``: a caller catches ``PlanArgumentError`` alike from a ``Planner`` in process and from a
``PlannerClient``, and reads its ``field``. Needs grpcio only (no PyTorch).
"""

from __future__ import annotations

import grpc

from compdiffuser.errors import PlanArgumentError


class PlannerError(Exception):
    """A refused or failed call: ``code`` is its gRPC status code, ``details`` the message for the caller."""

    code: grpc.StatusCode = grpc.StatusCode.UNKNOWN

    def __init__(self, details: str, code: grpc.StatusCode | None = None):
        if code is not None:  # a code without a class of its own (``error_for``)
            self.code = code
        self.details = details
        Exception.__init__(self, f"{self.code.name}: {details}")


class InvalidArgument(PlannerError, PlanArgumentError):
    """A request field out of range. The server words these as ``PlanArgumentError`` does ("field: expected E,
    got G"); ``field``, ``expected`` and ``given`` are read back from that wording (``field`` is empty for a
    message in another form)."""

    code = grpc.StatusCode.INVALID_ARGUMENT

    def __init__(self, details: str, code: grpc.StatusCode | None = None):
        field, said, rest = details.partition(": expected ")
        expected, got, given = rest.rpartition(", got ")
        self.field = field if said else ""
        self.expected, self.given = (expected, given) if said and got else (rest, "")
        PlannerError.__init__(self, details, code)


class NotFound(PlannerError):
    code = grpc.StatusCode.NOT_FOUND


class ResourceExhausted(PlannerError):
    code = grpc.StatusCode.RESOURCE_EXHAUSTED


class DeadlineExceeded(PlannerError):
    code = grpc.StatusCode.DEADLINE_EXCEEDED


class Cancelled(PlannerError):
    code = grpc.StatusCode.CANCELLED


class Unavailable(PlannerError):
    code = grpc.StatusCode.UNAVAILABLE


class Unauthenticated(PlannerError):
    code = grpc.StatusCode.UNAUTHENTICATED


class PermissionDenied(PlannerError):
    code = grpc.StatusCode.PERMISSION_DENIED


class Unimplemented(PlannerError):
    code = grpc.StatusCode.UNIMPLEMENTED


ERRORS: dict[grpc.StatusCode, type[PlannerError]] = {
    cls.code: cls
    for cls in (
        InvalidArgument,
        NotFound,
        ResourceExhausted,
        DeadlineExceeded,
        Cancelled,
        Unavailable,
        Unauthenticated,
        PermissionDenied,
        Unimplemented,
    )
}


def error_for(code: grpc.StatusCode, details: str) -> PlannerError:
    """The exception a call that ended with ``code`` raises: the class of that code, else ``PlannerError``."""
    cls = ERRORS.get(code)
    return cls(details) if cls is not None else PlannerError(details, code)


def status_of(error: BaseException) -> tuple[grpc.StatusCode, str] | None:
    """(code, details) the caller is answered with for a known error; ``None`` for an unexpected one (which
    the server answers as INTERNAL without its details). A library ``PlanArgumentError`` is INVALID_ARGUMENT."""
    if isinstance(error, PlannerError):
        return error.code, error.details
    if isinstance(error, PlanArgumentError):
        return grpc.StatusCode.INVALID_ARGUMENT, str(error)
    return None
