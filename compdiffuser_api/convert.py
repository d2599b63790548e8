"""Wire <-> Python conversions shared by the server and the client (hand-written, unlike v1/)."""

from __future__ import annotations

import numpy as np

from compdiffuser_api.v1 import planner_pb2 as pb

MODE_TO_NAME = {
    pb.PARALLEL: "parallel",
    pb.AUTOREGRESSIVE: "autoregressive",
    pb.BACKWARD_AUTOREGRESSIVE: "backward_autoregressive",
    pb.GSC: "gsc",
    pb.MONOLITHIC: "monolithic",
}
NAME_TO_MODE = {name: mode for mode, name in MODE_TO_NAME.items()}
ROUTE_TO_NAME = {pb.ROUTE_OFF: "off", pb.ROUTE_SEGMENTS: "segments", pb.ROUTE_DIRECT: "direct"}
NAME_TO_ROUTE = {name: route for route, name in ROUTE_TO_NAME.items()}


def to_tensor(array: np.ndarray) -> pb.Tensor:
    array = np.ascontiguousarray(array, dtype=np.float32)
    return pb.Tensor(shape=list(array.shape), values=array.ravel().tolist())


def from_tensor(tensor: pb.Tensor) -> np.ndarray:
    shape = tuple(tensor.shape)
    values = np.asarray(tensor.values, dtype=np.float32)
    if int(np.prod(shape)) != values.size:
        raise ValueError(f"tensor: shape {shape} needs {int(np.prod(shape))} values, got {values.size}")
    return values.reshape(shape)
