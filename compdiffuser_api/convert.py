"""The wire codec: every conversion between the gRPC messages and the library's types, both directions,
shared by the server and the client (hand-written, unlike v1/). Needs numpy and protobuf only.

    request = plan_request(start, goal, options, seed=0, model="pointmaze-medium-stitch")   # client
    options, seed = plan_options(request)                                              # server
    response = plan_response(result, request_id, queue_s, compute_s, batch_size)       # server
    result = plan_result(response, total_s)                                            # client
    message = model_info_message(info)                                                 # server
    info = model_info(message)                                                         # client
    message = inverse_dynamics_message(planner.local_inverse_dynamics())               # server
    local = local_inverse_dynamics(message)                                            # client

Results and model facts cross the wire through one field table (``PLAN_RESULT_FIELDS``, ``MODEL_INFO_FIELDS``):
a field added to ``PlanResult`` or ``ModelInfo`` and to the proto is added there, once.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from google.protobuf.message import Message

from compdiffuser.errors import PlanArgumentError
from compdiffuser.types import TIMING_KEYS, Mode, ModelInfo, PlanOptions, PlanResult, Route
from compdiffuser_api.invdyn import LocalInverseDynamics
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


# ------------------------------------------------------------------------------------------ the field table
@dataclass(frozen=True)
class Codec:
    """How one field goes onto the wire and back: ``encode`` turns the library's value into the message's,
    ``decode`` the message's into the library's; an ``optional`` (message) field is left absent for ``None``."""

    encode: Callable[[Any], Any]
    decode: Callable[[Any], Any]
    optional: bool = False


def _same(value: Any) -> Any:
    return value


SAME = Codec(_same, _same)
TENSOR = Codec(to_tensor, from_tensor)
OPTIONAL_TENSOR = Codec(to_tensor, from_tensor, optional=True)
FLOAT32S = Codec(lambda v: np.asarray(v, dtype=np.float32).tolist(), lambda v: np.asarray(v, dtype=np.float32))
SEQUENCE = Codec(list, tuple)
FLOATS = Codec(lambda v: [float(x) for x in v], lambda v: tuple(float(x) for x in v))
MAPPING = Codec(dict, dict)
AT_LEAST_ONE = Codec(_same, lambda v: max(int(v), 1))  # an older server's 0 batch size: a plan of its own
# A mode the plan sampled with, or none (MODE_UNSPECIFIED; a direct route samples nothing).
SAMPLED_MODE = Codec(lambda m: pb.MODE_UNSPECIFIED if m is None else NAME_TO_MODE[m], MODE_TO_NAME.get)
MODE = Codec(NAME_TO_MODE.__getitem__, MODE_TO_NAME.__getitem__)
MODES = Codec(lambda ms: [NAME_TO_MODE[m] for m in ms], lambda vs: tuple(MODE_TO_NAME[v] for v in vs))
ROUTE = Codec(NAME_TO_ROUTE.__getitem__, lambda v: ROUTE_TO_NAME.get(v, Route.OFF))  # older servers: off
ROUTES = Codec(lambda rs: [NAME_TO_ROUTE[r] for r in rs], lambda vs: tuple(ROUTE_TO_NAME[v] for v in vs))
NAME_OR_NONE = Codec(lambda v: v or "", lambda v: v or None)  # "" on the wire: none (a maze of an env without)
ENV = Codec(_same, lambda v: v or "pointmaze")  # servers older than the field serve point mazes

# Every field of ``PlanResult`` and of ``ModelInfo`` (compdiffuser.types) on the wire, by name (the message's and
# the dataclass's names are the same), with its codec: the one list ``plan_response``, ``plan_result``,
# ``model_info_message`` and ``model_info`` go through. PlanResponse also carries the service's view of the call
# (queue_seconds, compute_seconds), which ``plan_response`` adds.
PLAN_RESULT_FIELDS: dict[str, Codec] = {
    "trajectory": TENSOR,
    "actions": TENSOR,
    "chunks": OPTIONAL_TENSOR,
    "score": SAME,
    "candidate_scores": FLOAT32S,
    "num_chunks": SAME,
    "mode": SAMPLED_MODE,
    "num_candidates": SAME,
    "denoise_steps": SAME,
    "seed": SAME,
    "stride": SAME,
    "model": SAME,
    "version": SAME,
    "timings": MAPPING,
    "request_id": SAME,
    "obstacle_guidance": SAME,
    "route": ROUTE,
    "waypoints": OPTIONAL_TENSOR,
    "guidance_weight": SAME,
    "batch_size": AT_LEAST_ONE,
}
MODEL_INFO_FIELDS: dict[str, Codec] = {
    "name": SAME,
    "version": SAME,
    "architecture": SAME,
    "env": ENV,
    "state_dim": SAME,
    "action_dim": SAME,
    "observation_dim": SAME,
    "state_indices": SEQUENCE,
    "state_fields": SEQUENCE,
    "maze": NAME_OR_NONE,
    "chunk_frames": SAME,
    "overlap_frames": SAME,
    "stride": SAME,
    "default_num_chunks": SAME,
    "max_num_chunks": SAME,
    "default_num_candidates": SAME,
    "max_num_candidates": SAME,
    "default_denoise_steps": SAME,
    "max_denoise_steps": SAME,
    "modes": MODES,
    "default_mode": MODE,
    "routes": ROUTES,
    "default_route": ROUTE,
    "state_low": FLOATS,
    "state_high": FLOATS,
    "sha256": MAPPING,
    "has_route_graph": SAME,
    "route_graph_nodes": SAME,
    "compiled_build": SAME,
    "compiled_reason": SAME,
    "act_input": SAME,
    "act_max_ahead": SAME,
    "act_aim": SAME,
}


def _encode(fields: dict[str, Codec], value: object) -> dict[str, Any]:
    """The message's keyword arguments for ``value``'s fields."""
    encoded = {}
    for name, codec in fields.items():
        field_value = getattr(value, name)
        if not (codec.optional and field_value is None):
            encoded[name] = codec.encode(field_value)
    return encoded


def _decode(fields: dict[str, Codec], message: Message) -> dict[str, Any]:
    """The library type's keyword arguments from ``message``'s fields."""
    return {
        name: None if codec.optional and not message.HasField(name) else codec.decode(getattr(message, name))
        for name, codec in fields.items()
    }


# ------------------------------------------------------------------------------------------ responses
def plan_response(
    result: PlanResult, request_id: str, queue_s: float, compute_s: float, batch_size: int
) -> pb.PlanResponse:
    """A ``PlanResponse`` from the library's result and the service's view of the call."""
    timings = {key: float(result.timings.get(key, 0.0)) for key in TIMING_KEYS}
    timings.update(queue_s=queue_s, compute_s=compute_s, total_s=queue_s + compute_s)
    served = dataclasses.replace(result, timings=timings, request_id=request_id, batch_size=batch_size)
    return pb.PlanResponse(**_encode(PLAN_RESULT_FIELDS, served), queue_seconds=queue_s, compute_seconds=compute_s)


def plan_result(response: pb.PlanResponse, total_s: float | None = None) -> PlanResult:
    """The ``PlanResult`` a ``PlanResponse`` carries; ``total_s`` (the caller's round trip) replaces the
    server's own total when given. A response from a server without ``timings`` gets the same keys,
    filled from its queue and compute seconds."""
    result = PlanResult(**_decode(PLAN_RESULT_FIELDS, response))
    timings = dict.fromkeys(TIMING_KEYS, 0.0)
    timings.update({key: value for key, value in result.timings.items() if key in timings})
    timings.update(queue_s=response.queue_seconds, compute_s=response.compute_seconds)
    timings["total_s"] = response.queue_seconds + response.compute_seconds if total_s is None else total_s
    result.timings = timings
    return result


# ------------------------------------------------------------------------------------------ models
def model_info_message(info: ModelInfo) -> pb.ModelInfo:
    """The wire's ``ModelInfo`` for the library's (``compdiffuser.model_info.describe``)."""
    return pb.ModelInfo(**_encode(MODEL_INFO_FIELDS, info))


def model_info(message: pb.ModelInfo) -> ModelInfo:
    """The library's ``ModelInfo`` a server's ``ModelInfo`` message carries."""
    return ModelInfo(**_decode(MODEL_INFO_FIELDS, message))


# ------------------------------------------------------------------------------------------ inverse dynamics
def inverse_dynamics_message(local: LocalInverseDynamics) -> pb.InverseDynamicsWeights:
    """The wire's ``InverseDynamicsWeights`` for a model's NumPy inverse dynamics (``Planner.local_inverse_dynamics``).
    Weights go as float32, what the network holds; bounds as doubles, what ``act`` normalizes with."""
    return pb.InverseDynamicsWeights(
        model=local.model,
        version=local.version,
        weights=[to_tensor(weight) for weight in local.weights],
        biases=[to_tensor(bias) for bias in local.biases],
        input_low=FLOATS.encode(local.input_low),
        input_high=FLOATS.encode(local.input_high),
        target_low=FLOATS.encode(local.target_low),
        target_high=FLOATS.encode(local.target_high),
        observes=local.observes,
        max_ahead=local.max_ahead or 0,
    )


def local_inverse_dynamics(message: pb.InverseDynamicsWeights) -> LocalInverseDynamics:
    """The NumPy inverse dynamics an ``InverseDynamicsWeights`` message carries; ``ValueError`` where its layers
    do not chain."""
    return LocalInverseDynamics(
        weights=tuple(from_tensor(weight) for weight in message.weights),
        biases=tuple(from_tensor(bias) for bias in message.biases),
        input_low=np.asarray(message.input_low, dtype=np.float64),
        input_high=np.asarray(message.input_high, dtype=np.float64),
        target_low=np.asarray(message.target_low, dtype=np.float64),
        target_high=np.asarray(message.target_high, dtype=np.float64),
        observes=message.observes,
        max_ahead=message.max_ahead or None,
        model=message.model,
        version=message.version,
    )
