"""The wire codec: every conversion between the gRPC messages and the library's types, both directions,
shared by the server and the client (hand-written, unlike v1/). Needs numpy and protobuf only.

    request = plan_request(start, goal, options, seed=0, model="pointmaze-medium-stitch")   # client
    options, seed = plan_options(request)                                              # server
    response = plan_response(result, request_id, queue_s, compute_s, batch_size)       # server
    result = plan_result(response, total_s)                                            # client
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from compdiffuser.errors import PlanArgumentError
from compdiffuser.types import TIMING_KEYS, Mode, PlanOptions, PlanResult, Route
from compdiffuser_api.v1 import planner_pb2 as pb

MODE_TO_NAME = {
    pb.PARALLEL: Mode.PARALLEL,
    pb.AUTOREGRESSIVE: Mode.AUTOREGRESSIVE,
    pb.BACKWARD_AUTOREGRESSIVE: Mode.BACKWARD_AUTOREGRESSIVE,
    pb.GSC: Mode.GSC,
    pb.MONOLITHIC: Mode.MONOLITHIC,
}
NAME_TO_MODE = {mode: value for value, mode in MODE_TO_NAME.items()}
ROUTE_TO_NAME = {pb.ROUTE_OFF: Route.OFF, pb.ROUTE_SEGMENTS: Route.SEGMENTS, pb.ROUTE_DIRECT: Route.DIRECT}
NAME_TO_ROUTE = {route: value for value, route in ROUTE_TO_NAME.items()}


def to_tensor(array: np.ndarray) -> pb.Tensor:
    array = np.ascontiguousarray(array, dtype=np.float32)
    return pb.Tensor(shape=list(array.shape), values=array.ravel().tolist())


def from_tensor(tensor: pb.Tensor) -> np.ndarray:
    shape = tuple(tensor.shape)
    values = np.asarray(tensor.values, dtype=np.float32)
    if int(np.prod(shape)) != values.size:
        raise ValueError(f"tensor: shape {shape} needs {int(np.prod(shape))} values, got {values.size}")
    return values.reshape(shape)


# ------------------------------------------------------------------------------------------ requests
def plan_request(
    start: Sequence[float] | np.ndarray,
    goal: Sequence[float] | np.ndarray,
    options: PlanOptions | None = None,
    seed: int | None = None,
    model: str = "",
    version: str = "",
    return_chunks: bool = True,
) -> pb.PlanRequest:
    """A ``PlanRequest``; unset options stay unset on the wire (0, UNSPECIFIED or absent)."""
    options = options or PlanOptions()
    request = pb.PlanRequest(
        model=model,
        version=version,
        start=[float(v) for v in np.asarray(start, dtype=np.float64).ravel()],
        goal=[float(v) for v in np.asarray(goal, dtype=np.float64).ravel()],
        num_chunks=options.num_chunks or 0,
        mode=pb.MODE_UNSPECIFIED if options.mode is None else NAME_TO_MODE[options.mode],
        num_candidates=options.num_candidates or 0,
        denoise_steps=options.denoise_steps or 0,
        return_chunks=return_chunks,
        route=pb.ROUTE_UNSPECIFIED if options.route is None else NAME_TO_ROUTE[options.route],
    )
    if seed is not None:
        request.seed = seed
    if options.obstacle_guidance is not None:
        request.obstacle_guidance = options.obstacle_guidance
    if options.guidance_weight is not None:
        request.guidance_weight = options.guidance_weight
    return request


def plan_options(request: pb.PlanRequest) -> tuple[PlanOptions, int | None]:
    """The options and seed a ``PlanRequest`` carries; an enum value this server does not know is a
    ``PlanArgumentError`` naming the field (a newer client's mode, a corrupted message)."""
    if request.mode != pb.MODE_UNSPECIFIED and request.mode not in MODE_TO_NAME:
        expected = f"one of {[m.value for m in Mode]}"
        raise PlanArgumentError("mode", expected, f"enum value {request.mode}")
    if request.route != pb.ROUTE_UNSPECIFIED and request.route not in ROUTE_TO_NAME:
        expected = f"one of {[r.value for r in Route]}"
        raise PlanArgumentError("route", expected, f"enum value {request.route}")
    options = PlanOptions(
        num_chunks=request.num_chunks or None,
        mode=MODE_TO_NAME.get(request.mode),
        num_candidates=request.num_candidates or None,
        denoise_steps=request.denoise_steps or None,
        obstacle_guidance=request.obstacle_guidance if request.HasField("obstacle_guidance") else None,
        guidance_weight=request.guidance_weight if request.HasField("guidance_weight") else None,
        route=ROUTE_TO_NAME.get(request.route),
    )
    return options, (request.seed if request.HasField("seed") else None)


# ------------------------------------------------------------------------------------------ responses
def plan_response(
    result: PlanResult, request_id: str, queue_s: float, compute_s: float, batch_size: int
) -> pb.PlanResponse:
    """A ``PlanResponse`` from the library's result and the service's view of the call."""
    timings = {key: float(result.timings.get(key, 0.0)) for key in TIMING_KEYS}
    timings.update(queue_s=queue_s, compute_s=compute_s, total_s=queue_s + compute_s)
    response = pb.PlanResponse(
        trajectory=to_tensor(result.trajectory),
        actions=to_tensor(result.actions),
        score=result.score,
        model=result.model,
        version=result.version,
        seed=result.seed,
        num_chunks=result.num_chunks,
        mode=NAME_TO_MODE[result.mode],
        num_candidates=result.num_candidates,
        denoise_steps=result.denoise_steps,
        stride=result.stride,
        queue_seconds=queue_s,
        compute_seconds=compute_s,
        batch_size=batch_size,
        candidate_scores=np.asarray(result.candidate_scores, dtype=np.float32).tolist(),
        request_id=request_id,
        obstacle_guidance=result.obstacle_guidance,
        route=NAME_TO_ROUTE[result.route],
        timings=timings,
        guidance_weight=result.guidance_weight,
    )
    if result.waypoints is not None:
        response.waypoints.CopyFrom(to_tensor(result.waypoints))
    if result.chunks is not None:
        response.chunks.CopyFrom(to_tensor(result.chunks))
    return response


def plan_result(response: pb.PlanResponse, total_s: float | None = None) -> PlanResult:
    """The ``PlanResult`` a ``PlanResponse`` carries; ``total_s`` (the caller's round trip) replaces the
    server's own total when given. A response from a server without ``timings`` gets the same keys,
    filled from its queue and compute seconds."""
    timings = dict.fromkeys(TIMING_KEYS, 0.0)
    timings.update({key: value for key, value in response.timings.items() if key in timings})
    timings.update(queue_s=response.queue_seconds, compute_s=response.compute_seconds)
    timings["total_s"] = response.queue_seconds + response.compute_seconds if total_s is None else total_s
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
        timings=timings,
        request_id=response.request_id,
        obstacle_guidance=response.obstacle_guidance,
        route=ROUTE_TO_NAME.get(response.route, Route.OFF),
        waypoints=from_tensor(response.waypoints) if response.HasField("waypoints") else None,
        guidance_weight=response.guidance_weight,
        batch_size=max(int(response.batch_size), 1),
    )
