"""``PlannerClient``: the Python client of the planning service.

    client = PlannerClient("localhost:50051", model="pointmaze-giant-stitch")
    result = client.plan(start=[0, 0], goal=[52, 36], seed=0)   # a compdiffuser.PlanResult

``plan`` returns the same ``PlanResult`` type as the in-process ``Planner``, so the episode runner drives
either. UNAVAILABLE is retried with jittered exponential backoff (a restarting server); every other
failure raises a ``PlannerError`` subclass carrying the status code and the server's message.
"""

from __future__ import annotations

import random
import time
from collections.abc import Sequence
from pathlib import Path

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from compdiffuser.planner import PlanResult
from compdiffuser_api.convert import MODE_TO_NAME, NAME_TO_MODE, NAME_TO_ROUTE, ROUTE_TO_NAME, from_tensor
from compdiffuser_api.v1 import planner_pb2 as pb
from compdiffuser_api.v1 import planner_pb2_grpc

MIB = 1024 * 1024


class PlannerError(Exception):
    """A failed call: ``code`` is the gRPC status code, ``details`` the server's message."""

    def __init__(self, code: grpc.StatusCode, details: str):
        self.code, self.details = code, details
        super().__init__(f"{code.name}: {details}")


class InvalidArgument(PlannerError):
    pass


class NotFound(PlannerError):
    pass


class ResourceExhausted(PlannerError):
    pass


class DeadlineExceeded(PlannerError):
    pass


class Unavailable(PlannerError):
    pass


class Unauthenticated(PlannerError):
    pass


_ERRORS = {
    grpc.StatusCode.INVALID_ARGUMENT: InvalidArgument,
    grpc.StatusCode.NOT_FOUND: NotFound,
    grpc.StatusCode.RESOURCE_EXHAUSTED: ResourceExhausted,
    grpc.StatusCode.DEADLINE_EXCEEDED: DeadlineExceeded,
    grpc.StatusCode.UNAVAILABLE: Unavailable,
    grpc.StatusCode.UNAUTHENTICATED: Unauthenticated,
}


def _error(error: grpc.RpcError) -> PlannerError:
    code = error.code() if hasattr(error, "code") else grpc.StatusCode.UNKNOWN
    return _ERRORS.get(code, PlannerError)(code, error.details() if hasattr(error, "details") else str(error))


class PlannerClient:
    def __init__(
        self,
        target: str,
        model: str = "",
        version: str = "",
        timeout: float = 60.0,
        retries: int = 5,
        backoff: float = 0.2,
        max_backoff: float = 5.0,
        token: str | None = None,
        root_certificates: Path | bytes | None = None,
        max_message_bytes: int = 16 * MIB,
    ):
        self.target, self.model, self.version = target, model, version
        self.timeout, self.retries, self.backoff, self.max_backoff = timeout, retries, backoff, max_backoff
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        options = [
            ("grpc.max_send_message_length", max_message_bytes),
            ("grpc.max_receive_message_length", max_message_bytes),
        ]
        if root_certificates is not None:
            pem = root_certificates.read_bytes() if isinstance(root_certificates, Path) else root_certificates
            self._channel = grpc.secure_channel(target, grpc.ssl_channel_credentials(pem), options=options)
        else:
            self._channel = grpc.insecure_channel(target, options=options)
        self._stub = planner_pb2_grpc.PlannerStub(self._channel)
        self._health = health_pb2_grpc.HealthStub(self._channel)

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> PlannerClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _call(self, method, request, timeout: float | None = None):
        """Call with retries on UNAVAILABLE only; the overall ``timeout`` bounds all attempts."""
        timeout = self.timeout if timeout is None else timeout
        give_up = time.monotonic() + timeout
        attempt = 0
        while True:
            remaining = give_up - time.monotonic()
            try:
                return method(request, timeout=max(remaining, 0.001), metadata=self._metadata)
            except grpc.RpcError as error:
                failure = _error(error)
                if not isinstance(failure, Unavailable) or attempt >= self.retries:
                    raise failure from None
                delay = min(self.max_backoff, self.backoff * 2**attempt * random.uniform(0.5, 1.5))
                if time.monotonic() + delay >= give_up:
                    raise failure from None
                time.sleep(delay)
                attempt += 1

    def plan(
        self,
        start: Sequence[float] | np.ndarray,
        goal: Sequence[float] | np.ndarray,
        num_chunks: int | None = None,
        mode: str | None = None,
        num_candidates: int | None = None,
        denoise_steps: int | None = None,
        seed: int | None = None,
        return_chunks: bool = True,
        model: str | None = None,
        version: str | None = None,
        timeout: float | None = None,
        obstacle_guidance: float | None = None,
        route: str | None = None,
    ) -> PlanResult:
        """Same arguments and result as ``Planner.plan``; ``None`` means the model's default."""
        if mode is not None and mode not in NAME_TO_MODE:
            raise InvalidArgument(
                grpc.StatusCode.INVALID_ARGUMENT, f"mode: expected one of {sorted(NAME_TO_MODE)}, got {mode!r}"
            )
        if route is not None and route not in NAME_TO_ROUTE:
            raise InvalidArgument(
                grpc.StatusCode.INVALID_ARGUMENT, f"route: expected one of {sorted(NAME_TO_ROUTE)}, got {route!r}"
            )
        request = pb.PlanRequest(
            model=self.model if model is None else model,
            version=self.version if version is None else version,
            start=[float(v) for v in np.asarray(start, dtype=np.float64).ravel()],
            goal=[float(v) for v in np.asarray(goal, dtype=np.float64).ravel()],
            num_chunks=num_chunks or 0,
            mode=NAME_TO_MODE[mode] if mode else pb.MODE_UNSPECIFIED,
            num_candidates=num_candidates or 0,
            denoise_steps=denoise_steps or 0,
            return_chunks=return_chunks,
            route=NAME_TO_ROUTE[route] if route else pb.ROUTE_UNSPECIFIED,
        )
        if seed is not None:
            request.seed = seed
        if obstacle_guidance is not None:
            request.obstacle_guidance = obstacle_guidance
        began = time.perf_counter()
        response = self._call(self._stub.Plan, request, timeout)
        return PlanResult(
            trajectory=from_tensor(response.trajectory),
            actions=from_tensor(response.actions),
            chunks=from_tensor(response.chunks) if response.HasField("chunks") else None,
            score=response.score,
            candidate_scores=np.asarray(response.candidate_scores, dtype=np.float32),
            num_chunks=response.num_chunks,
            mode=MODE_TO_NAME[response.mode],
            num_candidates=response.num_candidates,
            denoise_steps=response.denoise_steps,
            seed=response.seed,
            stride=response.stride,
            model=response.model,
            version=response.version,
            timings={
                "queue_s": response.queue_seconds,
                "compute_s": response.compute_seconds,
                "total_s": time.perf_counter() - began,
                "batch_size": float(response.batch_size),
            },
            request_id=response.request_id,
            obstacle_guidance=response.obstacle_guidance,
            route=ROUTE_TO_NAME.get(response.route, "off"),
            waypoints=from_tensor(response.waypoints) if response.HasField("waypoints") else None,
        )

    def list_models(self) -> list[pb.ModelInfo]:
        return list(self._call(self._stub.ListModels, pb.ListModelsRequest()).models)

    def get_model(self, model: str | None = None, version: str | None = None) -> pb.ModelInfo:
        request = pb.GetModelRequest(
            model=self.model if model is None else model, version=self.version if version is None else version
        )
        return self._call(self._stub.GetModel, request)

    def reload_models(self) -> pb.ReloadModelsResponse:
        return self._call(self._stub.ReloadModels, pb.ReloadModelsRequest())

    def health(self, service: str = "", timeout: float = 5.0) -> str:
        """``SERVING``, ``NOT_SERVING``, ``SERVICE_UNKNOWN`` or ``UNKNOWN``; no retries."""
        try:
            response = self._health.Check(
                health_pb2.HealthCheckRequest(service=service), timeout=timeout, metadata=self._metadata
            )
        except grpc.RpcError as error:
            raise _error(error) from None
        return health_pb2.HealthCheckResponse.ServingStatus.Name(response.status)
